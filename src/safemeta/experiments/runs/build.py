"""Build what a config describes: the resolved config, the task family, the learner and sampler."""

from __future__ import annotations

from typing import Any

from safemeta.config import from_dict, load_yaml, merge
from safemeta.errors import ConfigError, MissingExtraError, UserError, require
from safemeta.experiments.runs.config import TrainConfig
from safemeta.seeding import int_seed


def _torch():
    return require("torch", "torch", "neural policies and meta-training")


def resolve_config(
    config_file: str | None = None, overrides: dict[str, Any] | None = None
) -> TrainConfig:
    """TrainConfig from an optional YAML file and command-line overrides (validated)."""
    data: dict[str, Any] = load_yaml(config_file) if config_file else {}
    data = merge(data, overrides or {})
    if data.get("task_family") and "tasks" not in data:
        data["tasks"] = _task_family_name(data["task_family"])
    return from_dict(TrainConfig, data)


def _task_family_name(spec: Any) -> str:
    """The name of the family a ``task_family:`` section defines (a config without ``tasks:``
    trains that family, never the default ``point-circle``)."""
    if isinstance(spec, dict) and isinstance(spec.get("name"), str) and spec["name"]:
        return spec["name"]
    from safemeta.tasks.byo import load_family_from_spec

    try:
        return load_family_from_spec(spec).name
    except UserError as exc:
        raise ConfigError(f"config key 'task_family' is invalid: {exc}") from exc


def make_family(config: TrainConfig):
    """The task family of ``config`` (its ``task_family`` registered first).

    A family that rejects ``task_overrides`` with a bare ``TypeError`` or ``ValueError`` is
    reported as a :class:`ConfigError` naming the key.
    """
    from safemeta import tasks

    if config.task_family:
        from safemeta.tasks.byo import load_family_from_spec

        try:
            load_family_from_spec({**config.task_family, "register": True, "overwrite": True})
        except UserError:
            raise
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise ConfigError(f"config key 'task_family' is invalid: {exc}") from exc
    try:
        return tasks.make(config.tasks, **config.task_overrides)
    except UserError as exc:
        if (
            not config.task_overrides
            or isinstance(exc, MissingExtraError)
            or str(exc).startswith(("unknown task family", "config key"))
        ):
            raise
        import re

        named = [
            k for k in config.task_overrides if re.search(rf"\b{re.escape(str(k))}\b", str(exc))
        ]
        key = f"task_overrides.{named[0]}" if len(named) == 1 else "task_overrides"
        raise ConfigError(f"config key '{key}': {exc}") from exc
    except (TypeError, ValueError, KeyError, AttributeError, OverflowError) as exc:
        raise ConfigError(
            f"config key 'task_overrides' ({config.task_overrides}) was rejected by task "
            f"family '{config.tasks}': {type(exc).__name__}: {exc}; `safemeta list --json` "
            "shows each family's settings"
        ) from exc


def make_policy(config: TrainConfig, family, seed: int):
    """A fresh Gaussian MLP policy of ``config.policy`` for ``family``'s spaces, initialised from
    ``seed``."""
    from safemeta.policies.gaussian import GaussianMLPPolicy

    return GaussianMLPPolicy(
        family.obs_dim,
        family.act_dim,
        hidden_sizes=tuple(config.policy.hidden_sizes),
        activation=config.policy.activation,
        init_log_std=config.policy.init_log_std,
        seed=seed,
    )


def build(config: TrainConfig, *, backend: str | None = None):
    """(family, learner, sampler) for ``config``; the meta-policy is freshly initialised.

    The sampler is the back-end of ``config.sampler`` (or ``backend``, e.g. ``"local"`` when
    nothing will be sampled); close it when done.
    """
    torch = _torch()
    from safemeta.meta.base import get_learner
    from safemeta.rollouts.backends import make_sampler

    torch.set_num_threads(config.torch_threads)
    family = make_family(config)
    policy = make_policy(config, family, int_seed(config.seed, "policy") % (2**31))
    backend = config.sampler.backend if backend is None else backend
    sampler = make_sampler(
        family,
        config.episodes_per_task,
        seed=int_seed(config.seed, "sampler"),
        backend=backend,
        workers=config.sampler.workers,
        address=config.sampler.address if backend == "ray" else None,
    )
    try:
        learner = get_learner(config.algo)(
            family,
            policy,
            sampler,
            config.adaptation,
            config.meta,
            gae_lambda=config.estimation.gae_lambda,
            critic=config.estimation.critic,
        )
    except BaseException:
        sampler.close()
        raise
    return family, learner, sampler
