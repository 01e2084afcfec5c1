"""Top-down pictures of the Safety-Gymnasium-faithful navigation families: their environments
expose the robots' x, y (the recorder of ``evaluate`` and the trajectories cell of ``reproduce``
read them), and the picture draws each family's objects."""

from __future__ import annotations

import numpy as np
import pytest

from safemeta.deploy.evaluate import _is_navigation, _RecordingEnv
from safemeta.deploy.render import draw_navigation
from safemeta.experiments.reproduce.cells import robot_positions
from safemeta.tasks import make


@pytest.mark.parametrize("name", ["safety-point-circle", "safety-point-button"])
def test_positions_are_recorded_and_drawn(name, tmp_path):
    family = make(name, horizon=30)
    assert _is_navigation(family)
    task = family.sample_test(1, seed=0)[0]
    env = _RecordingEnv(family.make_env(task, 3, seed=0), positions=True, frames=False)
    env.reset(seed=0)
    pos, _, _ = env.robot_pose()
    np.testing.assert_array_equal(robot_positions(env._env), pos[:, :2])
    rng = np.random.default_rng(0)
    for _ in range(30):
        env.step(rng.uniform(-1, 1, size=(3, 2)))
    trajs = env.trajectories()
    env.close()
    assert len(trajs) == 3 and all(t.shape[1] == 2 for t in trajs)
    assert max(float(np.abs(np.diff(t, axis=0)).sum()) for t in trajs) > 0.01  # they moved
    out = draw_navigation(family, task, trajs, tmp_path / "p.png", title=name)
    assert out.stat().st_size > 10_000
