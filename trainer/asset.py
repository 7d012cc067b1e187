"""The asset folder NAME.nbtf: the one reader/writer (see docs/asset-format.md).

    ASSET_VERSION: int
    @dataclass Asset: name, method ("neural" | "pca"), height, width, sampling,
        cosine_included, texel_size_mm, whitening, latents, decoder, pca_coeffs,
        pca_basis, pca_mean, manifest, path
    write_asset(asset, path, overwrite=False, half="auto") -> pathlib.Path   # atomic
    read_asset(path) -> Asset                                              # validates, AssetError
    PCA_GRID_N, pca_grid_directions(n), compute_pca_grid(asset, n)          # the PCA grid atlas

Layout: ``manifest.json``; ``stats_mean.exr`` and ``stats_std.exr`` (RGB, the
per-texel whitening); ``latents_<i>.exr`` (neural) or ``pca_coeffs_<i>.exr``
(PCA) holding maps 4i..4i+3 as R, G, B, A (zero padded); ``decoder.npz``
(neural: W0, b0, W1, ...) or ``pca_basis.npz`` (PCA: basis, mean and, optional,
``grid``: the basis resampled onto the regular grid of light and view
directions the Blender PCA fallback reads, so Blender needs no scipy). Each EXR
is half float when its round trip stays within the tolerance recorded next to
it in the manifest, float otherwise.

Writing goes to a temporary folder beside the destination, then ``os.replace``:
a kill leaves either the old asset, the new one, or (in the short moment
between moving the old one aside and the new one in, with ``overwrite``) none,
never a half-written one. numpy only (used inside Blender).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
import re
import shutil
import tempfile
import time
import zipfile
import zlib

import numpy as np

from .closure_tables import ClosureTables, TableLayout
from .decoder import ACTIVATIONS, DecoderWeights
from .errors import AssetError, BTFFormatError, NBTFError, UsageError
from .lobes import LobeDecoderWeights, LobeLayout
from .preprocess import LOG_EPS, LOG_MAX, LOG_MIN, STD_FLOOR, Whitening
from .sampling import AngularSampling

ASSET_VERSION = 1
SUPPORTED_VERSIONS = (1,)
FORMAT_NAME = "nbtf"
METHODS = ("neural", "pca")
MANIFEST = "manifest.json"
CHANNELS = "RGBA"

# Half-float tolerances (max |half(x) - x|), per map kind; see docs/asset-format.md.
HALF_REL_RANGE_TOL = 1e-3      # latent and PCA coefficient maps: relative to the map's value range
HALF_LOG_ABS_TOL = 1e-3        # stats_mean (log units): 1e-3 there is 0.1 % relative in linear RGB
HALF_STD_REL_TOL = 1e-3        # stats_std: relative, element-wise (it scales every output)

_SAFE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
MAX_FILE_NAME = 128  # our own names are short; a longer one is corrupt (and may exceed NAME_MAX)


@dataclasses.dataclass
class Asset:
    name: str
    method: str                         # "neural" | "pca"
    height: int
    width: int
    sampling: AngularSampling           # the configurations the fit saw
    cosine_included: bool
    texel_size_mm: float | None
    whitening: Whitening                # mean/std (H, W, 3)
    latents: np.ndarray | None = None   # (H, W, k) float32, method == "neural"
    decoder: DecoderWeights | None = None
    pca_coeffs: np.ndarray | None = None  # (H, W, k) float32, method == "pca"
    pca_basis: np.ndarray | None = None   # (k, n_configs, 3) float32
    pca_mean: np.ndarray | None = None    # (n_configs, 3) float32
    manifest: dict = dataclasses.field(default_factory=dict)
    path: pathlib.Path | None = None
    # PCA only, optional: mean and basis on the regular direction grid (see compute_pca_grid),
    # (k + 1, n*n, n*n, 3) float32; written by write_asset, read if present.
    pca_grid: np.ndarray | None = None
    # Neural only, optional: the lobe decoder of closure mode (shares ``latents``); see trainer.lobes.
    lobe_decoder: LobeDecoderWeights | None = None
    # Neural with a lobe decoder, optional: the closure node group's tables (trainer.closure_tables),
    # computed by the fit (or `python -m trainer tables`), written and read as they are.
    closure_tables: ClosureTables | None = None
    # Optional: each texel's arithmetic directional albedo (H, W, 3) float32 (trainer.albedo), the ambient term
    # of the exact key-light modes; computed by the fit, written and read as it is.
    albedo: np.ndarray | None = None

    @property
    def k(self) -> int:
        maps = self.latents if self.method == "neural" else self.pca_coeffs
        return int(maps.shape[2])

    @property
    def maps(self) -> np.ndarray:
        """The per-texel coefficient maps (H, W, k): latents or PCA coefficients."""
        return self.latents if self.method == "neural" else self.pca_coeffs

    def validate(self, where=None) -> None:
        """Shapes, types and finiteness; raises AssetError."""
        where = where if where is not None else (self.path or self.name)
        if self.method not in METHODS:
            raise AssetError(where, f"unknown method {self.method!r}; expected one of {', '.join(METHODS)}")
        H, W = int(self.height), int(self.width)
        if H < 1 or W < 1:
            raise AssetError(where, f"texel grid must be at least 1 x 1, got {H} x {W}")
        for nm, a in (("stats mean", self.whitening.mean), ("stats std", self.whitening.std)):
            if np.shape(a) != (H, W, 3):
                raise AssetError(where, f"{nm} has shape {np.shape(a)}, expected ({H}, {W}, 3)")
            if not np.all(np.isfinite(a)):
                raise AssetError(where, f"{nm} holds NaN or Inf")
        if np.any(self.whitening.std <= 0):
            raise AssetError(where, "stats std has values <= 0")
        maps = self.maps
        if maps is None or np.ndim(maps) != 3 or maps.shape[:2] != (H, W) or maps.shape[2] < 1:
            raise AssetError(where, f"{self.method} maps have shape {np.shape(maps)}, expected ({H}, {W}, k)")
        if not np.all(np.isfinite(maps)):
            raise AssetError(where, f"{self.method} maps hold NaN or Inf")
        k = maps.shape[2]
        if self.method == "neural":
            if self.decoder is None:
                raise AssetError(where, "neural asset without decoder weights")
            if self.decoder.latent_dim != k:
                raise AssetError(where, f"decoder expects {self.decoder.latent_dim} latents, maps hold {k}")
            if self.lobe_decoder is not None and self.lobe_decoder.latent_dim != k:
                raise AssetError(where, f"lobe decoder expects {self.lobe_decoder.latent_dim} latents, maps hold {k}")
        else:
            C = self.sampling.n_configs
            if self.pca_basis is None or np.shape(self.pca_basis) != (k, C, 3):
                raise AssetError(where, f"PCA basis has shape {np.shape(self.pca_basis)}, expected ({k}, {C}, 3)")
            if self.pca_mean is None or np.shape(self.pca_mean) != (C, 3):
                raise AssetError(where, f"PCA mean has shape {np.shape(self.pca_mean)}, expected ({C}, 3)")
            if not (np.all(np.isfinite(self.pca_basis)) and np.all(np.isfinite(self.pca_mean))):
                raise AssetError(where, "PCA basis or mean holds NaN or Inf")
        if self.lobe_decoder is not None and self.method != "neural":
            raise AssetError(where, "a lobe decoder belongs to a neural asset only (it reads the latent maps)")
        if self.closure_tables is not None:
            _check_closure_tables(self.closure_tables, self.lobe_decoder, H, W, where)
        if self.albedo is not None:
            if np.shape(self.albedo) != (H, W, 3):
                raise AssetError(where, f"albedo map has shape {np.shape(self.albedo)}, expected ({H}, {W}, 3)")
            if not np.all(np.isfinite(self.albedo)) or np.any(np.asarray(self.albedo) < 0):
                raise AssetError(where, "albedo map holds NaN, Inf or negative values")
        if self.pca_grid is not None:
            if self.method != "pca":
                raise AssetError(where, "a PCA grid atlas belongs to a PCA asset only")
            _check_pca_grid(self.pca_grid, k, where)


# -- the PCA grid atlas (what the Blender PCA fallback reads) -------------------------------------
PCA_GRID_N = 9  # odd: the grid holds the normal direction exactly


def pca_grid_directions(n: int = PCA_GRID_N) -> np.ndarray:
    """(n * n, 3) unit tangent-space directions of the grid points, index ``iy * n + ix`` (x fastest).

    Grid point (ix, iy) is the stereographic point ``s = (-1 + 2 ix / (n - 1), -1 + 2 iy / (n - 1))``
    (``s = (x, y) / (1 + z)``); points outside the unit disc are first pulled onto its rim
    (the horizon), then projected back to the hemisphere.
    """
    n = int(n)
    s = np.linspace(-1.0, 1.0, n)
    sx, sy = np.meshgrid(s, s, indexing="xy")
    sx, sy = sx.reshape(-1), sy.reshape(-1)
    r = np.sqrt(sx ** 2 + sy ** 2)
    scale = np.where(r > 1.0, 1.0 / np.maximum(r, 1e-12), 1.0)
    sx, sy = sx * scale, sy * scale
    r2 = sx ** 2 + sy ** 2
    return np.stack([2 * sx, 2 * sy, 1.0 - r2], axis=1) / (1.0 + r2)[:, None]


def compute_pca_grid(asset: Asset, n: int = PCA_GRID_N) -> np.ndarray:
    """(k + 1, n*n lights, n*n views, 3) float32: [0] the PCA mean, [1:] the basis, at the grid directions.

    Interpolated exactly as ``trainer.reconstruct`` does (``trainer.interpolate``: needs scipy,
    imported here only); light index major: ``grid[j, li, vi]`` with ``li``, ``vi`` grid indices of
    :func:`pca_grid_directions`.
    """
    from .reconstruct import pca_at_directions  # noqa: PLC0415 (scipy)

    dirs = pca_grid_directions(n)
    m = dirs.shape[0]
    wi = np.repeat(dirs, m, axis=0)
    wo = np.tile(dirs, (m, 1))
    mean, basis = pca_at_directions(asset, wi, wo)
    return np.concatenate([mean[None], basis], axis=0).reshape(-1, m, m, 3).astype(np.float32)


def pca_grid_size(grid: np.ndarray) -> int:
    """n of a grid array (k + 1, n*n, n*n, 3); 0 if its shape is not one."""
    shape = np.shape(grid)
    if len(shape) != 4 or shape[3] != 3 or shape[1] != shape[2]:
        return 0
    n = int(round(math.sqrt(shape[1])))
    return n if n >= 2 and n * n == shape[1] else 0


def _check_pca_grid(grid, k: int, where) -> None:
    n = pca_grid_size(grid)
    if not n or np.shape(grid)[0] != k + 1:
        raise AssetError(where, f"PCA grid atlas has shape {np.shape(grid)}, expected ({k + 1}, n*n, n*n, 3)")
    if not np.all(np.isfinite(grid)):
        raise AssetError(where, "PCA grid atlas holds NaN or Inf")


# -- counting and fingerprints ------------------------------------------------------------------
def coefficient_counts(asset: Asset) -> dict:
    """Stored coefficients, counted as the seed paper's Table 1 (plus the whitening statistics).

    decoder: the shared part (neural: decoder weights and biases; PCA: basis
    k * n_configs * 3 plus the mean n_configs * 3); maps: per texel k map
    values plus 6 whitening statistics (mean and std of RGB); total = both.
    """
    H, W, k = asset.height, asset.width, asset.k
    if asset.method == "neural":
        shared = asset.decoder.n_parameters
        if asset.lobe_decoder is not None:
            shared += asset.lobe_decoder.n_parameters
    else:
        shared = int(asset.pca_basis.size + asset.pca_mean.size)
    maps = H * W * (k + 6)
    return {"decoder": int(shared), "maps": int(maps), "total": int(shared + maps),
            "per_texel": int(k + 6), "statistics_per_texel": 6}


def source_fingerprint(dataset, n_samples: int = 256) -> dict:
    """A cheap identity of a source: sha256 of its description, shape and a fixed sample of values."""
    h = hashlib.sha256()
    h.update(str(dataset.source).encode("utf-8"))
    h.update(repr(tuple(int(s) for s in dataset.shape)).encode("ascii"))
    h.update(json.dumps(dataset.sampling.to_json(), sort_keys=True).encode("utf-8"))
    rng = np.random.default_rng(0)
    t = rng.integers(0, dataset.n_texels, size=n_samples)
    c = rng.integers(0, dataset.n_configs, size=n_samples)
    vals = np.ascontiguousarray(dataset.values(t, c), dtype=np.float32)
    h.update(np.nan_to_num(vals).tobytes())
    return {"description": str(dataset.source), "shape": [int(s) for s in dataset.shape],
            "sha256": h.hexdigest()}


def jsonable(obj):
    """numpy scalars/arrays to Python, non-finite floats to None (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (str, type(None))):
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return str(obj)


