"""The scene's requirements file ``NAME.focus.json`` (+ ``NAME.focus.npz``): what one shot needs of a BTF.

Written by the add-on's scene analysis (``blender_addon/scene_analysis.py``, operator ``nbtf.analyze_scene``),
read by ``fit --focus FILE``. The format is specified in docs/focus.md; numpy only (it runs inside Blender).

    FOCUS_VERSION: int
    @dataclass Requirements: height, width, crop, crop_nowrap, wraps, coverage, level, level_max, footprint,
        views, lights, margin, quantile, bins, asset, scene, hits, rays, the arrays (texel_weights,
        texel_coords, footprints, view_dirs, light_dirs, light_weights; None without the .npz), path
    build_requirements(height, width, texels, jacobians, view_dirs, light_dirs, light_weights, lights, cell)
    write_requirements(req, path) -> pathlib.Path           # atomic; JSON + .npz
    read_requirements(path) -> Requirements                 # validates, FocusError naming the file
    check_asset(req, manifest_or_asset), check_source(req, height, width, n_configs=None) -> (x0, y0)
    cyclic_crop(used, margin), nowrap_interval(used, margin), crop_indices(start, length, n),
    aligned_crop(crop, level, height, width), block_average(values, level)
    footprint_level(footprints, quantile, level_max), jacobian_footprint(jacobians)
    pair_samples(req), view_histogram(req), light_histogram(req), disc_histogram(dirs, weights, bins)
    config_weights(req, light_dirs, view_dirs, floor) -> (n_configs,) mean 1

Conventions (as the material's): texel (row r, column c), row 0 at the top (the asset maps' EXR order);
continuous texel coordinates ``(x, y) = (u' W, (1 - v') H)`` where ``(u', v')`` are the texture coordinates after
the material's Mapping (so texel ``(r, c) = (floor(y) mod H, floor(x) mod W)``); directions in the tangent frame
of the shaders (x = +u, y = +v, z = the shading normal).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import tempfile

import numpy as np

from .decoder import stereographic
from .errors import NBTFError

FOCUS_VERSION = 1
SUPPORTED_VERSIONS = (1,)
FORMAT_NAME = "nbtf-focus"
SUFFIX = ".focus.json"
NPZ_SUFFIX = ".focus.npz"
DEFAULT_MARGIN = 2          # texels added on each side of the used texels' rectangle
DEFAULT_QUANTILE = 0.1      # the level resolves the footprint of all but this share of the seen pixels
DEFAULT_BINS = 16           # bins per axis of the stereographic histograms (the square [-1, 1]^2)
_EDGE = 1e-6               # texels: a footprint box that ends this close to a texel edge does not reach over it
LEVEL_TOLERANCE = 1e-3      # a footprint within 0.1 % below 2^L still counts as 2^L (rounding of the geometry)
ARRAYS = ("texel_weights", "texel_coords", "footprints", "view_dirs", "light_dirs", "light_weights")


class FocusError(NBTFError):
    """A requirements file is missing, malformed, or belongs to another asset or source."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


