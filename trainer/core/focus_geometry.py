"""The requirements' geometry (``trainer.core.focus`` re-exports it): cyclic crops on the torus, the footprint's
level, block averages, the stereographic disc histograms, the splat of texel footprints and the panel's line.
Pure numpy (it runs inside Blender).
"""

from __future__ import annotations

import math

import numpy as np

from .decoder import stereographic
from .errors import FocusError

DEFAULT_MARGIN = 2          # texels added on each side of the used texels' rectangle
DEFAULT_QUANTILE = 0.1      # the level resolves the footprint of all but this share of the seen pixels
DEFAULT_BINS = 16           # bins per axis of the stereographic histograms (the square [-1, 1]^2)
_EDGE = 1e-6               # texels: a footprint box that ends this close to a texel edge does not reach over it
LEVEL_TOLERANCE = 1e-3      # a footprint within 0.1 % below 2^L still counts as 2^L (rounding of the geometry)


# -- derived quantities (pure numpy) -------------------------------------------------------------
def cyclic_crop(used: np.ndarray, margin: int = DEFAULT_MARGIN) -> tuple[int, int, bool]:
    """The shortest cyclic interval (start, length, wraps) of ``used`` (1-D bool over a repeating axis of
    ``n``), widened by ``margin`` on each side: it is the complement of the longest run of unused indices
    (the seam counts as no boundary, since texture coordinates repeat). All used, or the margin closing the
    gap: (0, n, False). Nothing used: a FocusError."""
    used = np.asarray(used, dtype=bool).ravel()
    n = used.size
    if n == 0 or not used.any():
        raise FocusError(None, "no texel is used: nothing to crop")
    if used.all():
        return 0, n, False
    # longest cyclic run of False: unroll twice
    twice = np.concatenate([used, used])
    best_len, best_end, run = 0, 0, 0
    for i, u in enumerate(twice):
        run = 0 if u else run + 1
        if run > best_len:
            best_len, best_end = min(run, n), i
    gap_start = (best_end - best_len + 1) % n
    start = (gap_start + best_len) % n          # first used index after the gap
    length = n - best_len
    margin = max(int(margin), 0)
    if length + 2 * margin >= n:
        return 0, n, False
    start = (start - margin) % n
    length += 2 * margin
    return int(start), int(length), bool(start + length > n)


def crop_indices(start: int, length: int, n: int) -> np.ndarray:
    """The indices ``start .. start + length - 1`` modulo ``n`` (the texels of a possibly wrapping crop)."""
    return (int(start) + np.arange(int(length))) % int(n)


def nowrap_interval(used: np.ndarray, margin: int = DEFAULT_MARGIN) -> tuple[int, int]:
    """(start, length) of the smallest interval inside ``0 .. n - 1`` holding the used indices, widened by
    ``margin`` on each side and clamped to the grid (the seam is an edge here: used texels on both sides of
    it give the whole axis)."""
    idx = np.flatnonzero(np.asarray(used, dtype=bool).ravel())
    if idx.size == 0:
        raise FocusError(None, "no texel is used: nothing to crop")
    n = np.asarray(used).size
    lo, hi = max(int(idx[0]) - int(margin), 0), min(int(idx[-1]) + int(margin), n - 1)
    return lo, hi - lo + 1