# -- EXR through trainer.exr ----------------------------------------------------------------------
def _write_exr(path, channels, half):
    from . import exr
    exr.write_exr(path, channels, half=half)


def _read_exr(path):
    from . import exr
    return exr.read_exr(path)


def _half_error(a: np.ndarray) -> float:
    a = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)) or (a.size and np.max(np.abs(a)) > 65504.0):
        return math.inf
    with np.errstate(over="ignore"):
        back = a.astype(np.float16).astype(np.float64)
    return float(np.max(np.abs(back - a))) if a.size else 0.0


def _half_decision(kind: str, data: np.ndarray, half) -> tuple[bool, float, float]:
    """(use_half, max_abs_error_if_half, tolerance) for one file's data."""
    err = _half_error(data)
    if kind == "stats_mean":
        tol = HALF_LOG_ABS_TOL
        ok = err <= tol
    elif kind == "stats_std":
        tol = HALF_STD_REL_TOL
        ok = False
        if math.isfinite(err):
            a = np.asarray(data, dtype=np.float64)
            rel = np.abs(a.astype(np.float16).astype(np.float64) - a) / np.maximum(np.abs(a), 1e-300)
            ok = bool(a.size == 0 or float(np.max(rel)) <= tol)
    else:
        rng = float(np.max(data) - np.min(data)) if data.size else 0.0
        tol = HALF_REL_RANGE_TOL * max(rng, float(np.max(np.abs(data))) if data.size else 0.0, 1e-12)
        ok = err <= tol
    if half == "auto":
        use = ok
    else:
        use = bool(half) and math.isfinite(err)
    return use, err, tol


