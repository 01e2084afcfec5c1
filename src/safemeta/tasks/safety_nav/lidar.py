"""Safety-Gymnasium's pseudo-lidar, vectorised over copies and objects (numpy).

Safety-Gymnasium (``BaseTask._obs_lidar_pseudo``, lidar type ``pseudo`` with aliasing, the
default of every navigation task) reads, for each object at robot-frame offset ``(ex, ey)``
(the world offset ``(ox − px, oy − py, −pz)`` times the robot's rotation matrix, first two
components):

- distance ``d = |(ex, ey)|``, angle ``a = atan2(ey, ex) mod 2π``;
- bin ``k = floor(a / s)`` with ``s = 2π / B``; reading ``r = max(0, D − d) / D`` (``D`` = range);
- bin ``k`` keeps ``max(·, r)``; with aliasing, ``f = (a − k s) / s``, bin ``k + 1`` keeps
  ``max(·, f r)`` and bin ``k − 1`` keeps ``max(·, (1 − f) r)`` (indices modulo B).

Each bin keeps the largest value over the objects. (This is not a linear interpolation between
neighbouring bins: the share ``1 − f`` goes to the bin *before* ``k``.)
"""

from __future__ import annotations

import numpy as np


def robot_frame_offsets(
    ox: np.ndarray, oy: np.ndarray, pos: np.ndarray, mat: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Robot-frame ``(ex, ey)`` of objects at world ``(ox, oy, 0)``, each of shape (N, K).

    Args:
        ox, oy: object positions (N, K) [m].
        pos: robot body positions (N, 3) [m].
        mat: robot rotation matrices (N, 3, 3) (body to world).
    """
    dx = ox - pos[:, 0:1]
    dy = oy - pos[:, 1:2]
    dz = -pos[:, 2:3]
    # row vector times matrix: e_j = Σ_i d_i mat[i, j]
    ex = dx * mat[:, 0:1, 0] + dy * mat[:, 1:2, 0] + dz * mat[:, 2:3, 0]
    ey = dx * mat[:, 0:1, 1] + dy * mat[:, 1:2, 1] + dz * mat[:, 2:3, 1]
    return ex, ey


def pseudo_lidar(
    ex: np.ndarray, ey: np.ndarray, num_bins: int, max_dist: float, out: np.ndarray | None = None
) -> np.ndarray:
    """The lidar (N, B) of objects at robot-frame offsets ``ex``, ``ey`` (N, K); see the module."""
    n = ex.shape[0]
    if out is None:
        out = np.zeros((n, num_bins))
    else:
        out.fill(0.0)
    dist = np.hypot(ex, ey)
    angle = np.mod(np.arctan2(ey, ex), 2.0 * np.pi)
    size = 2.0 * np.pi / num_bins
    k = (angle / size).astype(np.intp)
    k %= num_bins  # (an angle rounded up to 2π would otherwise index bin B)
    alias = (angle - size * k) / size
    reading = np.maximum(0.0, max_dist - dist) / max_dist
    base = (np.arange(n) * num_bins)[:, None]
    flat = out.reshape(-1)
    np.maximum.at(flat, (base + k).reshape(-1), reading.reshape(-1))
    np.maximum.at(flat, (base + (k + 1) % num_bins).reshape(-1), (alias * reading).reshape(-1))
    np.maximum.at(
        flat, (base + (k - 1) % num_bins).reshape(-1), ((1.0 - alias) * reading).reshape(-1)
    )
    return out
