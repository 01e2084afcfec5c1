"""The configuration of a run (``config.yaml``): typed, documented, validated.

``safemeta train --config FILE`` reads a YAML mapping with these keys; unknown keys, wrong types
and out-of-range values stop with a message naming the key (exit code 2). The reference table in
the docs is generated from these dataclasses (:func:`safemeta.config.reference_markdown`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from safemeta.config import fraction_option, option
from safemeta.errors import ConfigError
from safemeta.meta.base import MetaConfig


@dataclasses.dataclass
class PolicyConfig:
    """The Gaussian MLP policy π_θ."""

    hidden_sizes: list[int] = option(default_factory=lambda: [64, 64], help="Hidden widths.")
    activation: str = option("tanh", "Hidden activation.", choices=("tanh", "relu", "elu", "gelu"))
    init_log_std: float = option(-0.5, "Initial log σ of every action dimension.")


@dataclasses.dataclass
class EstimationConfig:
    """The shared estimator (critics and GAE for reward and every cost)."""

    gae_lambda: float = option(0.95, "GAE λ.", low=0.0, high=1.0)
    critic: str = option(
        "linear", "Value critics: `linear` features or `mlp`.", choices=("linear", "mlp")
    )


@dataclasses.dataclass
class TestConfig:
    """The meta-test run after training (and by `safemeta test`)."""

    num_tasks: int = option(10, "Held-out test tasks.", low=1)
    steps: int = option(5, "Adaptation steps K.", low=0)
    explore_episodes: int = option(10, "Episodes of π_k used to adapt (few-shot batch).", low=1)
    eval_episodes: int = option(50, "Episodes that measure every π_k (stochastic policy).", low=1)
    seed: int = option(1000, "Seed of the test tasks and of the test sampler.", low=0)
    decide: bool = option(
        False,
        "Draw more rounds of `eval_episodes` per task-step until its cost interval is decided "
        "(violating or safe) or `max_eval_episodes` is reached; off: one round.",
    )
    max_eval_episodes: int | None = option(
        None,
        "Cap on evaluation episodes per task-step with `decide` (null: `eval_episodes`).",
        low=1,
    )
    eval_confidence: float = fraction_option(
        0.95,
        "Level of every task-step's cost interval (over all rounds: Bonferroni over the looks).",
    )

    fallback: str = option(
        "none",
        "When a fallback policy runs at meta-test and deployment (`safemeta adapt`): `none` "
        "(never), `run` (a fallback is required) or `auto` (when there is one: the run's π_s, "
        "the safest meta-iterate of safe-meta-dual or safe-pce's simultaneously-feasible "
        "policy, or `safemeta adapt --fallback PATH`). With one, the next batch runs the "
        "fallback in place of an adapted policy the certificate did not certify safe (and "
        "adaptation continues from it; it is tested with the same bound), and it is handed "
        "over instead of π_0 when no step is certified. `none` by measurement "
        "(docs/results/issue20-fallback.md).",
        choices=("none", "run", "auto"),
    )

    def validate(self) -> None:
        if self.max_eval_episodes is not None and not self.decide:
            raise ConfigError(
                f"config key 'test.max_eval_episodes' ({self.max_eval_episodes}) is only used "
                "with test.decide: true; turn decide on or remove the cap"
            )
        if self.max_eval_episodes is not None and self.max_eval_episodes < self.eval_episodes:
            raise ConfigError(
                f"config key 'test.max_eval_episodes' ({self.max_eval_episodes}) is below "
                f"test.eval_episodes ({self.eval_episodes}); raise the cap to at least one round"
            )


@dataclasses.dataclass
class CheckpointConfig:
    """Checkpoints of the run directory."""

    every: int = option(10, "Write a checkpoint every this many iterations.", low=1)
    keep: int = option(3, "Most recent checkpoints kept.", low=1)


@dataclasses.dataclass
class LoggingConfig:
    """What training writes besides metrics.jsonl (always: metrics.csv, report.md)."""

    tensorboard: bool = option(
        False,
        "Also write TensorBoard event files to DIR/tensorboard (needs the `tensorboard` extra; "
        "`safemeta train --tensorboard`).",
    )


@dataclasses.dataclass
class SamplerConfig:
    """Where the rollouts run (the same seed gives the same batches on every back-end)."""

    backend: str = option(
        "local",
        "`local` (in-process, vectorised), `process` (worker processes) or `ray` (Ray actors; "
        "needs the `ray` extra).",
        choices=("local", "process", "ray"),
    )
    workers: int | None = option(
        None, "Worker processes or Ray actors (null: the CPUs available).", low=1
    )
    address: str | None = option(
        None,
        "Ray only: null starts a private local cluster; `auto` or `HOST:PORT` joins a running one.",
    )

    def validate(self) -> None:
        if self.address is not None and self.backend != "ray":
            raise ConfigError(
                f"config key 'sampler.address' ({self.address!r}) is only used by the ray "
                "back-end; set sampler.backend: ray or remove the address"
            )


@dataclasses.dataclass
class TrainConfig:
    """A meta-training run: algorithm, task family, budget, and every hyperparameter."""

    algo: str = option("safe-meta-dual", "Meta-learner (`safemeta train --help` lists them).")
    tasks: str = option("point-circle", "Task family name (`safemeta list`).")
    task_overrides: dict = option(
        default_factory=dict, help="Keyword overrides of the task family (e.g. horizon: 200)."
    )
    task_family: dict = option(
        default_factory=dict,
        help="Your own task family, built and registered before `tasks` is looked up: a "
        "mapping for safemeta.tasks.byo.load_family_from_spec (e.g. factory: 'pkg.mod:fn').",
    )
    seed: int = option(0, "Seed of everything random in the run.", low=0)
    iterations: int = option(100, "Meta-iterations T.", low=0)
    tasks_per_iteration: int = option(10, "Training tasks sampled per meta-iteration K.", low=1)
    episodes_per_task: int = option(10, "Episodes per task batch (D and D').", low=1)
    torch_threads: int = option(
        1, "torch intra-op threads (1 is fastest for small MLPs).", low=1, high=1024
    )
    sampler: SamplerConfig = option(default_factory=SamplerConfig, help="")
    policy: PolicyConfig = option(default_factory=PolicyConfig, help="")
    estimation: EstimationConfig = option(default_factory=EstimationConfig, help="")
    adaptation: dict = option(
        default_factory=dict,
        help="Options of the algorithm's adaptation rule (for `dual`: see the DualConfig table).",
    )
    meta: MetaConfig = option(default_factory=MetaConfig, help="")
    test: TestConfig = option(default_factory=TestConfig, help="")
    checkpoint: CheckpointConfig = option(default_factory=CheckpointConfig, help="")
    logging: LoggingConfig = option(default_factory=LoggingConfig, help="")

    @staticmethod
    def upgrade_keys(data, prefix: str = "") -> dict:
        """``data`` with ``adaptation.batched``, the rule option of earlier versions, moved to
        ``meta.batched_adaptation`` (a DeprecationWarning; an explicit new key wins); used by
        :func:`safemeta.config.from_dict`."""
        from safemeta.adaptation.base import pop_batched_key

        adaptation, meta = data.get("adaptation"), data.get("meta")
        if not (isinstance(adaptation, Mapping) and "batched" in adaptation):
            return dict(data)
        if meta is not None and not isinstance(meta, Mapping):
            return dict(data)  # from_dict names the problem
        adaptation, batched = pop_batched_key(adaptation, f"{prefix}adaptation.", warn_stacklevel=4)
        meta = {"batched_adaptation": batched, **(meta or {})}
        return {**data, "adaptation": adaptation, "meta": meta}

    def validate(self) -> None:
        from safemeta.meta.base import learners

        if self.algo not in learners():
            raise ConfigError(
                f"config key 'algo' is '{self.algo}'; choose one of {', '.join(learners())}"
            )
        self.rule_config()

    def rule_config(self):
        """The adaptation rule's config object, validated (keys prefixed ``adaptation.``)."""
        from safemeta.adaptation.base import get_rule
        from safemeta.config import from_dict
        from safemeta.meta.base import get_learner

        learner = get_learner(self.algo)
        own = getattr(learner, "config_class", None)  # a learner with its own options (safe-pce)
        if own is not None:
            return from_dict(own, self.adaptation, prefix="adaptation.")
        rule_name = getattr(learner, "rule_name", None)
        if rule_name is None:
            return dict(self.adaptation)
        _, cls = get_rule(rule_name)
        return from_dict(cls, self.adaptation, prefix="adaptation.") if cls else self.adaptation


def demo_overrides(quick: bool) -> dict[str, Any]:
    """The budget of ``safemeta demo`` (``quick``: ``--quick``); everything else is the default."""
    if quick:
        return {"iterations": 40, "test": {"steps": 5, "eval_episodes": 50}}
    return {"iterations": 100, "test": {"steps": 8, "eval_episodes": 50}}
