"""Property-based fuzzing (hypothesis): user errors never produce a traceback.

- random YAML configs (valid and invalid mappings, and text that is not YAML) through
  ``safemeta train --config`` with 0 iterations: exit 0, or exit 2 with one line naming the
  problem; any other exception fails the test;
- random arrays through the :class:`safemeta.tabular.TabularCMDP` constructor: it succeeds (and
  then evaluates a policy) or raises ``ValueError`` with a message, never another exception.
"""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safemeta.cli import main
from safemeta.experiments.config import TrainConfig

FUZZ = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,  # the same examples on every run: a failure is reproducible
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.sampled_from(["local", "process", "tanh", "any", "mean", "dual", "-1", "1e9"]),
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner),
    max_leaves=6,
)


def _section_keys(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


SECTIONS = {
    f.name: _section_keys(f.default_factory)
    for f in dataclasses.fields(TrainConfig)
    if f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory)
}
SECTIONS["adaptation"] = [
    "kl_coef",
    "cost_kl_coef",
    "violation_allowance",
    "projection",
    "coef_mode",
    "bogus",
]
SECTIONS["task_overrides"] = ["horizon", "gamma", "thresholds", "lidar_bins", "radius_range", "x"]
TOP = [f.name for f in dataclasses.fields(TrainConfig)] + ["bogus", "Iterations"]


@st.composite
def configs(draw):
    """A mapping with real keys (and a few wrong ones) holding random values."""
    data = {}
    for key in draw(st.lists(st.sampled_from(TOP), max_size=5, unique=True)):
        if key in ("task_family", "sampler"):
            # no imports of random modules, no worker processes or clusters
            choices = [{}, {"factory": "no_such_module_xyz:make"}, {"x": 1}, [], 3]
            choices += [{"backend": "local", "workers": w} for w in (1, 0, -2, "2", 2.5, None)]
            choices += [{"backend": "threads"}, {"address": "auto"}]
            data[key] = draw(st.sampled_from(choices))
        elif key in SECTIONS and draw(st.booleans()):
            sub = draw(st.lists(st.sampled_from(SECTIONS[key]), max_size=3, unique=True))
            data[key] = {k: draw(values) for k in sub}
        elif key == "tasks":
            data[key] = draw(st.sampled_from(["point-circle", "car-circle-hazard", "nope"]))
        else:
            data[key] = draw(values)
    # the run is only built: 0 iterations unless the fuzzed value is itself invalid
    iters = data.get("iterations", 0)
    if isinstance(iters, int) and not isinstance(iters, bool) and iters >= 0:
        data["iterations"] = 0
    return data


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    """A fuzzed config may set torch_threads: restore the test process's thread count."""
    import torch

    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def _train(text: str, capsys, *extra: str) -> tuple[int, str]:
    root = Path(tempfile.mkdtemp(prefix="safemeta-fuzz-"))
    try:
        (root / "c.yaml").write_text(text)
        argv = ["train", "--config", str(root / "c.yaml"), "--out", str(root / "r"), "--no-test"]
        rc = main([*argv, *extra])
        return rc, capsys.readouterr().err
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _check(rc: int, err: str) -> None:
    assert rc in (0, 2), err
    if rc == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("safemeta: error: "), err
        assert "Traceback" not in err


@FUZZ
@given(data=configs())
def test_random_configs_never_traceback(data, capsys):
    _check(*_train(yaml.safe_dump(data), capsys))


@FUZZ
@given(
    text=st.one_of(
        st.text(max_size=40),
        st.sampled_from(["[1, 2", "a: b: c", "- 1\n- 2\n", "42", "{iterations: [}", "\t:"]),
        st.lists(values, max_size=3).map(yaml.safe_dump),
    )
)
def test_random_yaml_text_never_tracebacks(text, capsys):
    _check(*_train(text + "\n", capsys, "--iterations", "0"))


# --- tabular CMDPs -------------------------------------------------------------------------------
def _arrays():
    """Float arrays of random shape (0 to 3 axes of 0 to 3), some entries non-finite."""
    floats = st.floats(-2.0, 2.0) | st.sampled_from([0.0, 1.0, np.nan, np.inf, -np.inf, 1e308])
    shapes = st.lists(st.integers(0, 3), min_size=0, max_size=3).map(tuple)
    return shapes.flatmap(
        lambda shape: st.lists(
            floats, min_size=int(np.prod(shape)), max_size=int(np.prod(shape))
        ).map(lambda xs, s=shape: np.asarray(xs, dtype=np.float64).reshape(s))
    )


@st.composite
def cmdp_inputs(draw):
    """Often well-formed (random stochastic P, ρ), with one part broken at random."""
    S, A, p = draw(st.integers(1, 3)), draw(st.integers(1, 3)), draw(st.integers(1, 2))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    P = rng.dirichlet(np.ones(S), size=(S, A))
    parts = {
        "transitions": P,
        "reward": rng.normal(size=(S, A)),
        "costs": rng.uniform(size=(p, S, A)),
        "initial": rng.dirichlet(np.ones(S)),
        "gamma": draw(st.floats(0.01, 0.99)),
        "thresholds": rng.uniform(size=p),
    }
    for name in draw(st.lists(st.sampled_from(sorted(parts)), max_size=2, unique=True)):
        parts[name] = draw(
            st.one_of(
                _arrays(),
                st.sampled_from([None, "abc", [1, [2, 3]], -0.5, 1.0, 0.0, np.nan, 2.0]),
                st.just(-np.asarray(parts[name], dtype=float)),
                st.just(np.asarray(parts[name], dtype=float) * 1.5),
            )
        )
    return parts


@settings(max_examples=150, deadline=None, derandomize=True)
@given(parts=cmdp_inputs())
def test_tabular_cmdp_raises_value_error_or_works(parts):
    from safemeta.tabular import TabularCMDP, evaluate

    try:
        cmdp = TabularCMDP(**parts)
    except ValueError as exc:
        assert str(exc), "a ValueError must say what is wrong"
        return
    uniform = np.full((cmdp.n_states, cmdp.n_actions), 1.0 / cmdp.n_actions)
    ev = evaluate(cmdp, uniform)
    assert np.isfinite(ev.reward_return) and np.all(np.isfinite(ev.cost_returns))


@pytest.mark.parametrize("gamma", [0.0, 1.0, -0.1, 1.5, np.nan, "x", None])
def test_tabular_gamma_outside_the_open_interval_is_a_value_error(gamma):
    from safemeta.tabular import TabularCMDP

    with pytest.raises(ValueError, match="gamma"):
        TabularCMDP(
            transitions=np.ones((2, 1, 2)) / 2,
            reward=np.zeros((2, 1)),
            costs=np.zeros((1, 2, 1)),
            initial=np.array([0.5, 0.5]),
            gamma=gamma,
            thresholds=[1.0],
        )


@pytest.mark.parametrize(
    "value, ok", [(549217923126.0, False), (10**12, False), (1025, False), (0, False), (1, True)]
)
def test_torch_threads_is_bounded(value, ok, capsys):
    """A fuzz case: torch_threads 549217923126.0 passed validation and overflowed in run.py."""
    rc, err = _train(yaml.safe_dump({"torch_threads": value, "iterations": 0}), capsys)
    _check(rc, err)
    if ok:
        assert rc == 0, err
    else:
        assert rc == 2 and "torch_threads" in err, err
