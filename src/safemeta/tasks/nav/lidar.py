"""Lidar-like observations in the robot frame, vectorised over copies (numpy).

``B`` bins cover the full circle around the robot; bin ``k`` is centred on the direction
``φ_k = 2πk / B`` measured counter-clockwise from the robot's heading (bin 0 looks straight
ahead). A reading is ``max(0, 1 − dist / max_dist)`` (1 at contact, 0 at ``max_dist`` or beyond).

- :func:`point_lidar` (objects that are points: circle centre, goal, hazard centres): an object at
  robot-frame angle ``a`` between the centres of bins ``k`` and ``k + 1`` puts
  ``(1 − f)·reading`` in bin ``k`` and ``f·reading`` in bin ``k + 1``, ``f = a·B/2π − k``
  (linear interpolation, so the direction is resolved finer than one bin); each bin keeps the
  largest value over the objects.
- :func:`wall_lidar` (the two vertical lines ``x = ±w``): a true ray cast along each bin centre
  direction; each ray reads the first wall it meets.
"""

from __future__ import annotations

import numpy as np

_NO_HIT = 1e6  # a distance [m] that reads 0 for any sensible max_dist (finite in float32)


def bin_directions(num_bins: int, dtype: type = np.float64) -> np.ndarray:
    """``[cos φ_k; sin φ_k]`` of the bin centres, shape (2, num_bins)."""
    phi = 2.0 * np.pi * np.arange(num_bins) / num_bins
    return np.stack([np.cos(phi), np.sin(phi)]).astype(dtype)


def point_lidar(
    dx: np.ndarray,
    dy: np.ndarray,
    heading: np.ndarray,
    max_dist: float,
    out: np.ndarray,
) -> np.ndarray:
    """Pseudo-lidar of point objects, written into ``out`` (N, B), which is returned.

    Works in the dtype of the inputs (the environments use float32 for speed).

    Args:
        dx, dy: world-frame offsets object − robot [m], shape (N,) for one object per copy or
            (N, K) for K objects per copy.
        heading: robot heading θ [rad], shape (N,).
        max_dist: range of the sensor [m].
        out: array (N, B), C-contiguous; overwritten.
    """
    n, num_bins = out.shape
    if dx.ndim == 2:
        heading = heading[:, None]
    d2 = dx * dx
    d2 += dy * dy
    reading = np.sqrt(d2, out=d2)
    reading *= -1.0 / max_dist
    reading += 1.0
    np.maximum(reading, 0.0, out=reading)
    # robot-frame bearing in units of bins; bins are centred on multiples of 2π/B
    pos = np.arctan2(dy, dx)
    pos -= heading
    pos *= num_bins / (2.0 * np.pi)
    low = np.floor(pos)
    frac = np.subtract(pos, low, out=pos)
    k0 = low.astype(np.intp)
    k0 %= num_bins
    k1 = k0 + 1
    k1[k1 == num_bins] = 0
    hi = frac
    hi *= reading
    lo = np.subtract(reading, hi, out=reading)
    out.fill(0.0)
    if dx.ndim == 1:
        rows = np.arange(n)
        out[rows, k0] = lo
        out[rows, k1] = hi  # k1 != k0 because B >= 2
    else:
        base = (np.arange(n) * num_bins)[:, None]
        flat = out.reshape(-1)
        k0 += base
        k1 += base
        np.maximum.at(flat, k0.reshape(-1), lo.reshape(-1))
        np.maximum.at(flat, k1.reshape(-1), hi.reshape(-1))
    return out


def wall_lidar(
    x: np.ndarray,
    wall: np.ndarray,
    cos_h: np.ndarray,
    sin_h: np.ndarray,
    directions: np.ndarray,
    max_dist: float,
    out: np.ndarray,
) -> np.ndarray:
    """Ray-cast lidar of the walls ``x = ±wall``, written into ``out`` (N, B), which is returned.

    Works in the dtype of the inputs (the environments use float32 for speed).

    Args:
        x: robot x position [m], shape (N,).
        wall: wall offset w > 0 [m] per copy, shape (N,).
        cos_h, sin_h: cosine and sine of the robot heading, shape (N,).
        directions: :func:`bin_directions` (2, B), in the dtype of ``out``.
        max_dist: range of the sensor [m].
        out: array (N, B); overwritten.
    """
    # world-frame x component of each ray direction, cos(θ + φ_k), (N, B), as one matmul
    rot = np.empty((x.shape[0], 2), dtype=out.dtype)
    rot[:, 0] = cos_h
    rot[:, 1] = sin_h
    rot[:, 1] *= -1.0
    ray_x = rot @ directions
    # distance along +x (resp. −x) to the first wall in that direction, over max_dist
    scale = 1.0 / max_dist
    ahead_pos = np.where(x < -wall, -wall - x, np.where(x < wall, wall - x, _NO_HIT)) * scale
    ahead_neg = np.where(x > wall, x - wall, np.where(x > -wall, x + wall, _NO_HIT)) * scale
    gap = np.where(ray_x > 0.0, ahead_pos[:, None], ahead_neg[:, None])
    # reading = 1 − gap / |ray_x|, floored at 0 (|ray_x| floored to avoid dividing by 0)
    denom = np.abs(ray_x, out=ray_x)
    denom += 1e-12
    np.divide(gap, denom, out=out)
    np.subtract(1.0, out, out=out)
    np.maximum(out, 0.0, out=out)
    return out
