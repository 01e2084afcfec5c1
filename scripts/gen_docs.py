#!/usr/bin/env python
"""Generate the reference pages of the documentation from the code, so that they cannot drift.

    python scripts/gen_docs.py           # (re)write docs/reference/cli.md and config.md
    python scripts/gen_docs.py --check   # exit 1 (and say which file) if a committed page is stale

- ``docs/reference/cli.md`` from the argparse parser :func:`safemeta.cli.build_parser` (every
  command, every flag with its type, default and help) and the exit-code constants of
  :mod:`safemeta.cli`;
- ``docs/reference/config.md`` from the configuration dataclasses (:class:`TrainConfig` with its
  nested sections, including :class:`MetaConfig`, and the config class of every registered
  adaptation rule, e.g. :class:`DualConfig` under ``adaptation.``) via
  :func:`safemeta.config.reference_table`.

The output depends only on the code (no terminal width, no Python-version-specific argparse help
formatting, no dates). ``tests/docs/test_generated.py`` runs the ``--check``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI_PAGE = ROOT / "docs" / "reference" / "cli.md"
CONFIG_PAGE = ROOT / "docs" / "reference" / "config.md"
REGENERATE = "python scripts/gen_docs.py"

_TYPE_NAMES = {
    "_positive_int": "positive integer",
    "_nonneg_int": "non-negative integer",
    "int": "integer",
    "float": "number",
    "str": "string",
}


def _cell(text: object) -> str:
    """Text safe inside a Markdown table cell."""
    return str(text).replace("|", "\\|").replace("\n", " ")


# --- CLI ----------------------------------------------------------------------------------------
def _subcommands(parser: argparse.ArgumentParser):
    """[(name, help, subparser)] in the order the commands were added."""
    for action in parser._actions:  # argparse has no public accessor for sub-commands
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            return [(name, helps.get(name, ""), sub) for name, sub in action.choices.items()]
    return []


def _is_flag(action: argparse.Action) -> bool:
    return action.nargs == 0


def _value_name(action: argparse.Action) -> str:
    return action.metavar or action.dest.upper()


def _type_name(action: argparse.Action) -> str:
    if _is_flag(action):
        return "flag"
    if action.choices:
        return "one of " + ", ".join(f"`{c}`" for c in action.choices)
    tp = action.type
    name = getattr(tp, "__name__", None) if tp is not None else "str"
    return _TYPE_NAMES.get(name, name or "string")


def _default(action: argparse.Action) -> str:
    if action.required:
        return "(required)"
    if _is_flag(action):
        return "off"
    if action.default is None or action.default == argparse.SUPPRESS:
        return "—"
    return f"`{action.default}`"


def _usage(prog: str, parser: argparse.ArgumentParser) -> str:
    parts = [prog]
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction) or not action.option_strings:
            continue
        flag = action.option_strings[-1]
        text = flag if _is_flag(action) else f"{flag} {_value_name(action)}"
        parts.append(text if action.required else f"[{text}]")
    return " ".join(parts)


def _options_table(parser: argparse.ArgumentParser) -> list[str]:
    rows = ["| option | value | default | meaning |", "|---|---|---|---|"]
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction) or not action.option_strings:
            continue
        names = ", ".join(f"`{s}`" for s in action.option_strings)
        value = _type_name(action) if _is_flag(action) else f"`{_value_name(action)}`: "
        if not _is_flag(action):
            value += _type_name(action)
        rows.append(f"| {names} | {value} | {_default(action)} | {_cell(action.help or '')} |")
    return rows


#: What each exit-code constant means (constants are read from the code, meanings from here; a
#: constant without an entry fails the generation, so a new code cannot go undocumented).
EXIT_MEANINGS = {
    "EXIT_OK": "success",
    "EXIT_CHECK_FAILED": 'reserved for "the command finished but a check it reports failed"; '
    "also Python's own code for an uncaught exception (a traceback: a bug)",
    "EXIT_USER_ERROR": "user error: a bad flag, config key, task family or file, or a missing "
    "optional extra; one line `safemeta: error: ...` on stderr, never a traceback (also: no "
    "command given)",
    "EXIT_ENV_SIGNAL": "`train`, `demo`, `compare`: an environment returned NaN or inf (the "
    "task, step and signal are named); finished iterations are checkpointed",
    "EXIT_INFEASIBLE": "`train`, `demo`, `compare`: no safe meta-policy was found — the paper's "
    "Assumption 1 (a common safe policy) appears to fail (`InfeasibleError`, after "
    "`meta.infeasible_patience` iterations without progress)",
    "EXIT_WORKER_FAILED": "`train`, `demo`, `compare`: a sampling worker (process or Ray "
    "back-end) died twice on the same tasks",
    "EXIT_INTERRUPTED": "interrupted (Ctrl-C); `train` first saves a checkpoint that "
    "`safemeta train --resume DIR` continues from",
}


def exit_codes() -> list[tuple[int, str]]:
    """(code, meaning) of every ``EXIT_*`` constant of the CLI modules, sorted by code."""
    import importlib

    codes: dict[str, int] = {}
    for module in ("safemeta.cli", "safemeta.experiments.commands"):
        mod = importlib.import_module(module)
        codes.update({k: v for k, v in vars(mod).items() if k.startswith("EXIT_")})
    missing = sorted(set(codes) - set(EXIT_MEANINGS))
    if missing:
        raise SystemExit(f"gen_docs: add a meaning for {', '.join(missing)} to EXIT_MEANINGS")
    return sorted((code, EXIT_MEANINGS[name]) for name, code in codes.items())


def cli_markdown() -> str:
    from safemeta import cli

    parser = cli.build_parser()
    commands = _subcommands(parser)
    out = [
        "# Command-line reference",
        "",
        "<!-- Generated by `python scripts/gen_docs.py` from `safemeta.cli.build_parser()`;"
        " do not edit by hand (tests/docs/test_generated.py checks it). -->",
        "",
        "`safemeta COMMAND [OPTIONS]`, or `python -m safemeta COMMAND [OPTIONS]`. "
        "`safemeta --help` and `safemeta COMMAND --help` print the same information; "
        "`safemeta --version` prints the version.",
        "",
        "| command | what it does |",
        "|---|---|",
    ]
    for name, help_text, _ in commands:
        out.append(f"| [`{name}`](#{name}) | {_cell(help_text)} |")
    out += ["", "## Exit codes", "", "| code | meaning |", "|---|---|"]
    out += [f"| {code} | {meaning} |" for code, meaning in exit_codes()]
    out.append("")
    for name, help_text, sub in commands:
        out += [f"## {name}", ""]
        description = sub.description or help_text
        if description:
            out += [_cell(description), ""]
        out += ["```text", _usage(f"safemeta {name}", sub), "```", ""]
        out += _options_table(sub)
        out.append("")
    return "\n".join(out)


# --- configuration ------------------------------------------------------------------------------
def _ranges(cls: type, prefix: str = "") -> dict[str, str]:
    """{key: allowed values} from the fields' ``option`` metadata (bounds; choices are in the
    meaning column already), nested dataclasses flattened as in ``reference_table``."""
    import dataclasses
    import typing

    out: dict[str, str] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(hints[f.name]):
            out.update(_ranges(hints[f.name], prefix=f"{key}."))
            continue
        meta = f.metadata
        low, high = meta.get("low"), meta.get("high")
        parts = []
        if low is not None:
            parts.append(f"{'>' if meta.get('low_open') else '≥'} {low:g}")
        if high is not None:
            parts.append(f"{'<' if meta.get('high_open') else '≤'} {high:g}")
        out[key] = ", ".join(parts) if parts else ""
    return out


def _config_table(cls: type, prefix: str = "") -> list[str]:
    from safemeta.config import reference_table

    ranges = _ranges(cls, prefix)
    rows = ["| key | type | default | allowed | meaning |", "|---|---|---|---|---|"]
    for key, tp, default, meaning in reference_table(cls, prefix=prefix):
        rows.append(
            f"| `{key}` | {_cell(tp)} | `{_cell(default)}` | {ranges.get(key, '')} "
            f"| {_cell(meaning)} |"
        )
    return rows


EXAMPLE_CONFIG = """\
# example: a smaller run with a stricter adaptation step
tasks: point-circle
iterations: 50
tasks_per_iteration: 8
adaptation: {coef_mode: calibrated, target_kl: 0.02, violation_allowance: 0.0}
meta: {meta_cost_margin: 0.3}
test: {num_tasks: 10, steps: 5}
"""


def _checked_example() -> str:
    """The example config, validated with the real loader (so the page never shows a bad one)."""
    import yaml

    from safemeta.config import from_dict
    from safemeta.experiments.config import TrainConfig

    from_dict(TrainConfig, yaml.safe_load(EXAMPLE_CONFIG))
    return EXAMPLE_CONFIG.rstrip("\n")


def _doc_first_line(obj: object) -> str:
    return (obj.__doc__ or "").strip().splitlines()[0] if obj.__doc__ else ""


def config_markdown() -> str:
    from safemeta.adaptation.base import get_rule, rules
    from safemeta.experiments.config import TrainConfig
    from safemeta.meta.base import MetaConfig, get_learner, learners

    out = [
        "# Configuration reference",
        "",
        "<!-- Generated by `python scripts/gen_docs.py` from the configuration dataclasses;"
        " do not edit by hand (tests/docs/test_generated.py checks it). -->",
        "",
        "A run is configured by one YAML mapping, given with `safemeta train --config FILE`; "
        "command-line flags (`--tasks`, `--algo`, `--iterations`, `--seed`) override the file. "
        "Unknown keys, wrong types and out-of-range values stop with exit code 2 and a message "
        "naming the key. Nested sections are YAML mappings (`meta: {max_kl: 0.02}`); the "
        "tables write them with dots (`meta.max_kl`). The run directory's `config.yaml` holds "
        "every key, defaults filled in.",
        "",
        "```yaml",
        _checked_example(),
        "```",
        "",
        "## Run (`TrainConfig`)",
        "",
        _doc_first_line(TrainConfig),
        "",
        *_config_table(TrainConfig),
        "",
        "The `meta.*` keys are the fields of `MetaConfig` "
        f"({_doc_first_line(MetaConfig).rstrip('.')}).",
        "",
        "## Adaptation rules (`adaptation:`)",
        "",
        "The `adaptation` mapping holds the options of the meta-learner's adaptation rule. "
        "Meta-learners and their rules:",
        "",
        "| `algo` | adaptation rule |",
        "|---|---|",
    ]
    own = []  # learners with their own options instead of a rule's (safe-pce)
    for name in learners():
        rule = getattr(get_learner(name), "rule_name", None)
        cls = getattr(get_learner(name), "config_class", None)
        if cls is not None:
            own.append((name, cls))
            out.append(f"| `{name}` | its own options (`{cls.__name__}`, below) |")
        else:
            out.append(f"| `{name}` | {f'`{rule}`' if rule else '—'} |")
    out += [
        "",
        "A rule's `batched` option of earlier versions is now `meta.batched_adaptation` (the "
        "choice of the rule's batched entry point is made by the learner, for every rule, "
        "and in Python by `adapt_tasks(..., batched=...)`): in a run config, `--set` or a "
        "learner's adaptation mapping, `adaptation.batched` still works, moved there with a "
        "DeprecationWarning; built into a rule config alone it is ignored, with the same "
        "warning.",
        "",
    ]
    for name, cls in own:
        out += [
            f"### Learner `{name}` (`{cls.__name__}`)",
            "",
            _doc_first_line(cls),
            "",
            *_config_table(cls, prefix="adaptation."),
            "",
        ]
    for rule_name in rules():
        _, cls = get_rule(rule_name)
        if cls is None:
            continue
        out += [
            f"### Rule `{rule_name}` (`{cls.__name__}`)",
            "",
            _doc_first_line(cls),
            "",
            *_config_table(cls, prefix="adaptation."),
            "",
        ]
    return "\n".join(out)


# --- main ---------------------------------------------------------------------------------------
PAGES = {CLI_PAGE: cli_markdown, CONFIG_PAGE: config_markdown}


def generated() -> dict[Path, str]:
    """{path: expected content} of every generated page."""
    return {path: fn().rstrip("\n") + "\n" for path, fn in PAGES.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="fail if a committed page is stale")
    args = ap.parse_args(argv)
    stale = []
    for path, text in generated().items():
        current = path.read_text(encoding="utf-8") if path.exists() else None
        if current == text:
            continue
        if args.check:
            stale.append(path)
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text, encoding="utf-8")
            print(f"wrote {path.relative_to(ROOT)}")
    if stale:
        names = ", ".join(str(p.relative_to(ROOT)) for p in stale)
        print(f"stale generated docs: {names}; run `{REGENERATE}`", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
