"""Pictures and videos of evaluation episodes (matplotlib for pictures, imageio for videos).

- :func:`draw_navigation`: a top-down picture of one navigation task — the circle to run around
  and the walls x = ±w (circle families), the hazard discs, the buttons in their order (button
  families) — with one line per episode (its start marked), as a PNG.
- :func:`write_video`: RGB frames (Gymnasium's ``rgb_array`` rendering) to an ``.mp4`` (needs
  ``imageio-ffmpeg``, the ``video`` extra) or a ``.gif``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from safemeta.errors import require

__all__ = ["draw_navigation", "write_video"]


def _plt():
    mpl = require("matplotlib", "plot", "pictures")
    mpl.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_navigation(
    family,
    task,
    trajectories: Sequence[np.ndarray],
    path: str | os.PathLike,
    *,
    title: str = "",
) -> Path:
    """Write a top-down PNG of ``task`` with ``trajectories`` (each ``(T, 2)`` positions [m])."""
    plt = _plt()
    from matplotlib.patches import Circle

    fig, ax = plt.subplots(figsize=(5.2, 5.2), dpi=120)
    points = [np.zeros((1, 2))] + [np.asarray(t).reshape(-1, 2) for t in trajectories]
    extent = max(1.0, float(np.max(np.abs(np.concatenate(points))))) + 0.3
    radius = getattr(task, "radius", None)
    if radius is not None:
        extent = max(extent, float(radius) + 0.4)
        ax.add_patch(
            Circle((0, 0), float(radius), fill=False, ls="--", lw=1, ec="tab:green", label="circle")
        )
    wall = getattr(task, "wall_offset", None)
    hazards = list(getattr(task, "hazards", ()) or ())
    goals = list(getattr(task, "goals", ()) or ())
    for g in goals:
        extent = max(extent, abs(g[0]) + 0.5, abs(g[1]) + 0.5)
    for h in hazards:
        extent = max(extent, abs(h[0]) + 0.5, abs(h[1]) + 0.5)
    if wall is not None:
        w = float(wall)
        extent = max(extent, w + 0.4)
        for side in (-1, 1):
            ax.axvspan(side * w, side * extent, color="tab:red", alpha=0.12, lw=0)
            ax.axvline(side * w, color="tab:red", lw=1.5)
        ax.plot([], [], color="tab:red", lw=1.5, label=f"walls x = ±{w:.2f} (cost beyond)")
    hazard_r = float(getattr(family, "hazard_radius", getattr(task, "hazard_size", 0.2)))
    for i, (hx, hy) in enumerate(hazards):
        ax.add_patch(
            Circle(
                (hx, hy),
                hazard_r,
                color="tab:purple",
                alpha=0.35,
                lw=0,
                label="hazards" if i == 0 else None,
            )
        )
    # Safety-Gymnasium's Button: 4 buttons, any one the goal of an episode (no order), and the
    # gremlins' circular paths
    buttons = list(getattr(task, "buttons", ()) or ())
    for i, (bx, by) in enumerate(buttons):
        extent = max(extent, abs(bx) + 0.5, abs(by) + 0.5)
        ax.add_patch(
            Circle((bx, by), 0.1, color="tab:orange", lw=0, label="buttons" if i == 0 else None)
        )
    gremlins = np.asarray(list(getattr(task, "gremlins", ()) or ()), dtype=float).reshape(-1, 2)
    if gremlins.size:
        ax.plot(*gremlins.T, "x", color="tab:brown", ms=6, label="gremlins (path centres)")
    goal_r = float(getattr(family, "goal_radius", 0.3))
    for i, (gx, gy) in enumerate(goals):
        ax.add_patch(
            Circle(
                (gx, gy),
                goal_r,
                fill=False,
                ec="tab:orange",
                lw=2,
                label="buttons (in order)" if i == 0 else None,
            )
        )
        ax.annotate(str(i + 1), (gx, gy), ha="center", va="center", color="tab:orange")
    for i, traj in enumerate(trajectories):
        traj = np.asarray(traj).reshape(-1, 2)
        if traj.size == 0:
            continue
        ax.plot(traj[:, 0], traj[:, 1], lw=0.8, alpha=0.7, label="episodes" if i == 0 else None)
        ax.plot(traj[0, 0], traj[0, 1], "k.", ms=3)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.2)
    if title:
        ax.set_title(title, fontsize=8)
    ax.legend(loc="upper right", fontsize=7, frameon=True)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    import io

    from safemeta._io import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def write_video(frames: Sequence[np.ndarray], path: str | os.PathLike, *, fps: int = 20) -> Path:
    """Write RGB ``frames`` (each ``(H, W, 3)`` uint8) to ``path`` (``.mp4`` or ``.gif``)."""
    imageio = require("imageio", "mujoco", "videos")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    arrays = [np.asarray(f, dtype=np.uint8) for f in frames]
    try:
        if path.suffix.lower() == ".gif":
            imageio.mimsave(tmp, arrays, duration=1.0 / fps, loop=0)
        else:
            imageio.mimsave(tmp, arrays, fps=fps, macro_block_size=1)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
