"""The scene's requirements file ``NAME.focus.json`` (+ ``NAME.focus.npz``): what one shot needs of a BTF.

Written by the add-on's scene analysis (``blender_addon/scene_analysis.py``, operator ``nbtf.analyze_scene``),
read by ``fit --focus FILE``. The format is specified in docs/focus.md; numpy only (it runs inside Blender).
This module holds the Requirements, their building, checks and files, and re-exports the geometry
(``trainer.core.focus_geometry``: crops, footprint, histograms, splat) and the (wi, wo) weighting
(``trainer.core.focus_weights``: pair_samples, config_weights, the histograms of a Requirements).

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

import numpy as np

from .atomic import atomic_file
from .errors import FocusError, read_json
from .focus_geometry import (  # noqa: F401 (re-exported: trainer.core.focus is their interface)
    _EDGE,
    DEFAULT_BINS,
    DEFAULT_MARGIN,
    DEFAULT_QUANTILE,
    LEVEL_TOLERANCE,
    _angle_range,
    aligned_crop,
    block_average,
    crop_indices,
    cyclic_crop,
    disc_bins,
    disc_histogram,
    footprint_level,
    jacobian_footprint,
    nowrap_interval,
    splat_texels,
    summary_line,
    theta_deg,
)
from .focus_weights import config_weights, light_histogram, pair_samples, view_histogram  # noqa: F401

FOCUS_VERSION = 1
SUPPORTED_VERSIONS = (1,)
FORMAT_NAME = "nbtf-focus"
SUFFIX = ".focus.json"
NPZ_SUFFIX = ".focus.npz"
ARRAYS = ("texel_weights", "texel_coords", "footprints", "view_dirs", "light_dirs", "light_weights")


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
    from .. import __version__  # noqa: PLC0415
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
    (``trainer.core.atomic.atomic_file``; the .npz first, so a JSON never names a missing array file)."""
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
    with atomic_file(path, "wb") as f:
        write(f)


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
    doc = read_json(path, FocusError, "no such requirements file (Analyze Scene writes it)")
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