@dataclasses.dataclass
class Requirements:
    """What one shot needs of a BTF; every derived field (crop, level, ...) comes from :func:`build_requirements`.

    Arrays (``N`` seen points, ``L`` lights): ``texel_weights`` (H, W) float32, sum 1 (screen share of each
    texel of one tile); ``texel_coords`` (N, 2) float32 each point's continuous (x, y) texel coordinates
    in one tile ([0, W) x [0, H)); ``footprints`` (N,) float32 texels per pixel; ``view_dirs`` (N, 3) and ``light_dirs``
    (N, L, 3) float32 unit tangent-space directions; ``light_weights`` (N, L) float32 >= 0 (each light's
    irradiance at normal incidence there, relative across lights and points; shadowed or below the
    triangle: 0). None when read without the ``.npz`` (then only the JSON's derived fields are known)."""

    height: int
    width: int
    crop: tuple[int, int, int, int]            # x, y, w, h at level 0; x + w may exceed W (wraps the seam)
    crop_nowrap: tuple[int, int, int, int]     # the used texels + margin, clamped inside the grid (no seam)
    wraps: tuple[bool, bool]                   # (x, y): whether ``crop`` crosses the tile's seam
    coverage: float                            # share of the tile's texels seen (texel_weights > 0)
    level: int                                 # coarsest level 2^level x 2^level that resolves the footprint
    level_max: int
    footprint: dict                            # quantile, texels_per_pixel (at it), min, median, max
    views: dict                                # theta_deg_min/max (1st / 99th percentile), mean, below_horizon
    lights: list                               # [{name, kind, weight, theta_deg_min, theta_deg_max}]
    margin: int = DEFAULT_MARGIN
    quantile: float = DEFAULT_QUANTILE
    bins: int = DEFAULT_BINS
    asset: dict = dataclasses.field(default_factory=dict)
    scene: dict = dataclasses.field(default_factory=dict)
    hits: int = 0
    rays: int = 0
    texel_weights: np.ndarray | None = None
    texel_coords: np.ndarray | None = None
    footprints: np.ndarray | None = None
    view_dirs: np.ndarray | None = None
    light_dirs: np.ndarray | None = None
    light_weights: np.ndarray | None = None
    path: pathlib.Path | None = None
    extra: dict = dataclasses.field(default_factory=dict)   # unknown keys of a read file, kept

    @property
    def has_arrays(self) -> bool:
        return self.texel_weights is not None

    @property
    def used(self) -> np.ndarray:
        """(H, W) bool: the texels the shot sees."""
        self._need_arrays("the texel mask")
        return self.texel_weights > 0

    def _need_arrays(self, what: str) -> None:
        if not self.has_arrays:
            raise FocusError(self.path, f"{what} needs the arrays file ({NPZ_SUFFIX}), which was not read")

    def summary(self) -> str:
        return summary_line(self.coverage, self.views, self.level)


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


