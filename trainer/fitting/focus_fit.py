"""``fit --focus FILE``: train to what one shot needs (the requirements file of trainer/core/focus.py, docs/focus.md).

    DEFAULT_FLOOR
    @dataclass FocusPlan: path, req, offset, level, crop, floor (+ factor, crop_at_level, tile_at_level, to_json)
    plan_focus(req_or_path, dataset, floor=DEFAULT_FLOOR, level=None) -> FocusPlan   # checks, FocusError
    tile_dataset(dataset, plan, level=None) -> Dataset      # the requirements' tile, block-averaged to a level
    focus_dataset(dataset, plan) -> Dataset                 # what the fit sees: the crop of the tile, at the level
    sampling_weights(plan, sampling) -> (n_configs,)        # the loss weights, mean 1, >= floor
    pad_to_tile(asset, plan)                                # the fitted crop becomes a whole tile, in place
    shot_metrics(asset, dataset, plan, ...) -> dict         # errors over the shot's distribution (benchmarks)

The fit sees the texels the shot uses plus a margin (the crop, on the torus, widened to whole blocks of the
level), block-averaged to the coarsest level that resolves the pixel footprint (the honest filtered
appearance at that distance), with configurations drawn in proportion to the scene's (wi, wo) weights and a
floor, so that views the shot does not see stay plausible. The asset it writes covers the whole tile at that
level: the texels outside the crop repeat the nearest crop texel (on the torus), so a material built from it
maps exactly like one built from a uniform fit (same tile, same physical size). numpy only.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from ..core import focus
from ..core.focus import FocusError, Requirements

# The share of a uniform weight every configuration keeps, chosen by measurement (benchmarks/bench_focus.py;
# docs/focus.md "Choosing the floor"): at 0.1 closure mode's error over random configurations grew to 1.87 x
# that of uniform training on the Principled capture; at 0.3 it stays within 1 x on both test BTFs, for a shot
# error 0.04-0.11 x (the paper's decoder) and 0.26-0.58 x (closure mode) that of uniform training.
DEFAULT_FLOOR = 0.3
UNIFORM_CONFIGS = 512      # shot_metrics: the fixed random configurations of the "uniformly random" error


@dataclasses.dataclass
class FocusPlan:
    """How one requirements file applies to one source."""

    path: str | None
    req: Requirements
    offset: tuple[int, int]            # the tile's (x0, y0) in the source
    level: int                         # trained at 2^level x 2^level blocks
    crop: tuple[int, int, int, int]    # (x, y, w, h) on the tile's torus at level 0, whole blocks of the level
    floor: float

    @property
    def factor(self) -> int:
        return 1 << self.level

    @property
    def crop_at_level(self) -> tuple[int, int, int, int]:
        f = self.factor
        return tuple(int(v) // f for v in self.crop)

    @property
    def tile_at_level(self) -> tuple[int, int]:
        """(height, width) of the tile at the level: the asset's texel grid."""
        return self.req.height // self.factor, self.req.width // self.factor

    def to_json(self) -> dict:
        return {"file": self.path, "level": self.level, "crop": list(self.crop),
                "crop_at_level": list(self.crop_at_level), "tile": [self.req.height, self.req.width],
                "offset": list(self.offset), "floor": self.floor, "coverage": self.req.coverage,
                "requested_level": self.req.level, "summary": self.req.summary()}


def _largest_dividing_level(level: int, height: int, width: int) -> int:
    while level > 0 and (height % (1 << level) or width % (1 << level)):
        level -= 1
    return level


