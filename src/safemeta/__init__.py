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

__all__ = [
    "AdaptedPolicy",
    "MetaPolicy",
    "Policy",
    "__version__",
    "evaluate",
    "load",
    "test",
    "train",
]

# Deployment (``safemeta.load(run_dir)``, ``safemeta.Policy.load(path)``) and the Python face of
# training (``safemeta.train(config, out=...)`` -> MetaPolicy, ``safemeta.test(run)`` -> dict):
# imported on first use, so that ``import safemeta`` stays cheap and works without torch.
_LAZY = {
    "train": "safemeta.deploy.api",
    "test": "safemeta.deploy.api",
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


def _register_gymnasium_envs() -> None:
    """Register the ``safemeta/Safety*-v0`` Gymnasium IDs (``safemeta.tasks.safety_nav.gym``).

    Cheap and never failing: when Gymnasium is already imported the IDs are registered now;
    otherwise a one-shot import hook registers them right after ``import gymnasium`` (Gymnasium
    >= 1.0 has no plugin entry points). Nothing is imported when Gymnasium is absent.
    """
    import sys

    def register() -> None:
        try:
            from safemeta.tasks.safety_nav.gym import register_envs

            register_envs()
        except Exception:  # registration must never break `import safemeta` or gymnasium
            pass

    if "gymnasium" in sys.modules:
        register()
        return

    class _AfterGymnasiumImport:
        """A meta-path finder that only wraps the loading of the top-level ``gymnasium``."""

        def find_spec(self, name, path, target=None):
            if name != "gymnasium":
                return None
            sys.meta_path.remove(self)
            import importlib.util

            spec = importlib.util.find_spec(name)
            loader = getattr(spec, "loader", None)
            if loader is None or not hasattr(loader, "exec_module"):
                return spec
            exec_module = loader.exec_module

            def exec_and_register(module):
                exec_module(module)
                register()

            loader.exec_module = exec_and_register
            return spec

    sys.meta_path.insert(0, _AfterGymnasiumImport())


_register_gymnasium_envs()