def build_requirements(height: int, width: int, texels, jacobians, view_dirs, light_dirs=None,
                       light_weights=None, lights=None, cell=(1.0, 1.0), *, margin: int = DEFAULT_MARGIN,
                       quantile: float = DEFAULT_QUANTILE, bins: int = DEFAULT_BINS, asset: dict | None = None,
                       scene: dict | None = None, rays: int = 0) -> Requirements:
    """The requirements of ``N`` seen points of a tile of ``height x width`` texels.

    ``texels`` (N, 2): continuous (x, y) texel coordinates (unwrapped: any real number; the tile repeats);
    ``jacobians`` (N, 2, 2): d(x, y) / d(pixel x, pixel y) (column 0 per pixel to the right, 1 per pixel up);
    ``view_dirs`` (N, 3) tangent-space towards the camera; ``light_dirs`` (N, L, 3) towards each light;
    ``light_weights`` (N, L) >= 0; ``lights``: [{name, kind}] (L); ``cell``: the screen cell (pixels) each
    point stands for. No point: FocusError (never an empty file)."""
    height, width = int(height), int(width)
    if height < 1 or width < 1:
        raise FocusError(None, f"the texel grid must be positive, got {width} x {height}")
    texels = np.asarray(texels, dtype=np.float64).reshape(-1, 2)
    n = len(texels)
    if n == 0:
        raise FocusError(None, "the camera sees none of the material's surface: nothing to require")
    jacobians = np.asarray(jacobians, dtype=np.float64).reshape(n, 2, 2)
    view_dirs = np.asarray(view_dirs, dtype=np.float64).reshape(n, 3)
    if light_dirs is None:
        light_dirs = np.zeros((n, 0, 3))
    light_dirs = np.asarray(light_dirs, dtype=np.float64).reshape(n, -1, 3)
    n_lights = light_dirs.shape[1]
    light_weights = np.ones((n, n_lights)) if light_weights is None else \
        np.asarray(light_weights, dtype=np.float64).reshape(n, n_lights)
    lights = [dict(x) for x in (lights or [{"name": f"light {i}", "kind": "unknown"} for i in range(n_lights)])]
    if len(lights) != n_lights:
        raise FocusError(None, f"{len(lights)} light descriptions for {n_lights} light directions")
    for name, arr in (("texels", texels), ("jacobians", jacobians), ("view_dirs", view_dirs),
                      ("light_dirs", light_dirs), ("light_weights", light_weights)):
        if not np.all(np.isfinite(arr)):
            raise FocusError(None, f"{name} holds NaN or Inf")
    if np.any(light_weights < 0):
        raise FocusError(None, "light_weights must be >= 0")
    view_dirs = view_dirs / np.maximum(np.linalg.norm(view_dirs, axis=1, keepdims=True), 1e-300)
    light_dirs = light_dirs / np.maximum(np.linalg.norm(light_dirs, axis=2, keepdims=True), 1e-300)

    tw = splat_texels(height, width, texels, jacobians, cell)
    used = tw > 0
    x0, w, wrap_x = cyclic_crop(used.any(axis=0), margin)
    y0, h, wrap_y = cyclic_crop(used.any(axis=1), margin)
    nx0, nw = nowrap_interval(used.any(axis=0), margin)
    ny0, nh = nowrap_interval(used.any(axis=1), margin)
    footprints = jacobian_footprint(jacobians)
    level_max = int(math.floor(math.log2(min(height, width))))
    level = footprint_level(footprints, quantile, level_max)
    q = float(np.quantile(footprints, quantile, method="lower"))
    above = view_dirs[:, 2] > 0
    views = _angle_range(theta_deg(view_dirs[above]))
    views["below_horizon"] = round(float(1.0 - above.mean()), 6)
    total_light = light_weights.sum()
    for i, lo in enumerate(lights):
        wl = light_weights[:, i] * above
        lo.update(_angle_range(theta_deg(light_dirs[:, i]), wl))
        lo["weight"] = round(float(wl.sum() / total_light), 6) if total_light > 0 else 0.0
    return Requirements(
        height=height, width=width, crop=(x0, y0, w, h), crop_nowrap=(nx0, ny0, nw, nh), wraps=(wrap_x, wrap_y),
        coverage=float(used.mean()), level=level, level_max=level_max,
        footprint={"quantile": float(quantile), "texels_per_pixel": round(q, 6),
                   "min": round(float(footprints.min()), 6), "median": round(float(np.median(footprints)), 6),
                   "max": round(float(footprints.max()), 6), "measure": "smaller singular value of d texel / d pixel"},
        views=views, lights=lights, margin=int(margin), quantile=float(quantile), bins=int(bins),
        asset=dict(asset or {}), scene=dict(scene or {}), hits=n, rays=int(rays or n),
        texel_weights=tw.astype(np.float32), footprints=footprints.astype(np.float32),
        texel_coords=np.mod(texels, [width, height]).astype(np.float32),
        view_dirs=view_dirs.astype(np.float32), light_dirs=light_dirs.astype(np.float32),
        light_weights=light_weights.astype(np.float32))


# -- (wi, wo) weighting -----------------------------------------------------------------------------
def view_histogram(req: Requirements, bins: int | None = None) -> np.ndarray:
    """(bins, bins) [iy, ix] share of the seen points per view-disc bin (sum 1)."""
    req._need_arrays("the view histogram")
    return disc_histogram(req.view_dirs, None, bins or req.bins)


def light_histogram(req: Requirements, bins: int | None = None) -> np.ndarray:
    """(bins, bins) [iy, ix] irradiance share per light-disc bin over every seen point and light (sum 1;
    points whose view is below the horizon do not count)."""
    req._need_arrays("the light histogram")
    n, n_l = req.light_weights.shape
    w = req.light_weights * (req.view_dirs[:, 2:3] > 0)
    return disc_histogram(req.light_dirs.reshape(-1, 3), w.reshape(-1), bins or req.bins)