def plan_focus(req_or_path, dataset, floor: float = DEFAULT_FLOOR, level: int | None = None) -> FocusPlan:
    """Check a requirements file against ``dataset`` (the source ``fit`` opened) and plan the fit.

    The level is the file's (or ``level``), lowered to the largest that divides the tile's sides (the asset
    must cover the tile in whole blocks). Refuses another sample size or sampling, a floor outside 0..1,
    a shot without a seen texel, and a file without its arrays."""
    req = focus.read_requirements(req_or_path) if isinstance(req_or_path, (str, os.PathLike)) else req_or_path
    where = req.path
    if not 0.0 <= float(floor) <= 1.0 or not math.isfinite(float(floor)):
        raise FocusError(where, f"--focus-floor must be a share in 0..1, got {floor}")
    req._need_arrays("fit --focus")
    offset = focus.check_source(req, dataset.height, dataset.width, dataset.n_configs)
    if offset[0] + req.width > dataset.width or offset[1] + req.height > dataset.height:
        raise FocusError(where, f"the requirements' {req.width} x {req.height} grid at {offset} does not fit the "
                                f"{dataset.width} x {dataset.height} source: another sample size")
    if not np.any(req.texel_weights > 0):
        raise FocusError(where, "the shot uses no texel: nothing to train")
    want = req.level if level is None else int(level)
    if not 0 <= want <= req.level_max:
        raise FocusError(where, f"--focus-level {want} is outside 0..{req.level_max} for the "
                                f"{req.width} x {req.height} grid")
    lev = _largest_dividing_level(want, req.height, req.width)
    crop = focus.aligned_crop(req.crop, lev, req.height, req.width)
    return FocusPlan(path=None if where is None else os.fspath(where), req=req, offset=tuple(offset), level=lev,
                     crop=tuple(int(v) for v in crop), floor=float(floor))


def tile_dataset(dataset, plan: FocusPlan, level: int | None = None):
    """The requirements' tile of ``dataset`` (its grid at the plan's offset), block-averaged to ``level``
    (default the plan's)."""
    req = plan.req
    tile = dataset
    if (dataset.height, dataset.width) != (req.height, req.width) or plan.offset != (0, 0):
        tile = dataset.crop(plan.offset[0], plan.offset[1], req.width, req.height)
    lev = plan.level if level is None else int(level)
    return tile.downsample(1 << lev) if lev else tile


def focus_dataset(dataset, plan: FocusPlan):
    """What the focused fit sees: the plan's crop of the tile (on the torus), block-averaged to its level."""
    x, y, w, h = plan.crop_at_level
    return tile_dataset(dataset, plan).crop_torus(x, y, w, h)


def sampling_weights(plan: FocusPlan, sampling, floor: float | None = None) -> np.ndarray:
    """The loss weight (n_configs,) of each configuration of ``sampling``: mean 1, at least the floor."""
    return focus.config_weights(plan.req, sampling.light_dirs, sampling.view_dirs,
                                plan.floor if floor is None else float(floor))


def _nearest_on_torus(n: int, start: int, length: int) -> np.ndarray:
    """For each index 0..n-1 the offset (0..length-1) inside the run ``start .. start + length - 1`` (mod n)
    of the nearest index of the run, distances measured around the circle."""
    idx = np.arange(n)
    rel = (idx - start) % n                      # 0..length-1 inside the run
    inside = rel < length
    past = rel - (length - 1)                    # steps past the run's end
    before = n - rel                             # steps before its start
    return np.where(inside, rel, np.where(past <= before, length - 1, 0)).astype(np.int64)


def pad_to_tile(asset, plan: FocusPlan) -> None:
    """Turn an asset fitted on the plan's crop into one covering the whole tile at the plan's level, in place:
    crop texel (r, c) goes to tile texel ((y + r) mod H, (x + c) mod W); every other texel repeats the nearest
    crop texel on the torus. Per-texel maps (latents or PCA coefficients, whitening, albedo) are expanded; the
    closure tables, being per-texel too, must be computed after this."""
    th, tw = plan.tile_at_level
    x, y, w, h = plan.crop_at_level
    if (asset.height, asset.width) != (h, w):
        raise FocusError(plan.path, f"the fitted grid {asset.width} x {asset.height} is not the crop {w} x {h}")
    rows = _nearest_on_torus(th, y, h)
    cols = _nearest_on_torus(tw, x, w)

    def expand(a):
        return None if a is None else np.ascontiguousarray(np.asarray(a)[rows][:, cols])

    asset.latents = expand(asset.latents)
    asset.pca_coeffs = expand(asset.pca_coeffs)
    asset.albedo = expand(asset.albedo)
    asset.whitening = dataclasses.replace(asset.whitening, mean=expand(asset.whitening.mean),
                                          std=expand(asset.whitening.std))
    asset.closure_tables = None
    asset.height, asset.width = th, tw