def aligned_crop(crop, level: int, height: int, width: int) -> tuple[int, int, int, int]:
    """``crop`` (x, y, w, h) widened to whole 2^level blocks of the grid (block edges at multiples of 2^level),
    so that block-averaging the crop gives the same blocks as block-averaging the whole tile. Wrapping crops
    stay wrapping (x + w may exceed W); a crop that would reach the whole axis becomes it."""
    f = 1 << int(level)
    x, y, w, h = (int(v) for v in crop)

    def widen(s, ln, n):
        e = s + ln
        s2, e2 = (s // f) * f, -(-e // f) * f
        if e2 - s2 >= (n // f) * f:
            return 0, (n // f) * f
        return s2 % n, e2 - s2

    x, w = widen(x, w, width)
    y, h = widen(y, h, height)
    return x, y, w, h


def block_average(values: np.ndarray, level: int) -> np.ndarray:
    """(H, W, ...) -> (H >> level, W >> level, ...): the mean of each 2^level x 2^level block (the honest
    filtered appearance at that distance; trailing rows / columns that fill no block are dropped)."""
    values = np.asarray(values)
    f = 1 << int(level)
    if f == 1:
        return values
    h, w = values.shape[0] // f, values.shape[1] // f
    if h < 1 or w < 1:
        raise FocusError(None, f"level {level} is coarser than the {values.shape[1]} x {values.shape[0]} grid")
    v = values[:h * f, :w * f].astype(np.float64)
    return v.reshape((h, f, w, f) + values.shape[2:]).mean(axis=(1, 3))


def footprint_level(footprints: np.ndarray, quantile: float = DEFAULT_QUANTILE, level_max: int = 16) -> int:
    """floor(log2(footprint)) at the ``quantile`` of the footprints (texels per pixel), clamped to 0..level_max:
    blocks of 2^level texels are no wider than the pixel footprint of (1 - quantile) of the seen pixels."""
    fp = np.asarray(footprints, dtype=np.float64)
    fp = fp[np.isfinite(fp) & (fp > 0)]
    if fp.size == 0:
        return 0
    q = float(np.quantile(fp, quantile, method="lower"))   # a measured footprint, not between two
    if q < 1.0:
        return 0
    return int(min(max(math.floor(math.log2(q) + LEVEL_TOLERANCE), 0), max(int(level_max), 0)))


def jacobian_footprint(jacobians: np.ndarray) -> np.ndarray:
    """(N, 2, 2) d(texel x, y) / d(pixel x, y) -> (N,) the smaller singular value: texels per pixel along the
    pixel footprint's narrowest direction (the detail a pixel can still show)."""
    j = np.asarray(jacobians, dtype=np.float64)
    if j.size == 0:
        return np.zeros(0)
    return np.linalg.svd(j, compute_uv=False)[:, -1]


def disc_bins(dirs: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """(ix, iy) bin indices on the ``bins`` x ``bins`` grid over the stereographic square [-1, 1]^2."""
    s = stereographic(np.asarray(dirs, dtype=np.float64).reshape(-1, 3))
    idx = np.clip(np.floor((s + 1.0) * 0.5 * bins).astype(np.int64), 0, bins - 1)
    return idx[:, 0], idx[:, 1]


def disc_histogram(dirs: np.ndarray, weights: np.ndarray | None = None, bins: int = DEFAULT_BINS) -> np.ndarray:
    """(bins, bins) float64 histogram [iy, ix] (x fastest, like the closure tables) of directions above the
    horizon on the stereographic disc, normalized to sum 1 (all zero when nothing is above the horizon)."""
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    w = np.ones(len(dirs)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    w = np.where(dirs[:, 2] > 0, w, 0.0)
    ix, iy = disc_bins(dirs, bins)
    hist = np.zeros((bins, bins))
    np.add.at(hist, (iy, ix), w)
    total = hist.sum()
    return hist / total if total > 0 else hist


def theta_deg(dirs: np.ndarray) -> np.ndarray:
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    n = np.linalg.norm(d, axis=1)
    return np.degrees(np.arccos(np.clip(d[:, 2] / np.maximum(n, 1e-300), -1.0, 1.0)))


def _angle_range(theta: np.ndarray, weights: np.ndarray | None = None) -> dict:
    if theta.size == 0:
        return {"theta_deg_min": None, "theta_deg_max": None, "theta_deg_mean": None}
    if weights is not None and np.sum(weights) > 0:
        keep = weights > 0
        theta, weights = theta[keep], weights[keep]
        mean = float(np.average(theta, weights=weights))
    else:
        mean = float(np.mean(theta))
    return {"theta_deg_min": round(float(np.percentile(theta, 1)), 3),
            "theta_deg_max": round(float(np.percentile(theta, 99)), 3), "theta_deg_mean": round(mean, 3)}


def splat_texels(height: int, width: int, texels: np.ndarray, jacobians: np.ndarray, cell: tuple[float, float],
                 weights: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float64 screen share of each texel, sum 1: each seen point stands for a screen cell of
    ``cell = (cx, cy)`` pixels around it, whose texel-space bounding box (from the Jacobian) gets the point's
    weight spread evenly, modulo the tile (texture coordinates repeat)."""
    out = np.zeros((height, width))
    texels = np.asarray(texels, dtype=np.float64).reshape(-1, 2)
    jac = np.abs(np.asarray(jacobians, dtype=np.float64).reshape(-1, 2, 2))
    w = np.ones(len(texels)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    cx, cy = float(cell[0]), float(cell[1])
    ex = 0.5 * (jac[:, 0, 0] * cx + jac[:, 0, 1] * cy)
    ey = 0.5 * (jac[:, 1, 0] * cx + jac[:, 1, 1] * cy)
    for (x, y), hx, hy, wt in zip(texels, ex, ey, w):
        if not (wt > 0 and np.isfinite(x) and np.isfinite(y)):
            continue
        # half-open boxes: texel c is covered when [c, c + 1) meets [x - hx, x + hx] (an edge touch does not count)
        c0, r0 = math.floor(x - hx + _EDGE), math.floor(y - hy + _EDGE)
        c1, r1 = max(math.ceil(x + hx - _EDGE) - 1, c0), max(math.ceil(y + hy - _EDGE) - 1, r0)
        cols = np.arange(width) if c1 - c0 + 1 >= width else np.arange(c0, c1 + 1) % width
        rows = np.arange(height) if r1 - r0 + 1 >= height else np.arange(r0, r1 + 1) % height
        out[np.ix_(rows, cols)] += wt / (rows.size * cols.size)
    total = out.sum()
    return out / total if total > 0 else out


def summary_line(coverage: float, views: dict, level: int) -> str:
    """The panel's line, e.g. "uses 38 % of the texels, views 10-60 degrees, level 1 suffices"."""
    lo, hi = views.get("theta_deg_min"), views.get("theta_deg_max")
    if lo is None:
        view = "no view above the horizon"
    else:
        lo_r, hi_r = round(lo), round(hi)
        view = f"views {lo_r} degrees" if lo_r == hi_r else f"views {lo_r}-{hi_r} degrees"
    pct = coverage * 100.0
    used = f"{pct:.0f} %" if pct >= 1 or pct == 0 else f"{pct:.1g} %"
    lev = f"level {level} suffices" if level > 0 else "full resolution (level 0) needed"
    return f"uses {used} of the texels, {view}, {lev}"
