"""Checkpoints of a run directory, and loading a trained run from its newest one.

``checkpoints/ckpt-<iteration>.pt`` (the last ``checkpoint.keep``) are written atomically and
read with ``torch.load(weights_only=True)``, which never executes code from the file.
"""

from __future__ import annotations

import copy
import io
import os
import warnings
from pathlib import Path
from typing import Any

from safemeta._io import atomic_write_bytes
from safemeta.config import from_dict, load_yaml
from safemeta.errors import UserError
from safemeta.experiments.runs.build import _torch, build
from safemeta.experiments.runs.config import TrainConfig

CHECKPOINT_FORMAT = "safemeta-checkpoint-1"


class IncompleteRunWarning(UserWarning):
    """A run whose training stopped before its planned iterations is loaded (adapt, test, ...)."""


def _ckpt_dir(run_dir: Path) -> Path:
    return run_dir / "checkpoints"


def snapshot(iteration: int, learner, sampler) -> dict[str, Any]:
    """Everything that determines the iterations after ``iteration`` (a deep copy: the live
    parameters keep changing), ready for :func:`write_checkpoint`."""
    return {
        "format": CHECKPOINT_FORMAT,
        "iteration": int(iteration),
        "learner": copy.deepcopy(learner.state_dict()),
        "sampler": dict(sampler.state_dict()),
    }


def save_checkpoint(run_dir: Path, iteration: int, learner, sampler, keep: int) -> Path:
    """Write the current state as ``ckpt-<iteration>.pt`` (atomically; keeps the last ``keep``)."""
    return write_checkpoint(run_dir, snapshot(iteration, learner, sampler), keep)


def checkpoint_name(iteration: int) -> str:
    """``ckpt-<iteration>.pt`` (six digits); the state before iteration 0 is ``ckpt-initial.pt``."""
    return "ckpt-initial.pt" if iteration < 0 else f"ckpt-{iteration:06d}.pt"


def _checkpoint_order(path: Path) -> int:
    """The iteration a checkpoint file holds, from its name (initial: −1; unknown names last)."""
    stem = path.stem[len("ckpt-") :]
    if stem == "initial":
        return -1
    try:
        return int(stem)
    except ValueError:
        return -2


def _checkpoints(run_dir: Path) -> list[Path]:
    """The checkpoint files of ``run_dir``, oldest first (by iteration, not by name)."""
    return sorted(_ckpt_dir(run_dir).glob("ckpt-*.pt"), key=_checkpoint_order)


def write_checkpoint(run_dir: Path, state: dict[str, Any], keep: int) -> Path:
    """Write a :func:`snapshot` atomically and delete all but the ``keep`` newest checkpoints."""
    torch = _torch()
    iteration = int(state["iteration"])
    buf = io.BytesIO()
    torch.save(state, buf)
    path = _ckpt_dir(run_dir) / checkpoint_name(iteration)
    atomic_write_bytes(path, buf.getvalue())
    for old in _checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(run_dir: Path) -> dict[str, Any] | None:
    """The newest readable checkpoint, or ``None`` when there is none.

    Files are read with ``torch.load(weights_only=True)``, which refuses pickled code (a
    malicious ``ckpt-*.pt`` is unreadable, never executed). Unreadable or incomplete newer
    checkpoints are skipped with one warning that names them and the earlier one used.

    Raises:
        UserError: checkpoint files exist but none is readable (resuming from scratch would
            silently discard the run); the message names each file and why it is unreadable.
    """
    torch = _torch()
    paths = _checkpoints(run_dir)[::-1]
    skipped: list[str] = []
    for path in paths:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            _check_checkpoint(state)
        except Exception as exc:  # noqa: BLE001 - any unreadable file is skipped
            reason = " ".join(str(exc).split()).split(". ")[0][:160]  # its first sentence
            skipped.append(f"{path.name} is unreadable or incomplete ({type(exc).__name__}: "
                           f"{reason})")  # fmt: skip
            continue
        if skipped:
            warnings.warn(
                f"checkpoint {'; '.join(skipped)}; using the earlier {path.name}", stacklevel=2
            )
        return state
    if paths:
        which = (
            "its only checkpoint is unreadable"
            if len(paths) == 1
            else f"none of its {len(paths)} checkpoints is readable"
        )
        raise UserError(
            f"cannot load the run '{run_dir}': {which}, and there is no earlier checkpoint to "
            f"fall back to (checkpoint {'; '.join(skipped)}); restore one from a backup or start "
            "a new run with another --out"
        )
    return None


