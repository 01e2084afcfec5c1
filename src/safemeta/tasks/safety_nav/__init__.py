"""Safety-Gymnasium-faithful navigation families, vectorised, on Python >= 3.11 (MuJoCo physics).

``safety-point-circle``, ``safety-car-circle-hazard`` and ``safety-point-button``
(:mod:`~safemeta.tasks.safety_nav.families`) re-implement Safety-Gymnasium 1.0.0's
SafetyPointCircle1, SafetyCarCircle1 (+ hazards) and SafetyPointButton1 with the same MuJoCo
robots (:mod:`~safemeta.tasks.safety_nav.models`), stepped for many copies at once by
``mujoco.rollout`` (:mod:`~safemeta.tasks.safety_nav.engine`; the Point families by default in
numpy: :mod:`~safemeta.tasks.safety_nav.point_engine`,
:mod:`~safemeta.tasks.safety_nav.button_engine`), and Safety-Gymnasium's reward,
cost, sensor and lidar rules in numpy (:mod:`~safemeta.tasks.safety_nav.env`,
:mod:`~safemeta.tasks.safety_nav.lidar`). They need the ``mujoco`` extra (imported when an
environment is made, not when the families are listed or sampled).

Checked against the real Safety-Gymnasium by ``tests/tasks/test_safety_nav_fidelity.py`` on
reference rollouts recorded by ``scripts/record_sg_reference.py`` (see
[Navigation families](../../navigation.md) for the table and for what still differs).
"""