def _map_files(prefix: str, maps: np.ndarray, half) -> list[tuple[str, dict, dict]]:
    """RGBA groups of (H, W, k) maps: [(file name, channels, manifest entry)]."""
    out = []
    k = maps.shape[2]
    for g in range(0, k, 4):
        idx = list(range(g, min(g + 4, k)))
        chans = {}
        for j, c in enumerate(CHANNELS):
            chans[c] = maps[:, :, idx[j]] if j < len(idx) else np.zeros(maps.shape[:2], np.float32)
        block = maps[:, :, idx]
        use, err, tol = _half_decision("maps", block, half)
        name = f"{prefix}_{g // 4}.exr"
        entry = {"file": name, "channels": list(CHANNELS), "maps": idx + [None] * (4 - len(idx)),
                 "pixel_type": "half" if use else "float", "half_max_abs_error": err, "tolerance": tol}
        out.append((name, chans, entry))
    return out


# -- manifest ------------------------------------------------------------------------------------
def build_manifest(asset: Asset, files: dict) -> dict:
    base = dict(asset.manifest or {})
    k = asset.k
    if asset.method == "neural":
        arch = {"type": "neural", **asset.decoder.architecture()}
    else:
        arch = {"type": "pca", "k": k, "n_configs": asset.sampling.n_configs,
                "interpolation": "barycentric over Delaunay triangulations of the measured light and "
                                 "view directions (trainer.interpolate)"}
    man = {
        "format": FORMAT_NAME,
        "asset_version": ASSET_VERSION,
        "name": asset.name,
        "method": asset.method,
        "k": k,
        "height": int(asset.height),
        "width": int(asset.width),
        "architecture": arch,
        "preprocessing": {
            "transform": "y = (log(max(x, 0) + LOG_EPS) - mean) / std; "
                         "x = max(exp(clip(y * std + mean, LOG_MIN, LOG_MAX)) - LOG_EPS, 0)",
            "LOG_EPS": LOG_EPS, "STD_FLOOR": STD_FLOOR, "LOG_MIN": LOG_MIN, "LOG_MAX": LOG_MAX,
            "whitening": "per texel, per channel, over the fitted configurations",
        },
        "sampling": asset.sampling.to_json(),
        "n_configs": int(asset.sampling.n_configs),
        "texel_size_mm": None if asset.texel_size_mm is None else float(asset.texel_size_mm),
        "cosine_included": bool(asset.cosine_included),
        "training": base.get("training", {}),
        "source": base.get("source", {}),
        "coefficients": coefficient_counts(asset),
        "files": files,
    }
    try:
        from . import __version__
        man["created_by"] = f"neural-btf trainer {__version__}"
    except ImportError:  # pragma: no cover
        pass
    for key, val in base.items():
        if key not in man:
            man[key] = val
    return jsonable(man)


