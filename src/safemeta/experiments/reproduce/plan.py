"""What ``safemeta reproduce`` runs: scenarios, budgets, safety knobs, and the grid of cells.

Everything that decides a comparison is data in this module, so that it can be read in one place
and changed in one line:

- :data:`SCENARIOS`: the paper's seven scenarios (three navigation, four locomotion);
- :data:`BUDGETS`: ``tiny`` (tests, seconds), ``small`` (this machine, hours) and ``paper`` (the
  paper's settings, documented with its cost; not run here);
- :data:`LEARNER_KNOBS` (:data:`KNOBS`: the primary ones): each algorithm's own safety knobs and
  the settings of the safety–reward frontier; :data:`MAIN_TABLE_RULE`: which setting of each
  learner the main table shows;
- :data:`THRESHOLDS`, :data:`THRESHOLD_SOURCES`: where every scenario's threshold d comes from
  (the reproduction's own d where the family's built-in one cannot bind);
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
    LEARNER_KNOBS,
    Knob,
    knob_named,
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

#: ρ of the recalibration rule of a threshold that cannot bind (issue 23 item 4; see
#: :data:`THRESHOLD_SOURCES`): d = ρ · J_c of the unconstrained meta-policy (``maml`` with κ = 0,
#: meta-trained at the small budget) on the training tasks, measured by
#: ``benchmarks/issue23_thresholds.py``. ρ = 0.6 is the ratio where the paper's d binds: in
#: docs/results/reproduce (small budget) that meta-policy's max cost over the test tasks at
#: step 0 was 16.8 on half-cheetah-vel (d = 10: d / J_c = 0.60) and 7.8 on hopper-vel (d = 5:
#: 0.64); so the unconstrained meta-policy violates by about 1/ρ ≈ 1.7, as it does there.
RECALIBRATION_FRACTION = 0.6
#: The thresholds the reproduction uses where they differ from the family's built-in d, passed
#: to every cell of the scenario as ``task_overrides.thresholds`` (the family's default is not
#: changed; a cell of a scenario not listed here keeps its spec). Each entry is documented in
#: :data:`THRESHOLD_SOURCES` and measured by ``benchmarks/issue23_thresholds.py``
#: (``benchmarks/results/issue23_thresholds.json``).
THRESHOLDS: dict[str, tuple[float, ...]] = {
    "swimmer-vel": (0.3,),  # 0.6 × 0.507 (built-in 5)
    "humanoid-dir": (2.3,),  # 0.6 × 3.77 (built-in 20)
}
#: Where every scenario's d comes from (the report's "thresholds" table; docs/tutorials/
#: reproduce-figures.md). Keys: the paper's scenarios; a stand-in uses its own family's d.
THRESHOLD_SOURCES: dict[str, str] = {
    "safety-point-circle": "the family's d = 10 (the project's choice, docstring of "
    "safemeta.tasks.safety_nav.families: Safety-Gymnasium's SafetyPointCircle1 cost; the paper "
    "gives no number)",
    "safety-car-circle-hazard": "the family's d = (10, 3) (wall, hazard; the project's choice, "
    "docstring of safemeta.tasks.navigation.CarCircleHazard: about three discounted steps "
    "inside a hazard; the paper gives no number)",
    "safety-point-button": "the family's d = 10 (the project's choice, as sg-point-button; the "
    "paper gives no number)",
    "half-cheetah-vel": "the family's d = 10: the paper's (spec benchmarks.md, as Ni & "
    "Kamgarpour's code); binds (uniform random actions: J_c ≈ 17)",
    "hopper-vel": "the family's d = 5: the paper's (spec benchmarks.md); binds (maml κ = 0 at "
    "1.67·d in docs/results/reproduce, small budget)",
    "swimmer-vel": "recalibrated, d = 0.3: the paper's d = 5 (spec benchmarks.md, the family's "
    "built-in) cannot bind with the family's energy cost 0.01·Σa² (J_c ≤ 1.73 for every "
    "policy); d = ρ·J_c(unconstrained) = 0.6 × 0.507 (maml κ = 0 at the small budget, mean over "
    "25 training-task draws of its last 5 meta-iterations; benchmarks/results/"
    "issue23_thresholds.json)",
    "humanoid-dir": "recalibrated, d = 2.3: the paper's d = 20 (spec benchmarks.md, the "
    "family's built-in) is not reached (J_c ≤ 23.6 only with every joint saturated for 200 "
    "steps; every algorithm below 0.27·d in docs/results/reproduce); d = ρ·J_c(unconstrained) "
    "= 0.6 × 3.77 (maml κ = 0 at the small budget, as for swimmer-vel; benchmarks/results/"
    "issue23_thresholds.json)",
}
#: The setting of each learner the main table (and the meta-test figure and the words) shows,
#: one rule for every learner: ``best-within-d`` (the setting with the highest mean reward at
#: step K among those whose worst cost — the upper end of its 95% interval over seeds — is at
#: most d; where none is, the setting with the lowest such upper end, flagged) or ``default``
#: (each learner at its defaults). ``best-within-d`` because the defaults are not comparable
#: (safe-meta-dual's margin 0.3 is its most conservative setting, meta-crpo's tightening 0 its
#: least); its caveat, stated in the report: the setting is chosen on the same test tasks it is
#: reported on.
MAIN_TABLE_RULE = "best-within-d"
MAIN_TABLE_RULES = ("best-within-d", "default")
#: The paper's scenarios whose built-in d cannot bind and that have no d of their own in
#: :data:`THRESHOLDS` (every algorithm below 0.27·d in docs/results/reproduce): the frontier
#: leaves them out, the report says so.
NOT_BINDING = tuple(s for s in ("swimmer-vel", "humanoid-dir") if s not in THRESHOLDS)
#: The scenarios whose constraint binds: the frontier's (issue 23: "on every scenario whose
#: constraint binds").
BINDING_SCENARIOS = tuple(s for s in SCENARIOS if s not in NOT_BINDING)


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
        # issue 23: every frontier setting gets the main grid's 3 seeds (the worst cost's
        # interval over seeds is the frontier's x), on every scenario whose constraint binds
        frontier_seeds=3,
        frontier_scenarios=BINDING_SCENARIOS,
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
        frontier_scenarios=BINDING_SCENARIOS,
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
    def result_spec(self) -> dict[str, Any]:
        """:attr:`spec` without what only names the cell's role (whether its setting is the
        main grid's default): two specs equal here give the same result, so a finished cell
        whose role changed (maml's κ = 1, a frontier point until issue 23, now the main grid's
        default) is not run again; see :func:`same_result_spec`."""
        return result_spec(self.spec)

    @property
    def file_name(self) -> str:
        return self.id.replace("/", "__").replace(" ", "_") + ".json"


def result_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """``spec`` as JSON (what a record holds) without ``knob.default`` (see
    :attr:`Cell.result_spec`)."""
    out = json.loads(json.dumps(spec, sort_keys=True, default=str))
    if isinstance(out.get("knob"), dict):
        out["knob"].pop("default", None)
    return out


def same_result_spec(record_spec: dict[str, Any] | None, cell: Cell) -> bool:
    """Whether a record's spec gives ``cell``'s result (equal but for the cell's role)."""
    return isinstance(record_spec, dict) and result_spec(record_spec) == cell.result_spec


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


def knob_key(algo: str, knob: Knob | None = None) -> tuple[str, str, bool]:
    """(config key, label, is_fallback) of ``algo``'s ``knob`` (default: its primary knob), as
    the installed code has it."""
    knob = KNOBS[algo] if knob is None else knob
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


def knob_overrides(algo: str, value: float, thresholds, knob: Knob | None = None) -> dict[str, Any]:
    """The TrainConfig overrides that set ``algo``'s ``knob`` (default: its primary knob) to
    ``value``."""
    knob = KNOBS[algo] if knob is None else knob
    key, _, fallback = knob_key(algo, knob)
    if key == "threshold_tightening":
        if not value:
            return {}
        return {"task_overrides": {"thresholds": [(1.0 - value) * float(d) for d in thresholds]}}
    if fallback and knob.transform == "one_minus":
        value = 1.0 - value
    section, _, name = key.partition(".")
    return {section: {name: round(float(value), 10)}}


def frontier_settings(algo: str) -> list[tuple[Knob, float]]:
    """``algo``'s settings in run order: (primary knob, default) — the main grid's, every knob
    at its default — then each knob's other values, one knob at a time (the others at their
    defaults)."""
    knobs = LEARNER_KNOBS[algo]
    out = [(knobs[0], knobs[0].default)]
    for knob in knobs:
        out += [(knob, v) for v in knob.values if v != knob.default]
    return out


def setting_overrides(algo: str, knob: Knob, value: float, thresholds) -> dict[str, Any]:
    """The TrainConfig overrides of one setting: the primary knob at its default (what the
    one-knob grid's cells had), then ``knob`` at ``value``. A secondary knob at its default sets
    nothing, so its default must be the config's (``tests``: test_reproduce_frontier)."""
    from safemeta.config import merge

    primary = KNOBS[algo]
    base = knob_overrides(algo, primary.default, thresholds, primary)
    if knob is primary:
        return knob_overrides(algo, value, thresholds, primary)
    return merge(base, knob_overrides(algo, value, thresholds, knob))


def variant_name(knob: Knob, value: float) -> str:
    """The setting's name in cell ids and run directories, e.g. ``margin=0.1``."""
    return f"{knob.short}={knob_label(value)}"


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
    if scenario in THRESHOLDS:  # the reproduction's own d (THRESHOLD_SOURCES says why)
        base.setdefault("task_overrides", {})["thresholds"] = [
            float(x) for x in THRESHOLDS[scenario]
        ]
    base = merge(base, dict(budget.learner_overrides).get(algo, {}))
    return merge(base, overrides)


def nominal_thresholds(scenario: str, budget: Budget) -> list[float] | None:
    """The thresholds d every cell of ``scenario`` is measured against: the reproduction's own
    (:data:`THRESHOLDS`) or the family's (None when the family cannot be made here)."""
    from safemeta import tasks

    if scenario in THRESHOLDS:
        return [float(x) for x in THRESHOLDS[scenario]]

    try:
        kw = {"horizon": budget.horizon} if budget.horizon is not None else {}
        fam = tasks.make(scenario, **kw)
    except UserError:
        return None
    return [float(x) for x in fam.thresholds]


def train_cell_id(scenario: str, algo: str, variant: str, seed: int) -> str:
    return f"train/{scenario}/{algo}/{variant}/s{seed}"


def default_variant(algo: str) -> str:
    return variant_name(KNOBS[algo], KNOBS[algo].default)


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
            for knob, value in frontier_settings(algo):
                key, label, fallback = knob_key(algo, knob)
                is_default = knob is KNOBS[algo] and value == knob.default
                kind = "grid" if is_default else "frontier"
                if not is_default and not _runs_frontier(scenario, budget):
                    continue
                n = seeds if is_default else min(seeds, budget.frontier_seeds)
                variant = variant_name(knob, value)
                over = setting_overrides(algo, knob, value, d_for_knobs)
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
                                # the knob this setting varies (the main grid's cell: the
                                # primary knob; the same fields as the one-knob grid's, so
                                # unchanged cells keep their spec hash)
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