def _check_checkpoint(state: Any) -> None:
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"not a {CHECKPOINT_FORMAT} file")
    for key in ("iteration", "learner", "sampler"):
        if key not in state:
            raise ValueError(f"the checkpoint has no '{key}'")
    if not isinstance(state["learner"], dict) or not isinstance(state["sampler"], dict):
        raise ValueError("the checkpoint's 'learner' and 'sampler' must be mappings")
    int(state["iteration"])


def finished_iterations(run_dir: str | os.PathLike) -> int:
    """How many iterations the newest readable checkpoint of ``run_dir`` has finished."""
    state = load_checkpoint(Path(run_dir))
    return 0 if state is None else int(state["iteration"]) + 1


# --- loading a trained run ----------------------------------------------------------------------
def _run_dir_error(run_dir: Path) -> UserError:
    """The error for a path that is not a run directory, saying what to pass instead."""
    if run_dir.is_file() or run_dir.parent.name == "checkpoints":
        where = run_dir.parent.parent if run_dir.parent.name == "checkpoints" else run_dir.parent
        return UserError(
            f"'{run_dir}' is a file, not a run directory: pass the run directory (the folder "
            f"holding config.yaml and checkpoints/), e.g. '{where}'"
        )
    return UserError(f"'{run_dir}' is not a run directory (no config.yaml); train one first")


def load_run(run_dir: str | os.PathLike):
    """(config, family, learner) of a run directory, with the newest checkpoint loaded."""
    return load_run_state(run_dir)[:3]


def load_run_state(run_dir: str | os.PathLike):
    """(config, family, learner, finished): :func:`load_run` and the number of iterations its
    checkpoint has finished. A run whose training stopped before ``config.iterations`` gives an
    :class:`IncompleteRunWarning` (one line, saying how far it got)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise _run_dir_error(run_dir)
    config = from_dict(TrainConfig, load_yaml(run_dir / "config.yaml"))
    state = load_checkpoint(run_dir)
    if state is None:
        raise UserError(f"'{run_dir}' has no readable checkpoint; resume training first")
    try:
        family, learner, sampler = build(config, backend="local")  # meta-test samples locally
    except UserError as exc:
        if not str(exc).startswith("unknown task family") or config.task_family:
            raise
        raise UserError(
            f"the run's task family '{config.tasks}' is not registered in this process (it was "
            "registered from Python, e.g. in a script or notebook, which safemeta cannot import "
            "again): pass --family-module MODULE (a module that registers it when imported; "
            "in Python: safemeta.load(run, family_module=...)), or train with a task_family: "
            "section in the config"
        ) from exc
    sampler.close()
    learner.load_state_dict(state["learner"])
    finished = int(state["iteration"]) + 1
    warn_if_incomplete(run_dir, finished, config.iterations)
    return config, family, learner, finished


def warn_if_incomplete(run: Any, finished: int | None, planned: int | None) -> None:
    """Warn (:class:`IncompleteRunWarning`) when ``finished`` < ``planned`` iterations."""
    if finished is None or planned is None or finished >= planned:
        return
    warnings.warn(
        IncompleteRunWarning(
            f"the meta-policy of run '{run}' was trained for {finished} of its {planned} planned "
            f"iterations (training stopped early); continue it with `safemeta train --resume "
            f"{run}`"
        ),
        stacklevel=3,
    )
