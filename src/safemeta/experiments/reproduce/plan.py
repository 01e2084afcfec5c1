"""What ``safemeta reproduce`` runs: scenarios, budgets, safety knobs, and the grid of cells.

Everything that decides a comparison is data in this module, so that it can be read in one place
and changed in one line:

- :data:`SCENARIOS`: the paper's seven scenarios (three navigation, four locomotion);
- :data:`BUDGETS`: ``tiny`` (tests, seconds), ``small`` (this machine, hours) and ``paper`` (the
  paper's settings, documented with its cost; not run here);
- :data:`KNOBS`: each algorithm's own safety knob and the settings of the safety–reward frontier;
- :data:`RULE_KL_SETTINGS`, :data:`LAMBDA_SETTINGS`, :data:`DELTA_FRACTIONS`: the rule comparison,
  the λ / KL sensitivity and the δ ablation.

A **cell** is one unit of work with its own result file (``OUT/cells/<id>.json``, written
atomically when the cell ends): a meta-training + meta-test run, a per-task reference, one rule
from one meta-policy, a tabular table. :func:`plan_cells` lists them in the order they run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

from safemeta.errors import UserError
from safemeta.experiments.reproduce.knobs import (  # noqa: F401 - names of this module before the split
    KNOBS,
    Knob,
)

ALGORITHMS = ("safe-meta-dual", "maml", "meta-cpo", "meta-crpo")
REFERENCE_ALGO = "safe-meta-dual"

NAVIGATION = ("safety-point-circle", "safety-car-circle-hazard", "safety-point-button")
LOCOMOTION = ("half-cheetah-vel", "hopper-vel", "swimmer-vel", "humanoid-dir")
#: The paper's seven scenarios, in the order of its figures.
SCENARIOS = NAVIGATION + LOCOMOTION

#: Kinematic (simplified) families that stand in for the faithful navigation ones in tests and
#: trial runs: ``--scenarios point-circle`` runs the extras the paper runs on its stand-in's
#: scenario (e.g. the δ ablation of safety-car-circle-hazard on car-circle-hazard).
STAND_IN_OF = {
    "point-circle": "safety-point-circle",
    "car-circle-hazard": "safety-car-circle-hazard",
    "point-button": "safety-point-button",
}

#: The paper's δ ablation scenarios (its Fig. 6).
DELTA_SCENARIOS = ("half-cheetah-vel", "safety-car-circle-hazard")
#: δ as a fraction of the smallest threshold d (``adaptation.violation_allowance`` is one number).
DELTA_FRACTIONS = (0.0, 0.1, 0.3)
#: The λ / KL sensitivity runs on these scenarios (from one safe-meta-dual meta-policy).
LAMBDA_SCENARIOS = ("half-cheetah-vel", "safety-car-circle-hazard")
#: λ / KL settings of the ``dual`` rule (through the learner): fixed λ = λ_c, and the KL-target
#: rule at several targets (the paper's KL ≈ 0.03 among them).
LAMBDA_SETTINGS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("fixed λ=0.1", {"coef_mode": "fixed", "kl_coef": 0.1, "cost_kl_coef": 0.1}),
    ("fixed λ=1", {"coef_mode": "fixed", "kl_coef": 1.0, "cost_kl_coef": 1.0}),
    ("fixed λ=10", {"coef_mode": "fixed", "kl_coef": 10.0, "cost_kl_coef": 10.0}),
    ("tuned KL=0.01", {"coef_mode": "tuned", "target_kl": 0.01}),
    ("tuned KL=0.03", {"coef_mode": "tuned", "target_kl": 0.03}),
    ("tuned KL=0.1", {"coef_mode": "tuned", "target_kl": 0.1}),
)
#: The rule comparison from one meta-policy: every rule at two settings of its own step-size
#: (KL) knob; the report plots reward and violations against the *measured* per-step KL.
RULE_KL_SETTINGS: dict[str, tuple[str, tuple[float, ...]]] = {
    "dual": ("target_kl", (0.01, 0.03)),
    "cpo": ("max_kl", (0.01, 0.03)),
    "crpo": ("max_kl", (0.01, 0.03)),
    "ppo-lagrangian": ("target_kl", (0.01, 0.03)),
    "focops": ("kl_bound", (0.01, 0.03)),
}
#: Rule of the per-task reference (single-task constrained optimiser trained long on each test
#: task, best safe iterate kept): ``cpo`` or ``ppo-lagrangian``.
REFERENCE_RULE = "cpo"


#: The paper's grid is :data:`ALGORITHMS`.
LEARNERS = tuple(KNOBS)


def parse_algorithms(text: str | None) -> tuple[str, ...]:
    """The learners of ``--algos A,B`` (``None``: the paper's :data:`ALGORITHMS`)."""
    if text is None:
        return ALGORITHMS
    names = tuple(dict.fromkeys(x.strip() for x in text.split(",") if x.strip()))
    unknown = [n for n in names if n not in KNOBS]
    if unknown or not names:
        raise UserError(
            f"--algos: {', '.join(unknown) or '(none)'} cannot run in the reproduction grid; "
            f"choose from {', '.join(LEARNERS)} (each needs a safety knob in the plan)"
        )
    return names


@dataclasses.dataclass(frozen=True)
class Budget:
    """The size of every cell of the grid (one budget for every algorithm)."""

    name: str
    iterations: int
    tasks_per_iteration: int
    episodes_navigation: int
    episodes_locomotion: int
    test_tasks: int
    steps: int
    eval_episodes: int
    seeds: int
    frontier_seeds: int
    reference_iterations: int
    reference_episodes: int
    tabular_instances: int
    tabular_steps: int
    bias_instances: int
    verify_sampled_instances: int
    verify_sampled_episodes: tuple[int, ...]
    hidden_sizes: tuple[int, ...] = (64, 64)
    horizon: int | None = None  # None: each family's own horizon
    #: the scenarios whose safety–reward frontier is run (paper scenarios; None: all of them)
    frontier_scenarios: tuple[str, ...] | None = None
    checkpoint_every: int = 10
    #: evaluation that decides (``test.decide``): rounds of ``eval_episodes`` per task-step
    #: until its cost interval is violating or safe, at most ``max_eval_episodes``
    decide: bool = False
    max_eval_episodes: int | None = None
    #: per-learner config overrides of this budget, ``((algo, {section: {key: value}}), ...)``:
    #: the sizes of a learner's own phases (``safe-pce``: cover, experts, π_s, values) so that
    #: they finish within ``iterations`` (its samples still come out of the same budget)
    learner_overrides: tuple[tuple[str, dict[str, Any]], ...] = ()

    def episodes(self, scenario: str) -> int:
        return self.episodes_navigation if is_navigation(scenario) else self.episodes_locomotion


BUDGETS: dict[str, Budget] = {
    # Seconds per cell: for tests and for timing the cell types.
    "tiny": Budget(
        name="tiny",
        iterations=2,
        tasks_per_iteration=2,
        episodes_navigation=3,  # the high-confidence certificate needs >= 3 (issue 10)
        episodes_locomotion=3,
        test_tasks=2,
        steps=2,
        eval_episodes=3,
        seeds=1,
        frontier_seeds=1,
        reference_iterations=3,
        reference_episodes=3,
        tabular_instances=20,
        tabular_steps=2,
        bias_instances=2,
        verify_sampled_instances=4,
        verify_sampled_episodes=(5,),
        hidden_sizes=(16,),
        horizon=30,
        checkpoint_every=1,
        learner_overrides=(
            (
                "safe-pce",
                {
                    "adaptation": {
                        "cover_tasks": 20,
                        "max_cover": 1,
                        "expert_steps": 1,
                        "safe_steps": 1,
                        "value_episodes": 2,
                    }
                },
            ),
        ),
    ),
    # Sized to about 6 hours of estimated compute on 2 CPU cores for the seven scenarios (the
    # estimate printed before a run; the reproduce tutorial has the numbers).
    "small": Budget(
        name="small",
        iterations=20,
        tasks_per_iteration=5,
        # 10 episodes per batch (the paper's navigation batch): with 5 the high-confidence
        # certificate (1 episode to choose, 4 to test) certifies almost nothing (verify-sampled:
        # 7% of the plug-in check's gain at E = 5), which would say nothing about the method
        episodes_navigation=10,
        episodes_locomotion=10,
        test_tasks=6,
        steps=5,
        eval_episodes=20,
        seeds=3,
        frontier_seeds=1,
        # the frontier (2 more settings of every algorithm's knob) on three scenarios only: on
        # all seven it alone would cost about 3 h here
        frontier_scenarios=("safety-point-circle", "safety-car-circle-hazard", "half-cheetah-vel"),
        reference_iterations=30,
        reference_episodes=10,
        tabular_instances=200,
        tabular_steps=10,
        bias_instances=30,
        verify_sampled_instances=200,
        verify_sampled_episodes=(5, 20, 100),
    ),
    # The paper's settings (as far as known; benchmarks.md "Paper's settings"). Not run here.
    "paper": Budget(
        name="paper",
        iterations=500,
        tasks_per_iteration=10,
        episodes_navigation=10,
        episodes_locomotion=40,
        test_tasks=20,
        steps=20,
        eval_episodes=50,
        seeds=5,
        frontier_seeds=3,
        reference_iterations=300,
        reference_episodes=40,
        tabular_instances=1000,
        tabular_steps=20,
        bias_instances=100,
        verify_sampled_instances=1000,
        verify_sampled_episodes=(5, 20, 100),
    ),
}

#: Cell kinds, in the order they run (``--only`` takes these names).
KINDS = (
    "grid",
    "frontier",
    "delta",
    "rules",
    "lambda",
    "trajectories",
    "reference",
    "tabular",
    "verify-sampled",
    "bias",
)


def _runs_frontier(scenario: str, budget: Budget) -> bool:
    wanted = budget.frontier_scenarios
    return wanted is None or paper_scenario(scenario) in wanted


def is_navigation(scenario: str) -> bool:
    return scenario in NAVIGATION or scenario in STAND_IN_OF


def paper_scenario(scenario: str) -> str:
    """The paper's scenario a family stands for (itself, or the faithful one it stands in for)."""
    return STAND_IN_OF.get(scenario, scenario)


@dataclasses.dataclass(frozen=True)
class Cell:
    """One unit of work: ``id`` (also its file name), ``kind``, ``scenario`` (or ``tabular``),
    ``spec`` (everything that determines its result: a change reruns it) and ``depends`` (ids of
    cells whose results it reads)."""

    id: str
    kind: str
    scenario: str
    spec: dict[str, Any]
    depends: tuple[str, ...] = ()

    @property
    def spec_hash(self) -> str:
        text = json.dumps(self.spec, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def file_name(self) -> str:
        return self.id.replace("/", "__").replace(" ", "_") + ".json"


def parse_scenarios(text: str | None) -> list[str]:
    """``--scenarios``: ``all`` (the seven), or a comma list of registered task families."""
    if text is None or text.strip() == "all":
        return list(SCENARIOS)
    names = [x.strip() for x in text.split(",") if x.strip()]
    if not names:
        raise UserError("--scenarios is empty; give 'all' or a comma list, e.g. half-cheetah-vel")
    if len(set(names)) != len(names):
        raise UserError(f"--scenarios names a scenario twice: {text}")
    from safemeta import tasks

    known = set(tasks.registered()) | set(SCENARIOS)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UserError(
            f"unknown scenario(s) {', '.join(unknown)} in --scenarios; choose 'all', the paper's "
            f"{', '.join(SCENARIOS)}, or a family of `safemeta list`"
        )
    return names


def parse_only(text: str | None) -> tuple[str, ...]:
    if text is None:
        return KINDS
    names = [x.strip() for x in text.split(",") if x.strip()]
    unknown = [n for n in names if n not in KINDS]
    if unknown or not names:
        raise UserError(
            f"unknown cell kind(s) {', '.join(unknown) or '(none)'} in --only; choose from "
            f"{', '.join(KINDS)}"
        )
    return tuple(k for k in KINDS if k in names)


def knob_key(algo: str) -> tuple[str, str, bool]:
    """(config key, label, is_fallback) of ``algo``'s knob, as the installed code has it."""
    knob = KNOBS[algo]
    if knob.key == "threshold_tightening" or knob.fallback is None:
        return knob.key, knob.label, False
    section, _, name = knob.key.partition(".")
    if _config_has(algo, section, name):
        return knob.key, knob.label, False
    return knob.fallback, knob.fallback_label or knob.fallback, True


def _config_has(algo: str, section: str, name: str) -> bool:
    if section == "adaptation":
        from safemeta.adaptation.base import get_rule
        from safemeta.meta.base import get_learner

        learner = get_learner(algo)
        cls = getattr(learner, "config_class", None)  # a learner with its own options (safe-pce)
        if cls is None and learner.rule_name is not None:
            _, cls = get_rule(learner.rule_name)
    elif section == "meta":
        from safemeta.meta.base import MetaConfig as cls
    else:
        return False
    return cls is not None and name in {f.name for f in dataclasses.fields(cls)}


def knob_overrides(algo: str, value: float, thresholds) -> dict[str, Any]:
    """The TrainConfig overrides that set ``algo``'s knob to ``value``."""
    knob = KNOBS[algo]
    key, _, fallback = knob_key(algo)
    if key == "threshold_tightening":
        if not value:
            return {}
        return {"task_overrides": {"thresholds": [(1.0 - value) * float(d) for d in thresholds]}}
    if fallback and knob.transform == "one_minus":
        value = 1.0 - value
    section, _, name = key.partition(".")
    return {section: {name: round(float(value), 10)}}


def knob_label(value: float) -> str:
    return f"{value:g}"


# --- the grid ---------------------------------------------------------------------------------
def train_config_dict(
    scenario: str, algo: str, seed: int, budget: Budget, overrides: dict[str, Any]
) -> dict[str, Any]:
    """The TrainConfig (as a dict) of one training cell: the shared budget + ``overrides``."""
    from safemeta.config import merge

    base: dict[str, Any] = {
        "algo": algo,
        "tasks": scenario,
        "seed": seed,
        "iterations": budget.iterations,
        "tasks_per_iteration": budget.tasks_per_iteration,
        "episodes_per_task": budget.episodes(scenario),
        "policy": {"hidden_sizes": list(budget.hidden_sizes)},
        "test": {
            "num_tasks": budget.test_tasks,
            "steps": budget.steps,
            "explore_episodes": budget.episodes(scenario),
            "eval_episodes": budget.eval_episodes,
            # only when on: the cells of a budget without it keep their spec (and hash)
            **(
                {"decide": True, "max_eval_episodes": budget.max_eval_episodes}
                if budget.decide
                else {}
            ),
        },
        "checkpoint": {"every": budget.checkpoint_every, "keep": 2},
    }
    if budget.horizon is not None:
        base["task_overrides"] = {"horizon": budget.horizon}
    base = merge(base, dict(budget.learner_overrides).get(algo, {}))
    return merge(base, overrides)


def nominal_thresholds(scenario: str, budget: Budget) -> list[float] | None:
    """The family's thresholds d (None when the family cannot be made here)."""
    from safemeta import tasks

    try:
        kw = {"horizon": budget.horizon} if budget.horizon is not None else {}
        fam = tasks.make(scenario, **kw)
    except UserError:
        return None
    return [float(x) for x in fam.thresholds]


def train_cell_id(scenario: str, algo: str, variant: str, seed: int) -> str:
    return f"train/{scenario}/{algo}/{variant}/s{seed}"


def default_variant(algo: str) -> str:
    return f"{KNOBS[algo].label.split()[0]}={knob_label(KNOBS[algo].default)}"


def plan_cells(
    scenarios: list[str],
    budget: Budget,
    seeds: int | None = None,
    only: tuple[str, ...] = KINDS,
    algorithms: tuple[str, ...] = ALGORITHMS,
) -> list[Cell]:
    """Every cell of the grid, in run order (training first, then what reads the runs).

    ``algorithms``: the learners of the grid and frontier cells (default: the paper's); each
    needs its knob in :data:`KNOBS` (see :func:`parse_algorithms`).
    """
    unknown = [a for a in algorithms if a not in KNOBS]
    if unknown:
        raise UserError(
            f"no safety knob for {', '.join(unknown)} in the reproduction plan; choose from "
            f"{', '.join(LEARNERS)}"
        )
    seeds = budget.seeds if seeds is None else int(seeds)
    if seeds < 1:
        raise UserError(f"--seeds must be >= 1, got {seeds}")
    cells: list[Cell] = []
    main_run = {}
    for scenario in scenarios:
        d = nominal_thresholds(scenario, budget)
        d_for_knobs = d if d is not None else [1.0]
        for algo in algorithms:
            knob = KNOBS[algo]
            key, label, fallback = knob_key(algo)
            for value in knob.values:
                is_default = value == knob.default
                kind = "grid" if is_default else "frontier"
                if not is_default and not _runs_frontier(scenario, budget):
                    continue
                n = seeds if is_default else min(seeds, budget.frontier_seeds)
                variant = f"{knob.label.split()[0]}={knob_label(value)}"
                over = knob_overrides(algo, value, d_for_knobs)
                for s in range(n):
                    cfg = train_config_dict(scenario, algo, s, budget, over)
                    cid = train_cell_id(scenario, algo, variant, s)
                    if is_default and algo == REFERENCE_ALGO and s == 0:
                        main_run[scenario] = cid
                    if kind not in only:
                        continue
                    cells.append(
                        Cell(
                            cid,
                            kind,
                            scenario,
                            {
                                "config": cfg,
                                "algo": algo,
                                "knob": {
                                    "key": key,
                                    "label": label,
                                    "value": value,
                                    "fallback": fallback,
                                    "default": is_default,
                                },
                                "nominal_thresholds": d,
                            },
                        )
                    )
        if paper_scenario(scenario) in DELTA_SCENARIOS and "delta" in only:
            knob = KNOBS[REFERENCE_ALGO]
            base_over = knob_overrides(REFERENCE_ALGO, knob.default, d_for_knobs)
            from safemeta.config import merge

            for frac in DELTA_FRACTIONS:
                if frac == 0.0:
                    continue  # δ = 0 is the main grid's safe-meta-dual run
                delta = frac * min(d_for_knobs)
                over = merge(base_over, {"adaptation": {"violation_allowance": round(delta, 10)}})
                for s in range(seeds):
                    cfg = train_config_dict(scenario, REFERENCE_ALGO, s, budget, over)
                    cells.append(
                        Cell(
                            f"delta/{scenario}/δ={frac:g}d/s{s}",
                            "delta",
                            scenario,
                            {
                                "config": cfg,
                                "algo": REFERENCE_ALGO,
                                "delta_fraction": frac,
                                "delta": delta,
                                "nominal_thresholds": d,
                            },
                        )
                    )
    for scenario in scenarios:
        src = main_run.get(scenario)
        if src is None:
            continue
        if "rules" in only:
            for rule, (key, values) in RULE_KL_SETTINGS.items():
                for v in values:
                    cells.append(
                        Cell(
                            f"rules/{scenario}/{rule}@{key}={v:g}",
                            "rules",
                            scenario,
                            {"rule": rule, "options": {key: v}, "from": src, "budget": budget.name},
                            (src,),
                        )
                    )
        if "lambda" in only and paper_scenario(scenario) in LAMBDA_SCENARIOS:
            for label, opts in LAMBDA_SETTINGS:
                cells.append(
                    Cell(
                        f"lambda/{scenario}/{label}",
                        "lambda",
                        scenario,
                        {"rule": "dual", "label": label, "options": opts, "from": src},
                        (src,),
                    )
                )
        if "trajectories" in only and is_navigation(scenario):
            cells.append(
                Cell(
                    f"trajectories/{scenario}",
                    "trajectories",
                    scenario,
                    {"from": src, "steps": budget.steps},
                    (src,),
                )
            )
    if "reference" in only:
        for scenario in scenarios:
            cfg = train_config_dict(scenario, REFERENCE_ALGO, 0, budget, {})
            cells.append(
                Cell(
                    f"reference/{scenario}",
                    "reference",
                    scenario,
                    {
                        "rule": REFERENCE_RULE,
                        "iterations": budget.reference_iterations,
                        "episodes": budget.reference_episodes,
                        "config": cfg,
                        "nominal_thresholds": nominal_thresholds(scenario, budget),
                    },
                )
            )
    if "tabular" in only:
        cells.append(
            Cell(
                "tabular/verify-tabular",
                "tabular",
                "tabular",
                {"instances": budget.tabular_instances, "steps": budget.tabular_steps, "seed": 0},
            )
        )
    if "verify-sampled" in only:
        cells.append(
            Cell(
                "tabular/verify-sampled",
                "verify-sampled",
                "tabular",
                {
                    "instances": budget.verify_sampled_instances,
                    "steps": budget.tabular_steps,
                    "episodes": list(budget.verify_sampled_episodes),
                    "seed": 0,
                },
            )
        )
    if "bias" in only:
        cells.append(
            Cell(
                "tabular/meta-gradient-bias",
                "bias",
                "tabular",
                {"instances": budget.bias_instances, "seed": 0},
            )
        )
    return cells
