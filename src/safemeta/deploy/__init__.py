"""Deployment: from a trained run to a policy that acts on your task (the experiments layer).

Typical use (see the tutorial "Deploy a meta-policy on your task")::

    import safemeta

    meta = safemeta.load("runs/safe-meta-dual-point-circle-s0")   # the trained meta-policy
    policy = meta.adapt(my_env, steps=3, episodes=10, seed=0)      # K steps on your env
    policy.save("adapted.pt")
    policy = safemeta.Policy.load("adapted.pt")                    # anywhere, no config needed
    action = policy.predict(obs, deterministic=True)

- :func:`train` (meta-train as ``safemeta train`` does) → :class:`MetaPolicy`; :func:`test`
  (meta-test as ``safemeta test`` does) → the ``meta_test.json`` dict;
- :func:`load` → :class:`MetaPolicy`; :meth:`MetaPolicy.adapt` → :class:`AdaptedPolicy`, the
  last policy a step's certificate accepted (π_0 with an :class:`UncertifiedPolicyWarning` when
  none was; :class:`UncertifiedPolicyError` with ``require_certified=True``);
- :class:`Policy`: ``predict``, ``save`` / ``load`` (self-describing, ``weights_only``),
  ``export`` (TorchScript or ONNX);
- :func:`evaluate`: reward and every cost with confidence intervals against the thresholds,
  a top-down picture (navigation) or a video (MuJoCo); :func:`env_family` wraps your Gymnasium
  environment with costs as a one-task family.

Needs the ``torch`` extra.
"""

from safemeta.deploy import adapted as _adapted  # noqa: F401 - registers its policy files
from safemeta.deploy import mixture as _mixture  # noqa: F401 - registers its policy files
from safemeta.deploy.api import test, train
from safemeta.deploy.evaluate import evaluate, format_evaluation
from safemeta.deploy.meta import (
    AdaptedPolicy,
    MetaPolicy,
    UncertifiedPolicyError,
    UncertifiedPolicyWarning,
    env_family,
    load,
)
from safemeta.deploy.policy import POLICY_FORMAT, Policy

__all__ = [
    "POLICY_FORMAT",
    "AdaptedPolicy",
    "MetaPolicy",
    "Policy",
    "UncertifiedPolicyError",
    "UncertifiedPolicyWarning",
    "env_family",
    "evaluate",
    "format_evaluation",
    "load",
    "test",
    "train",
]
