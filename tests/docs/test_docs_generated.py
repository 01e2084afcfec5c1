"""The generated reference pages equal what scripts/gen_docs.py makes from the code now."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _gen_docs():
    spec = importlib.util.spec_from_file_location("gen_docs", ROOT / "scripts" / "gen_docs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_generated_reference_pages_are_current():
    gen = _gen_docs()
    for path, expected in gen.generated().items():
        rel = path.relative_to(ROOT)
        assert path.exists(), f"{rel} is missing; run `{gen.REGENERATE}`"
        assert path.read_text(encoding="utf-8") == expected, (
            f"{rel} is stale (the CLI or a config class changed); run `{gen.REGENERATE}` "
            "and commit the result"
        )


def test_cli_reference_names_every_command_and_flag():
    from safemeta.cli import build_parser

    gen = _gen_docs()
    text = gen.cli_markdown()
    for name, _, sub in gen._subcommands(build_parser()):
        assert f"## {name}" in text
        for action in sub._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"`{flag}`" in text, (name, flag)


def test_config_reference_names_every_key():
    import dataclasses

    from safemeta.adaptation.base import get_rule, rules
    from safemeta.experiments.config import TrainConfig

    text = _gen_docs().config_markdown()

    def keys(cls, prefix=""):
        for f in dataclasses.fields(cls):
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else None
            if dataclasses.is_dataclass(default):
                yield from keys(type(default), f"{prefix}{f.name}.")
            else:
                yield f"{prefix}{f.name}"

    for key in keys(TrainConfig):
        assert f"`{key}`" in text, key
    for rule in rules():
        _, cls = get_rule(rule)
        if cls is not None:
            for key in keys(cls, "adaptation."):
                assert f"`{key}`" in text, key