# -- summary: what the panel shows after training ----------------------------------------------
SUMMARY_KEY = "summary"
_SUMMARY_INTS = ("stored_bytes", "source_float32_bytes", "holdout_configs")
_SUMMARY_FLOATS = ("compression_ratio", "holdout_psnr_db", "holdout_relative_rmse",
                   "closure_holdout_psnr_db", "closure_holdout_relative_rmse")


def build_summary(manifest: dict, stored_bytes: int) -> dict:
    """``manifest["summary"]``: stored size, compression against the source as float32, held-out error.

    The held-out figures are copied from ``training.holdout`` (the paper's decoder or PCA) and
    ``training.holdout_closure`` (closure mode); None where the fit held nothing out."""
    training = manifest.get("training") or {}
    shape = (manifest.get("source") or {}).get("shape")
    source_bytes = None
    if isinstance(shape, list) and shape and all(isinstance(v, int) and v > 0 for v in shape):
        source_bytes = int(np.prod(shape, dtype=np.int64)) * 4
    hold = training.get("holdout") or {}
    closure = training.get("holdout_closure") or {}

    def num(d, key):
        v = d.get(key)
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None

    return {
        "stored_bytes": int(stored_bytes),
        "source_float32_bytes": source_bytes,
        # rounded so that its JSON text has a bounded length (see _manifest_text)
        "compression_ratio": round(source_bytes / stored_bytes, 2) if source_bytes and stored_bytes else None,
        "holdout_configs": int(training.get("holdout_configs") or 0),
        "holdout_psnr_db": num(hold, "psnr"),
        "holdout_relative_rmse": num(hold, "relative_rmse"),
        "closure_holdout_psnr_db": num(closure, "psnr"),
        "closure_holdout_relative_rmse": num(closure, "relative_rmse"),
    }


def _manifest_text(manifest: dict, data_bytes: int) -> str:
    """The manifest's JSON text with ``summary.stored_bytes`` = the folder's size *including* this text.

    The size depends on its own digits: iterate to the fixed point; should the text come out shorter than
    the size it states (a digit fewer somewhere), pad it with spaces, which JSON ignores."""
    guess = int(data_bytes)
    for _ in range(16):
        manifest[SUMMARY_KEY] = build_summary(manifest, guess)
        text = json.dumps(manifest, indent=2, allow_nan=False) + "\n"
        total = int(data_bytes) + len(text.encode("utf-8"))
        if total == guess:
            return text
        if total < guess:
            return text[:-1] + " " * (guess - total) + "\n"
        guess = total
    raise AssetError(None, "manifest size did not settle")  # pragma: no cover (the guesses only grow)


def read_summary(man: dict, where=None) -> dict | None:
    """The validated ``summary`` of a manifest, or None for an asset written before it existed."""
    summ = man.get(SUMMARY_KEY)
    if summ is None:
        return None
    if not isinstance(summ, dict):
        raise AssetError(where, "summary must be an object")
    for key in _SUMMARY_INTS:
        v = summ.get(key)
        if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 0):
            raise AssetError(where, f"summary.{key} must be a non-negative integer or null, got {v!r}")
    for key in _SUMMARY_FLOATS:
        v = summ.get(key)
        if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v)
                              or (key != "holdout_psnr_db" and key != "closure_holdout_psnr_db" and v < 0)):
            raise AssetError(where, f"summary.{key} must be a finite number or null, got {v!r}")
    if not isinstance(summ.get("stored_bytes"), int):
        raise AssetError(where, "summary.stored_bytes is missing")
    return summ


def summary_of(asset: Asset) -> dict:
    """The asset's summary: the manifest's, else (an older asset) computed from its folder and manifest."""
    summ = read_summary(asset.manifest or {}, asset.path)
    if summ is not None:
        return summ
    stored = bytes_on_disk(asset.path) if asset.path is not None else 0
    return build_summary(asset.manifest or {}, stored)


def summary_line(asset: Asset) -> str:
    """One line for the panel: ``"1.2 MiB stored, 38 x smaller, held-out 31.2 dB"``."""
    from .summary import human_bytes  # noqa: PLC0415

    summ = summary_of(asset)
    parts = [f"{human_bytes(summ['stored_bytes'])} stored"] if summ.get("stored_bytes") else []
    ratio = summ.get("compression_ratio")
    if ratio:
        parts.append(f"{ratio:.0f} x smaller" if ratio >= 10 else f"{ratio:.1f} x smaller")
    psnr, closure = summ.get("holdout_psnr_db"), summ.get("closure_holdout_psnr_db")
    if psnr is not None:
        text = f"held-out {psnr:.1f} dB"
        if closure is not None:
            text += f" (closures {closure:.1f} dB)"
        parts.append(text)
    elif closure is not None:
        parts.append(f"held-out closures {closure:.1f} dB")
    else:
        parts.append("no held-out error (nothing held out)")
    return ", ".join(parts)


# -- write ------------------------------------------------------------------------------------------
def _write_npz(path: pathlib.Path, arrays: dict) -> None:
    with open(path, "wb") as f:
        np.savez_compressed(f, **{k: np.ascontiguousarray(v, dtype=np.float32) for k, v in arrays.items()})