# -- what the shot sees (benchmarks/bench_focus.py, the manifest's training.focus) ---------------------------
def _block_weights(plan: FocusPlan, level: int) -> np.ndarray:
    """The texel weights summed into the blocks of ``level``: (H >> level, W >> level), sum 1."""
    return focus.block_average(plan.req.texel_weights.astype(np.float64), level) * float(1 << (2 * level))


def shot_metrics(asset, dataset, plan: FocusPlan, closure: bool = False, uniform_configs: int = UNIFORM_CONFIGS,
                 seed: int = 0) -> dict:
    """Relative RMSE (linear RGB) of ``asset`` over what the plan's shot sees, at the shot's level.

    The reference is the BTF ``dataset`` (the source, as ``fit`` opened it) block-averaged to the level, the
    model the asset's texels averaged over the same blocks (an asset at level 0 or at the level). Texels are
    weighted by the shot's screen share (``texel_weights`` summed into blocks). ``shot``: configurations
    weighted by the scene's (wi, wo) pairs (each to its nearest configuration of the dataset's sampling, no
    floor); ``uniform_configs``: ``uniform_configs`` configurations drawn uniformly at random (fixed seed)
    with equal weights, on the same texels.
    """
    level = plan.level
    tile = tile_dataset(dataset, plan, level)
    bw = _block_weights(plan, level)
    rows, cols = np.nonzero(bw > 0)
    tw = bw[rows, cols]
    scene = focus.config_weights(plan.req, dataset.sampling.light_dirs, dataset.sampling.view_dirs, 0.0)
    shot_cfg = np.flatnonzero(scene > 0)
    rng = np.random.default_rng(seed)
    uni_cfg = np.sort(rng.choice(dataset.n_configs, size=min(uniform_configs, dataset.n_configs), replace=False))
    out = {"level": level, "blocks": int(rows.size)}
    for key, cfg, cw in (("shot", shot_cfg, scene[shot_cfg]), ("uniform_configs", uni_cfg, np.ones(uni_cfg.size))):
        ref = tile.values(np.repeat(rows * tile.width + cols, cfg.size), np.tile(cfg, rows.size))
        ref = np.asarray(ref, np.float64).reshape(rows.size, cfg.size, 3)
        pred = _predict_at_level(asset, plan, rows, cols, cfg, dataset.sampling, closure)
        wgt = tw[:, None, None] * (cw / cw.sum())[None, :, None]
        err = float(np.sum(wgt * (pred - ref) ** 2))
        ref2 = float(np.sum(wgt * ref ** 2))
        out[key] = math.sqrt(err / ref2) if ref2 > 0 else None
        out[key + "_configs"] = int(cfg.size)
    return out


def _predict_at_level(asset, plan: FocusPlan, rows, cols, configs, sampling, closure):
    """The asset's texels averaged over the plan-level blocks (rows, cols): (n, len(configs), 3) float64."""
    from .evaluate import predict_texels

    own = _asset_level(asset, plan.req, plan.level)
    f = 1 << (plan.level - own)
    light, view = sampling.light_dirs[configs], sampling.view_dirs[configs]
    acc = 0.0
    for dy in range(f):
        for dx in range(f):
            acc = acc + predict_texels(asset, rows * f + dy, cols * f + dx, light, view,
                                       mode="closure" if closure else "asset").astype(np.float64)
    return acc / (f * f)


def _asset_level(asset, plan_req, level: int) -> int:
    """The asset's own level: its grid is the requirements' tile block-averaged 2^own times."""
    f = plan_req.width // max(int(asset.width), 1)
    own = int(round(math.log2(f))) if f >= 1 else -1
    if own < 0 or (1 << own) != f or (plan_req.height >> own, plan_req.width >> own) != (asset.height, asset.width):
        raise FocusError(plan_req.path, f"the asset's {asset.width} x {asset.height} grid is not the "
                                        f"{plan_req.width} x {plan_req.height} tile at any level")
    if own > level:
        raise FocusError(plan_req.path, f"the asset is at level {own}, coarser than the shot's level {level}")
    return own
