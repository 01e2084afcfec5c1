"""Building blocks of the kinematic navigation families (``safemeta.tasks.navigation``).

These are simplified models, not Safety-Gymnasium's robots (see ``safemeta.tasks.navigation`` for
the list of differences; the faithful MuJoCo families are in ``safemeta.tasks.safety_nav``).

- :mod:`~safemeta.tasks.nav.robots`: Point and Car kinematics with damping;
- :mod:`~safemeta.tasks.nav.lidar`: lidar-like observations in the robot frame;
- :mod:`~safemeta.tasks.nav.env`: the vectorised environments (one or many tasks per env);
- :mod:`~safemeta.tasks.nav.reference`: scripted reference controllers (privileged: they read the
  task parameters) used to calibrate the cost thresholds and in the tests.
"""