def pair_samples(req: Requirements) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(wi (M, 3), wo (M, 3), weight (M,)): every (light, view) pair of the shot, the weight its light's share
    (0 below either horizon), summing to 1 (all zero when no light reaches a seen point)."""
    req._need_arrays("the (wi, wo) pairs")
    n, n_l = req.light_weights.shape
    wo = np.repeat(req.view_dirs.astype(np.float64), n_l, axis=0)
    wi = req.light_dirs.astype(np.float64).reshape(-1, 3)
    w = req.light_weights.astype(np.float64).reshape(-1) * (wo[:, 2] > 0) * (wi[:, 2] > 0)
    total = w.sum()
    return wi, wo, (w / total if total > 0 else w)


def config_weights(req: Requirements, light_dirs: np.ndarray, view_dirs: np.ndarray, floor: float = 0.1,
                   chunk: int = 256) -> np.ndarray:
    """Loss weights (n_configs,) of a sampling's configurations (tangent-space ``light_dirs``, ``view_dirs``,
    (n, 3) each), mean 1: each (wi, wo) pair of the shot goes to its nearest configuration (squared distance
    on the stereographic discs, summed over light and view), then ``floor + (1 - floor) * scene`` with both
    parts of mean 1, so every configuration keeps at least ``floor``. A shot without any lit pair (closure
    mode's unlit scene, or no light) weights by the view alone: each seen wo goes to the configurations of its
    nearest view direction, light ignored."""
    if not 0.0 <= floor <= 1.0:
        raise FocusError(req.path, f"the weight floor must be in 0..1, got {floor}")
    li = stereographic(np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3))
    vo = stereographic(np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3))
    n_cfg = len(li)
    if n_cfg == 0 or len(vo) != n_cfg:
        raise FocusError(req.path, f"light_dirs and view_dirs must be (n, 3) of the same n, got {len(li)}, {len(vo)}")
    wi, wo, w = pair_samples(req)
    scene = np.zeros(n_cfg)
    if w.sum() > 0:
        keys = np.concatenate([stereographic(wi), stereographic(wo)], axis=1)[w > 0]
        table = np.concatenate([li, vo], axis=1)
        w = w[w > 0]
    else:   # view only
        above = req.view_dirs[:, 2] > 0
        keys = stereographic(req.view_dirs[above].astype(np.float64))
        table = vo
        w = np.ones(len(keys))
    if len(keys):
        keys_r = np.round(keys, 4)
        uniq, inverse = np.unique(keys_r, axis=0, return_inverse=True)
        mass = np.bincount(inverse.ravel(), weights=w, minlength=len(uniq))
        for s in range(0, len(uniq), chunk):
            k = uniq[s:s + chunk]
            d = ((k[:, None, :] - table[None, :, :]) ** 2).sum(axis=2)
            best = d.min(axis=1, keepdims=True)
            ties = d <= best + 1e-12          # a view-only key hits every light of its view: spread evenly
            share = ties / ties.sum(axis=1, keepdims=True)
            scene += (share * mass[s:s + chunk, None]).sum(axis=0)
    if scene.sum() <= 0:
        return np.ones(n_cfg)
    scene = scene * (n_cfg / scene.sum())
    return floor + (1.0 - floor) * scene


# -- checks against what it is applied to ------------------------------------------------------------
def check_asset(req: Requirements, manifest) -> None:
    """Refuse ``req`` for an asset (its manifest dict, or an Asset) of another name or texel grid."""
    man = getattr(manifest, "manifest", manifest) or {}
    name = man.get("name", getattr(manifest, "name", None))
    h = man.get("height", getattr(manifest, "height", None))
    w = man.get("width", getattr(manifest, "width", None))
    want = req.asset.get("name")
    if want is not None and name is not None and want != name:
        raise FocusError(req.path, f"the requirements are for asset {want!r}, not {name!r}: analyze the scene "
                                   "again with this asset")
    if h is not None and w is not None and (int(h), int(w)) != (req.height, req.width):
        raise FocusError(req.path, f"the requirements are for a {req.width} x {req.height} texel grid, the asset "
                                   f"{name!r} has {int(w)} x {int(h)}: analyze the scene again")


def check_source(req: Requirements, height: int, width: int, n_configs: int | None = None) -> tuple[int, int]:
    """The (x0, y0) offset of the requirements' grid in a source of ``height x width`` texels (and
    ``n_configs`` configurations): (0, 0) when the grid is the source's; the asset's recorded source crop when
    the source is the uncropped one it was cut from. Anything else: FocusError naming the file."""
    shape = req.asset.get("source_shape")
    if n_configs is not None and shape and len(shape) >= 3 and int(shape[2]) != int(n_configs):
        raise FocusError(req.path, f"the requirements were made for a source of {int(shape[2])} configurations, "
                                   f"this one has {int(n_configs)}: another sample or sampling")
    if (int(height), int(width)) == (req.height, req.width):
        return 0, 0
    crop = req.asset.get("source_crop")
    uncropped = req.asset.get("source_uncropped_shape")
    if crop and uncropped and (int(height), int(width)) == (int(uncropped[0]), int(uncropped[1])) \
            and (int(crop[2]), int(crop[3])) == (req.width, req.height):
        return int(crop[0]), int(crop[1])
    raise FocusError(req.path, f"the requirements are for a {req.width} x {req.height} texel grid, the source has "
                               f"{int(width)} x {int(height)}: another sample size (analyze the scene again)")


# -- file ------------------------------------------------------------------------------------------
def requirements_path(folder, name: str) -> pathlib.Path:
    """``folder/NAME.focus.json`` (the name made safe for a file)."""
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in (name or "scene")).strip(".") or "scene"
    return pathlib.Path(folder) / f"{safe}{SUFFIX}"


def _npz_path(path: pathlib.Path) -> pathlib.Path:
    name = path.name[:-len(SUFFIX)] if path.name.endswith(SUFFIX) else path.stem
    return path.with_name(name + NPZ_SUFFIX)


def to_json(req: Requirements, npz_name: str | None) -> dict:
    doc = dict(req.extra)
    from . import __version__  # noqa: PLC0415
    doc.update({
        "format": FORMAT_NAME, "focus_version": FOCUS_VERSION, "height": req.height, "width": req.width,
        "asset": req.asset, "scene": req.scene, "hits": req.hits, "rays": req.rays,
        "texels": {"coverage": round(req.coverage, 6), "crop": list(req.crop), "crop_nowrap": list(req.crop_nowrap),
                   "wraps": list(req.wraps), "margin": req.margin},
        "footprint": req.footprint, "level": req.level, "level_max": req.level_max, "views": req.views,
        "lights": req.lights, "bins": req.bins, "summary": req.summary(),
        "created_by": f"neural-btf trainer {__version__}"})
    if npz_name is not None:
        n, n_l = (0, 0) if req.light_weights is None else req.light_weights.shape
        doc["arrays"] = {"file": npz_name, "names": list(ARRAYS), "points": int(n), "lights": int(n_l)}
    return doc


def write_requirements(req: Requirements, path) -> pathlib.Path:
    """Write ``path`` (``NAME.focus.json``) and, with arrays, ``NAME.focus.npz`` beside it; each atomically
    (temporary file, then ``os.replace``; the .npz first, so a JSON never names a missing array file)."""
    path = pathlib.Path(path)
    if not path.name.endswith(SUFFIX):
        raise FocusError(path, f"a requirements file's name ends in {SUFFIX}")
    if req.hits <= 0:
        raise FocusError(path, "refusing to write requirements without a single seen point")
    path.parent.mkdir(parents=True, exist_ok=True)
    npz_name = None
    if req.has_arrays:
        npz = _npz_path(path)
        _atomic(npz, lambda f: np.savez_compressed(f, **{k: getattr(req, k) for k in ARRAYS}))
        npz_name = npz.name
    text = json.dumps(to_json(req, npz_name), indent=1)
    _atomic(path, lambda f: f.write(text.encode("utf-8")))
    req.path = path
    return path


def _atomic(path: pathlib.Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _field(doc: dict, key: str, kind, path, where: str = ""):
    if key not in doc:
        raise FocusError(path, f"missing field {where}{key!r}")
    value = doc[key]
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise FocusError(path, f"field {where}{key!r} must be an integer, got {value!r}")
    if kind is float and (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)):
        raise FocusError(path, f"field {where}{key!r} must be a finite number, got {value!r}")
    if kind in (dict, list, str) and not isinstance(value, kind):
        raise FocusError(path, f"field {where}{key!r} must be a {kind.__name__}, got {type(value).__name__}")
    return value


def _rect(doc: dict, key: str, path, height: int, width: int, nowrap: bool) -> tuple[int, int, int, int]:
    rect = _field(doc, key, list, path, "texels.")
    if len(rect) != 4 or not all(isinstance(v, int) and not isinstance(v, bool) for v in rect):
        raise FocusError(path, f"field texels.{key!r} must be four integers [x, y, w, h], got {rect!r}")
    x, y, w, h = rect
    if not (0 <= x < width and 0 <= y < height and 1 <= w <= width and 1 <= h <= height):
        raise FocusError(path, f"field texels.{key!r} {rect} does not fit the {width} x {height} texel grid")
    if nowrap and (x + w > width or y + h > height):
        raise FocusError(path, f"field texels.{key!r} {rect} crosses the grid's edge")
    return x, y, w, h


def read_requirements(path) -> Requirements:
    """Read and validate a requirements file (and its arrays file, when it names one)."""
    path = pathlib.Path(path)
    if path.is_dir():
        raise FocusError(path, f"is a folder, not a requirements file (*{SUFFIX})")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FocusError(path, "no such requirements file (Analyze Scene writes it)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FocusError(path, f"cannot read: {exc}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FocusError(path, f"invalid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise FocusError(path, "not a requirements file (the JSON is not an object)")
    if doc.get("format") != FORMAT_NAME:
        raise FocusError(path, f"not a requirements file (format {doc.get('format')!r}, expected {FORMAT_NAME!r})")
    version = doc.get("focus_version")
    if version not in SUPPORTED_VERSIONS:
        raise FocusError(path, f"unsupported focus version {version!r} (this reader supports "
                               f"{', '.join(map(str, SUPPORTED_VERSIONS))})")
    height, width = _field(doc, "height", int, path), _field(doc, "width", int, path)
    if height < 1 or width < 1:
        raise FocusError(path, f"the texel grid must be positive, got {width} x {height}")
    texels = _field(doc, "texels", dict, path)
    coverage = _field(texels, "coverage", float, path, "texels.")
    if not 0.0 < coverage <= 1.0:
        raise FocusError(path, f"field 'texels.coverage' must be in (0, 1], got {coverage}")
    crop = _rect(texels, "crop", path, height, width, nowrap=False)
    crop_nowrap = _rect(texels, "crop_nowrap", path, height, width, nowrap=True)
    wraps = _field(texels, "wraps", list, path, "texels.")
    if len(wraps) != 2 or not all(isinstance(v, bool) for v in wraps):
        raise FocusError(path, f"field 'texels.wraps' must be two booleans, got {wraps!r}")
    if tuple(wraps) != (crop[0] + crop[2] > width, crop[1] + crop[3] > height):
        raise FocusError(path, f"field 'texels.wraps' {wraps} disagrees with the crop {list(crop)}")
    margin = _field(texels, "margin", int, path, "texels.")
    level = _field(doc, "level", int, path)
    level_max = _field(doc, "level_max", int, path)
    if not 0 <= level <= level_max or (1 << level_max) > min(height, width):
        raise FocusError(path, f"level {level} (level_max {level_max}) outside 0..log2(min({width}, {height}))")
    footprint = _field(doc, "footprint", dict, path)
    quantile = _field(footprint, "quantile", float, path, "footprint.")
    _field(footprint, "texels_per_pixel", float, path, "footprint.")
    views = _field(doc, "views", dict, path)
    lights = _field(doc, "lights", list, path)
    if not all(isinstance(lo, dict) and isinstance(lo.get("name"), str) for lo in lights):
        raise FocusError(path, "field 'lights' must be a list of objects with a 'name'")
    asset = _field(doc, "asset", dict, path)
    scene = _field(doc, "scene", dict, path)
    hits = _field(doc, "hits", int, path)
    if hits < 1:
        raise FocusError(path, "holds no seen point (hits 0): analyze a shot that sees the material")
    bins = _field(doc, "bins", int, path)
    if not 1 <= bins <= 256:
        raise FocusError(path, f"field 'bins' must be in 1..256, got {bins}")
    known = {"format", "focus_version", "height", "width", "asset", "scene", "hits", "rays", "texels", "footprint",
             "level", "level_max", "views", "lights", "bins", "summary", "created_by", "arrays"}
    req = Requirements(height=height, width=width, crop=crop, crop_nowrap=crop_nowrap, wraps=tuple(wraps),
                       coverage=float(coverage), level=level, level_max=level_max, footprint=footprint, views=views,
                       lights=lights, margin=margin, quantile=float(quantile), bins=bins, asset=asset, scene=scene,
                       hits=hits, rays=int(doc.get("rays", hits)), path=path,
                       extra={k: v for k, v in doc.items() if k not in known})
    if "arrays" in doc:
        _read_arrays(req, _field(doc, "arrays", dict, path), path, len(lights))
    return req


def _read_arrays(req: Requirements, info: dict, path: pathlib.Path, n_lights: int) -> None:
    name = _field(info, "file", str, path, "arrays.")
    if not name or "/" in name or "\\" in name or name.startswith(".") or os.path.isabs(name):
        raise FocusError(path, f"field 'arrays.file' must be a plain file name beside it, got {name!r}")
    npz = path.parent / name
    try:
        with np.load(npz, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in ARRAYS if k in data.files}
    except FileNotFoundError:
        raise FocusError(npz, f"the arrays file named by {path.name} is missing") from None
    except (OSError, ValueError) as exc:
        raise FocusError(npz, f"cannot read the arrays: {exc}") from None
    missing = [k for k in ARRAYS if k not in arrays]
    if missing:
        raise FocusError(npz, f"missing arrays {', '.join(missing)}")
    n = req.hits
    want = {"texel_weights": (req.height, req.width), "texel_coords": (n, 2), "footprints": (n,),
            "view_dirs": (n, 3),
            "light_dirs": (n, n_lights, 3), "light_weights": (n, n_lights)}
    for k, shape in want.items():
        a = arrays[k]
        if a.dtype.kind != "f":
            raise FocusError(npz, f"array {k!r} must be float, got {a.dtype}")
        if a.shape != shape:
            what = "the texel grid of the JSON" if k == "texel_weights" else "the JSON's hits and lights"
            raise FocusError(npz, f"array {k!r} has shape {a.shape}, expected {shape} ({what})")
        if not np.all(np.isfinite(a)):
            raise FocusError(npz, f"array {k!r} holds NaN or Inf")
    if np.any(arrays["texel_weights"] < 0) or np.any(arrays["light_weights"] < 0):
        raise FocusError(npz, "negative weights")
    tc = arrays["texel_coords"]
    if tc.size and (tc.min() < 0 or tc[:, 0].max() > req.width or tc[:, 1].max() > req.height):
        raise FocusError(npz, f"array 'texel_coords' leaves the {req.width} x {req.height} tile")
    if not np.any(arrays["texel_weights"] > 0):
        raise FocusError(npz, "array 'texel_weights' is all zero: no texel is used")
    for k, a in arrays.items():
        setattr(req, k, a.astype(np.float32))
