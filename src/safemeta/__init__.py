"""safemeta: safe meta-reinforcement learning with anytime-safe dual-method policy adaptation.

Layers (imports point down this list only):

1. ``safemeta.tasks``      task families: task specs, samplers, vectorised environments with costs
2. ``safemeta.rollouts``   one sampler, one estimator (GAE for reward and every cost), critics
3. ``safemeta.policies``   Gaussian MLP policies with analytic KL
4. ``safemeta.adaptation`` one-step adaptation rules (``dual`` = problem (1), ``cpo``, ...)
5. ``safemeta.meta``       meta-learners (``safe-meta-dual`` = Algorithm 2, baselines) and the
                           meta-test evaluator
6. ``safemeta.experiments`` / ``safemeta.cli``  configs, runs, reports, the command line

``safemeta.tabular`` holds the exact tabular version of the method (numpy + scipy only).
"""

__version__ = "0.1.0"

__all__ = ["AdaptedPolicy", "MetaPolicy", "Policy", "__version__", "evaluate", "load"]

# Deployment (``safemeta.load(run_dir)``, ``safemeta.Policy.load(path)``): imported on first use,
# so that ``import safemeta`` stays cheap and works without torch.
_LAZY = {
    "load": "safemeta.deploy",
    "Policy": "safemeta.deploy",
    "MetaPolicy": "safemeta.deploy",
    "AdaptedPolicy": "safemeta.deploy",
    "evaluate": "safemeta.deploy",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'safemeta' has no attribute {name!r}")