def _fsync_dir(path: pathlib.Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_contents(asset: Asset, root: pathlib.Path, half) -> dict:
    files: dict = {}
    mean_use, mean_err, mean_tol = _half_decision("stats_mean", asset.whitening.mean, half)
    std_use, std_err, std_tol = _half_decision("stats_std", asset.whitening.std, half)
    for kind, arr, use, err, tol in (("stats_mean", asset.whitening.mean, mean_use, mean_err, mean_tol),
                                     ("stats_std", asset.whitening.std, std_use, std_err, std_tol)):
        name = f"{kind}.exr"
        _write_exr(root / name, {c: arr[:, :, i] for i, c in enumerate("RGB")}, half=use)
        files[kind] = {"file": name, "channels": ["R", "G", "B"], "pixel_type": "half" if use else "float",
                       "half_max_abs_error": err, "tolerance": tol,
                       "tolerance_kind": "absolute (log units)" if kind == "stats_mean" else "relative"}
    if asset.albedo is not None:   # float: an albedo is a linear value, half would cost ~1e-3 relative
        _write_exr(root / "albedo.exr", {c: np.asarray(asset.albedo, np.float32)[:, :, i]
                                         for i, c in enumerate("RGB")}, half=False)
        files["albedo"] = {"file": "albedo.exr", "channels": ["R", "G", "B"], "pixel_type": "float",
                           "meaning": "arithmetic directional albedo per texel (trainer.albedo)"}
    prefix = "latents" if asset.method == "neural" else "pca_coeffs"
    entries = []
    for name, chans, entry in _map_files(prefix, asset.maps.astype(np.float32), half):
        _write_exr(root / name, chans, half=entry["pixel_type"] == "half")
        entry["tolerance_kind"] = "absolute (1e-3 of the map group's value range)"
        entries.append(entry)
    files[prefix] = entries
    if asset.method == "neural":
        _write_npz(root / "decoder.npz", asset.decoder.to_arrays())
        files["decoder"] = {"file": "decoder.npz", "arrays": [f"W{i}, b{i}" for i in range(len(asset.decoder.weights))],
                            "layout": "W{i}: (out, in) as torch.nn.Linear, b{i}: (out,), float32"}
        if asset.lobe_decoder is not None:
            lob = asset.lobe_decoder
            _write_npz(root / "lobes.npz", lob.to_arrays())
            files["lobe_decoder"] = {"file": "lobes.npz", **lob.architecture(),
                                     "arrays": [f"W{i}, b{i}" for i in range(len(lob.weights))],
                                     "layout_doc": "W{i}: (out, in) as torch.nn.Linear, b{i}: (out,), float32; "
                                                   "outputs as trainer.lobes.LobeLayout.slices()"}
        if asset.closure_tables is not None:
            tab = asset.closure_tables
            _write_npz(root / "closure_tables.npz", tab.to_arrays())
            files["closure_tables"] = {"file": "closure_tables.npz", "views": tab.views, "rank": tab.rank,
                                       "layout": tab.layout.to_json(),
                                       "arrays": "mean (H, W, C), coeffs (H, W, rank), basis (rank, views, views, C), "
                                                 "float32; see trainer.closure_tables"}
    else:
        arrays = {"basis": asset.pca_basis, "mean": asset.pca_mean}
        grid = _grid_for_export(asset)
        if grid is not None:
            arrays["grid"] = grid
            asset.pca_grid = grid
        _write_npz(root / "pca_basis.npz", arrays)
        files["pca_basis"] = {"file": "pca_basis.npz", "arrays": list(arrays),
                              "layout": "basis: (k, n_configs, 3), mean: (n_configs, 3), float32, whitened log"}
        if grid is not None:
            n = pca_grid_size(grid)
            files["pca_basis"]["grid"] = {
                "array": "grid", "n": n, "shape": [int(v) for v in grid.shape],
                "layout": "grid[j, iy_l * n + ix_l, iy_v * n + ix_v, c]: j = 0 the PCA mean, 1..k the basis, "
                          "at light grid point (ix_l, iy_l) and view grid point (ix_v, iy_v), whitened log",
                "directions": "stereographic s = -1 + 2 i / (n - 1) per axis, pulled onto the unit circle "
                              "where |s| > 1, d = (2 sx, 2 sy, 1 - |s|^2) / (1 + |s|^2)",
                "interpolation": "trainer.interpolate (as trainer.reconstruct)"}
    return files


def _grid_for_export(asset: Asset):
    """The PCA grid atlas to store: recomputed (scipy), else the asset's own, else None (not stored)."""
    try:
        return compute_pca_grid(asset, pca_grid_size(asset.pca_grid) or PCA_GRID_N)
    except ImportError:
        return asset.pca_grid


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


STALE_TMP_SECONDS = 600.0  # a temp folder this old belongs to a killed writer, not a running one


def recover_leftovers(dest) -> None:
    """Clean up after a writer of ``dest`` that was killed.

    A kill between moving the old asset aside and moving the new one in leaves
    ``.NAME.old-*`` and no ``NAME``: the old asset is put back (nothing is lost).
    Other ``.NAME.old-*`` folders and ``.NAME.tmp-*`` folders older than
    ``STALE_TMP_SECONDS`` are removed.
    """
    dest = pathlib.Path(dest)
    parent = dest.parent if str(dest.parent) else pathlib.Path(".")
    olds = sorted(parent.glob(f".{glob_escape(dest.name)}.old-*"), key=lambda p: p.stat().st_mtime)
    if olds and not dest.exists() and (olds[-1] / MANIFEST).is_file():
        os.replace(olds.pop(), dest)
    now = time.time()
    stale = olds + [p for p in parent.glob(f".{glob_escape(dest.name)}.tmp-*")
                    if now - p.stat().st_mtime > STALE_TMP_SECONDS]
    for p in stale:
        shutil.rmtree(p, ignore_errors=True)


def glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


def write_asset(asset: Asset, path, overwrite: bool = False, half="auto") -> pathlib.Path:
    """Write ``asset`` as the folder ``path`` atomically; returns the path.

    ``half``: "auto" (half float per file where within tolerance), True (half
    wherever representable) or False (always float). An existing ``path`` is
    replaced only with ``overwrite=True`` and only if it is an asset folder.
    """
    dest = pathlib.Path(path)
    asset.validate()
    if dest.exists() or dest.is_symlink():
        if not overwrite:
            raise AssetError(dest, "already exists; pass overwrite=True (--overwrite) to replace it")
        if not dest.is_dir() or dest.is_symlink() or not (dest / MANIFEST).is_file():
            raise AssetError(dest, "exists and is not an asset folder (no manifest.json); refusing to replace it")
    parent = dest.parent if str(dest.parent) else pathlib.Path(".")
    if not parent.is_dir():
        raise AssetError(dest, f"parent folder {parent} does not exist")
    recover_leftovers(dest)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=parent))
    old = None
    try:
        os.chmod(tmp, 0o777 & ~_umask())   # mkdtemp makes 0700; an asset folder is an ordinary folder
        files = _write_contents(asset, tmp, half)
        manifest = build_manifest(asset, files)
        text = _manifest_text(manifest, bytes_on_disk(tmp))
        with open(tmp / MANIFEST, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        _fsync_dir(tmp)
        if dest.exists():
            old = pathlib.Path(tempfile.mkdtemp(prefix=f".{dest.name}.old-", dir=parent))
            os.rmdir(old)
            os.replace(dest, old)
        os.replace(tmp, dest)
        _fsync_dir(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.exists() and not dest.exists():
            os.replace(old, dest)  # put the previous asset back
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    asset.manifest = manifest
    asset.path = dest
    return dest


# -- read -------------------------------------------------------------------------------------------
def _safe_file(root: pathlib.Path, name, what: str) -> pathlib.Path:
    if not isinstance(name, str) or not name:
        raise AssetError(root, f"manifest: {what} file name must be a non-empty string, got {name!r}")
    if os.path.isabs(name) or "/" in name or "\\" in name or ".." in name or not _SAFE_NAME.match(name):
        raise AssetError(root, f"manifest: {what} file name {name!r} is not a plain file name inside the asset")
    if len(name) > MAX_FILE_NAME:
        raise AssetError(root, f"manifest: {what} file name is {len(name)} characters long (at most {MAX_FILE_NAME})")
    p = root / name
    try:
        if p.is_symlink():
            target = p.resolve()
            try:
                target.relative_to(root.resolve())
            except ValueError:
                raise AssetError(p, f"{what} file is a symbolic link out of the asset folder") from None
        if not p.is_file():
            raise AssetError(p, f"{what} file is missing")
    except OSError as exc:
        raise AssetError(p, f"{what} file cannot be checked: {exc.strerror or exc}") from None
    return p


def _req(man: dict, key: str, types, root, what=None):
    if key not in man:
        raise AssetError(root / MANIFEST, f"missing key {key!r}")
    v = man[key]
    if types is int:
        ok = isinstance(v, int) and not isinstance(v, bool)
    else:
        ok = isinstance(v, types)
    if not ok:
        raise AssetError(root / MANIFEST, f"{what or key} has type {type(v).__name__}, "
                                          f"expected {getattr(types, '__name__', types)}")
    return v


def _read_map_group(root: pathlib.Path, entries, H: int, W: int, k: int, what: str) -> np.ndarray:
    if not isinstance(entries, list) or not entries:
        raise AssetError(root / MANIFEST, f"files.{what} must be a non-empty list")
    maps = np.full((H, W, k), np.nan, dtype=np.float32)
    seen = np.zeros(k, dtype=bool)
    for e in entries:
        if not isinstance(e, dict):
            raise AssetError(root / MANIFEST, f"files.{what}: entries must be objects")
        p = _safe_file(root, e.get("file"), what)
        idx = e.get("maps")
        chans = e.get("channels", list(CHANNELS))
        if not isinstance(idx, list) or not isinstance(chans, list) or len(idx) != len(chans):
            raise AssetError(p, "manifest entry needs 'channels' and 'maps' lists of equal length")
        if not all(isinstance(c, str) for c in chans):
            raise AssetError(p, f"manifest entry: channel names must be strings, got {chans!r}")
        data = _read_exr_checked(p, H, W)
        for c, i in zip(chans, idx):
            if i is None:
                continue
            if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < k:
                raise AssetError(p, f"map index {i!r} outside 0..{k - 1}")
            if c not in data:
                raise AssetError(p, f"channel {c!r} missing (has {', '.join(sorted(data))})")
            a = data[c]
            if a.shape != (H, W):
                raise AssetError(p, f"channel {c} is {a.shape[1]} x {a.shape[0]}, expected {W} x {H} (width x height)")
            maps[:, :, i] = a
            seen[i] = True
    if not np.all(seen):
        raise AssetError(root, f"{what}: maps {np.flatnonzero(~seen).tolist()} are in no file")
    if not np.all(np.isfinite(maps)):
        raise AssetError(root, f"{what} maps hold NaN or Inf")
    return maps


def _read_exr_checked(p: pathlib.Path, H: int, W: int) -> dict:
    """Read a map after checking its header's size: a corrupt header must not make the reader allocate."""
    from .exr import exr_size
    try:
        size = exr_size(p)
        if size != (H, W):
            raise AssetError(p, f"image is {size[1]} x {size[0]}, expected {W} x {H} (width x height)")
        return _read_exr(p)
    except BTFFormatError as exc:
        raise AssetError(p, exc.problem) from None


def _read_rgb(root: pathlib.Path, entry, H: int, W: int, what: str) -> np.ndarray:
    if not isinstance(entry, dict):
        raise AssetError(root / MANIFEST, f"files.{what} must be an object")
    p = _safe_file(root, entry.get("file"), what)
    data = _read_exr_checked(p, H, W)
    out = np.empty((H, W, 3), dtype=np.float32)
    for i, c in enumerate("RGB"):
        if c not in data:
            raise AssetError(p, f"channel {c!r} missing (has {', '.join(sorted(data))})")
        if data[c].shape != (H, W):
            raise AssetError(p, f"channel {c} is {data[c].shape[1]} x {data[c].shape[0]}, "
                                f"expected {W} x {H} (width x height)")
        out[:, :, i] = data[c]
    if not np.all(np.isfinite(out)):
        raise AssetError(p, "holds NaN or Inf")
    return out


def _load_npz(p: pathlib.Path) -> dict:
    try:
        with np.load(p, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError, zlib.error, NotImplementedError,
            RuntimeError) as exc:  # RuntimeError: an encrypted member; NotImplementedError: unknown compression
        raise AssetError(p, f"not a readable .npz (corrupt, truncated or pickled?): {exc}") from None


def read_asset(path) -> Asset:
    """Read and validate an asset folder; every problem is an ``AssetError`` naming the file."""
    root = pathlib.Path(path)
    if not root.exists():
        raise AssetError(root, "no such asset folder")
    if not root.is_dir():
        raise AssetError(root, "not a folder (an asset is a NAME.nbtf folder)")
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise AssetError(mpath, "missing (not an asset folder?)")
    try:
        with open(mpath, encoding="utf-8") as f:
            man = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AssetError(mpath, f"not valid JSON: {exc}") from None
    if not isinstance(man, dict):
        raise AssetError(mpath, "top level must be an object")
    version = man.get("asset_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise AssetError(mpath, f"asset_version missing or not an integer: {version!r}")
    if version not in SUPPORTED_VERSIONS:
        raise AssetError(mpath, f"unsupported asset version {version} (this reader supports "
                                f"{', '.join(map(str, SUPPORTED_VERSIONS))})")
    method = _req(man, "method", str, root)
    if method not in METHODS:
        raise AssetError(mpath, f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    H = _req(man, "height", int, root)
    W = _req(man, "width", int, root)
    k = _req(man, "k", int, root)
    if H < 1 or W < 1 or H * W > 1 << 28:
        raise AssetError(mpath, f"texel grid {W} x {H} out of range")
    if not 1 <= k <= 4096:
        raise AssetError(mpath, f"k={k} out of range 1..4096")
    try:
        sampling = AngularSampling.from_json(_req(man, "sampling", dict, root))
    except (UsageError, ValueError, TypeError) as exc:
        raise AssetError(mpath, f"sampling: {exc}") from None
    if sampling.n_configs < 1:
        raise AssetError(mpath, "sampling has no configurations")
    tsize = man.get("texel_size_mm")
    if tsize is not None and (not isinstance(tsize, (int, float)) or isinstance(tsize, bool)
                              or not math.isfinite(tsize) or tsize <= 0):
        raise AssetError(mpath, f"texel_size_mm must be a positive number or null, got {tsize!r}")
    cosine = _req(man, "cosine_included", bool, root)
    prep = _req(man, "preprocessing", dict, root)
    for key, val in (("LOG_EPS", LOG_EPS), ("STD_FLOOR", STD_FLOOR), ("LOG_MIN", LOG_MIN), ("LOG_MAX", LOG_MAX)):
        got = prep.get(key)
        if not isinstance(got, (int, float)) or isinstance(got, bool) or not math.isclose(got, val, rel_tol=1e-9):
            raise AssetError(mpath, f"preprocessing constant {key}={got!r} differs from this reader's {val}")
    read_summary(man, mpath)
    files = _req(man, "files", dict, root)
    mean = _read_rgb(root, files.get("stats_mean"), H, W, "stats_mean")
    std = _read_rgb(root, files.get("stats_std"), H, W, "stats_std")
    if np.any(std <= 0):
        raise AssetError(root / str(files["stats_std"].get("file")), "standard deviations must be > 0")
    whitening = Whitening(mean, std)
    name = man.get("name") if isinstance(man.get("name"), str) else root.stem
    kw = dict(name=name, method=method, height=H, width=W, sampling=sampling, cosine_included=cosine,
              texel_size_mm=None if tsize is None else float(tsize), whitening=whitening, manifest=man, path=root)
    if method == "neural":
        latents = _read_map_group(root, files.get("latents"), H, W, k, "latents")
        dentry = files.get("decoder")
        if not isinstance(dentry, dict):
            raise AssetError(mpath, "files.decoder must be an object")
        dpath = _safe_file(root, dentry.get("file"), "decoder")
        arrays = _load_npz(dpath)
        arch = _req(man, "architecture", dict, root)
        act = arch.get("activation")
        if act not in ACTIVATIONS:
            raise AssetError(mpath, f"architecture.activation {act!r} unknown; known: {', '.join(ACTIVATIONS)}")
        try:
            dec = DecoderWeights.from_arrays(arrays, k, act)
        except ValueError as exc:
            raise AssetError(dpath, f"{exc}") from None
        if arch.get("latent_dim") != k:
            raise AssetError(dpath, f"manifest architecture.latent_dim {arch.get('latent_dim')!r} != k={k}")
        if arch.get("hidden") != dec.hidden_widths:
            raise AssetError(dpath, f"hidden layer widths {dec.hidden_widths} disagree with the manifest's "
                                    f"architecture.hidden {arch.get('hidden')!r}")
        lobe = _read_lobe_decoder(root, files.get("lobe_decoder"), k) if "lobe_decoder" in files else None
        tables = _read_closure_tables(root, files.get("closure_tables"), lobe, H, W) \
            if "closure_tables" in files else None
        asset = Asset(latents=latents, decoder=dec, lobe_decoder=lobe, closure_tables=tables, **kw)
    else:
        coeffs = _read_map_group(root, files.get("pca_coeffs"), H, W, k, "pca_coeffs")
        pentry = files.get("pca_basis")
        if not isinstance(pentry, dict):
            raise AssetError(mpath, "files.pca_basis must be an object")
        ppath = _safe_file(root, pentry.get("file"), "pca_basis")
        arrays = _load_npz(ppath)
        C = sampling.n_configs
        basis, pmean = arrays.get("basis"), arrays.get("mean")
        if basis is None or pmean is None:
            raise AssetError(ppath, f"needs arrays 'basis' and 'mean' (has {', '.join(sorted(arrays))})")
        if basis.shape != (k, C, 3):
            raise AssetError(ppath, f"basis has shape {basis.shape}, manifest implies ({k}, {C}, 3)")
        if pmean.shape != (C, 3):
            raise AssetError(ppath, f"mean has shape {pmean.shape}, manifest implies ({C}, 3)")
        if not (np.all(np.isfinite(basis)) and np.all(np.isfinite(pmean))):
            raise AssetError(ppath, "holds NaN or Inf")
        grid = arrays.get("grid")
        if grid is not None:
            _check_pca_grid(grid, k, ppath)
            grid = grid.astype(np.float32)
        asset = Asset(pca_coeffs=coeffs, pca_basis=basis.astype(np.float32), pca_mean=pmean.astype(np.float32),
                      pca_grid=grid, **kw)
    if "albedo" in files:
        asset.albedo = _read_rgb(root, files.get("albedo"), H, W, "albedo")
    try:
        asset.validate(root)
    except NBTFError:
        raise
    return asset


def _read_lobe_decoder(root: pathlib.Path, entry, k: int) -> LobeDecoderWeights:
    """The optional lobe decoder: every field checked, errors name the file and the field."""
    mpath = root / MANIFEST
    if not isinstance(entry, dict):
        raise AssetError(mpath, "files.lobe_decoder must be an object")
    try:
        layout = LobeLayout.from_json(entry.get("layout"))
    except ValueError as exc:
        raise AssetError(mpath, f"files.lobe_decoder.layout: {exc}") from None
    act = entry.get("activation")
    if act not in ACTIVATIONS:
        raise AssetError(mpath, f"files.lobe_decoder.activation {act!r} unknown; known: {', '.join(ACTIVATIONS)}")
    if entry.get("latent_dim") != k:
        raise AssetError(mpath, f"files.lobe_decoder.latent_dim {entry.get('latent_dim')!r} != k={k}")
    lpath = _safe_file(root, entry.get("file"), "lobe_decoder")
    try:
        dec = LobeDecoderWeights.from_arrays(_load_npz(lpath), k, layout, act)
    except ValueError as exc:
        raise AssetError(lpath, str(exc)) from None
    if entry.get("hidden") != dec.hidden_widths:
        raise AssetError(mpath, f"files.lobe_decoder.hidden {entry.get('hidden')!r} disagrees with the widths "
                                f"{dec.hidden_widths} in {lpath.name}")
    return dec


def _check_closure_tables(tables: ClosureTables, lobe: LobeDecoderWeights | None, H: int, W: int, where) -> None:
    if lobe is None:
        raise AssetError(where, "closure tables belong to an asset with a lobe decoder")
    if (tables.layout.ramps, tables.layout.specular) != (lobe.layout.ramps, lobe.layout.specular):
        raise AssetError(where, f"closure tables are laid out for {tables.layout}, the lobe decoder has {lobe.layout}")
    if tables.mean.shape[:2] != (H, W):
        raise AssetError(where, f"closure tables cover {tables.mean.shape[:2]} texels, the maps ({H}, {W})")


def _read_closure_tables(root: pathlib.Path, entry, lobe: LobeDecoderWeights | None, H: int,
                         W: int) -> ClosureTables:
    """The optional closure tables: errors name the file and the field."""
    mpath = root / MANIFEST
    if not isinstance(entry, dict):
        raise AssetError(mpath, "files.closure_tables must be an object")
    if lobe is None:
        raise AssetError(mpath, "files.closure_tables needs files.lobe_decoder")
    tpath = _safe_file(root, entry.get("file"), "closure_tables")
    arrays = _load_npz(tpath)
    missing = [a for a in ("mean", "coeffs", "basis") if a not in arrays]
    if missing:
        raise AssetError(tpath, f"needs arrays {', '.join(missing)} (has {', '.join(sorted(arrays))})")
    try:
        tables = ClosureTables(TableLayout.for_lobes(lobe.layout), *(arrays[a].astype(np.float32)
                                                                     for a in ("mean", "coeffs", "basis")))
    except ValueError as exc:
        raise AssetError(tpath, str(exc)) from None
    for field, value in (("views", tables.views), ("rank", tables.rank)):
        if entry.get(field) != value:
            raise AssetError(mpath, f"files.closure_tables.{field} {entry.get(field)!r} disagrees with "
                                    f"{tpath.name} ({value})")
    _check_closure_tables(tables, lobe, H, W, tpath)
    return tables


def asset_files(path) -> list[pathlib.Path]:
    """The regular files of an asset folder (for bytes_on_disk)."""
    root = pathlib.Path(path)
    return sorted(p for p in root.iterdir() if p.is_file() and not p.is_symlink())


def bytes_on_disk(path) -> int:
    return int(sum(p.stat().st_size for p in asset_files(path)))
