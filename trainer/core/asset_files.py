"""The files of an asset folder: EXR map groups and ``.npz`` arrays, written and read back, with the
half-float decision (the tolerances recorded in the manifest); every read problem an ``AssetError``
naming the file. Part of the asset reader/writer (``trainer.core.asset`` re-exports the public names); numpy only.
"""

from __future__ import annotations

import math
import os
import pathlib
import re
import zipfile
import zlib

import numpy as np

from .asset_model import CHANNELS, MANIFEST, Asset, _check_closure_tables, pca_grid_size
from .closure_tables import ClosureTables, TableLayout
from .decoder import ACTIVATIONS
from .errors import AssetError, BTFFormatError
from .lobes import LobeDecoderWeights, LobeLayout

# Half-float tolerances (max |half(x) - x|), per map kind; see docs/asset-format.md.
HALF_REL_RANGE_TOL = 1e-3      # latent and PCA coefficient maps: relative to the map's value range
HALF_LOG_ABS_TOL = 1e-3        # stats_mean (log units): 1e-3 there is 0.1 % relative in linear RGB
HALF_STD_REL_TOL = 1e-3        # stats_std: relative, element-wise (it scales every output)
# closure tables: every channel is an O(1) quantity (albedo, normal slope, roughness, anisotropy), so a channel
# whose values are all below this (an unused ramp's colour, ~1e-5) is held to 1e-3 of it, 1e-5 absolute: far
# below render noise and display quantization, where its own scale would ask half's subnormals for 1e-8
TABLE_SCALE_FLOOR = 1e-2

_SAFE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
MAX_FILE_NAME = 128  # our own names are short; a longer one is corrupt (and may exceed NAME_MAX)


# -- EXR through trainer.core.exr ----------------------------------------------------------------------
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
        floor = TABLE_SCALE_FLOOR if kind == "tables" else 1e-12
        tol = HALF_REL_RANGE_TOL * max(rng, float(np.max(np.abs(data))) if data.size else 0.0, floor)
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


def _write_npz(path: pathlib.Path, arrays: dict, half: frozenset = frozenset()) -> None:
    """Integers as int32, the arrays named in ``half`` as float16, the rest as float32."""
    def dtype(k, v):
        return np.int32 if np.issubdtype(np.asarray(v).dtype, np.integer) else np.float16 if k in half else np.float32

    with open(path, "wb") as f:
        np.savez_compressed(f, **{k: np.ascontiguousarray(v, dtype=dtype(k, v)) for k, v in arrays.items()})


def _table_storage(arrays: dict, half) -> dict:
    """Per table array (``mean``, ``coeffs``, ``basis``): float16 where every channel (last axis) rounds within
    1e-3 of that channel's own scale, at least ``TABLE_SCALE_FLOOR`` (the channels mix colours, slopes and
    roughness), else float32; ``half`` as ``write_asset``'s. Returns {name: manifest entry}."""
    out = {}
    for name in ("mean", "coeffs", "basis"):
        a = np.asarray(arrays[name], np.float32)
        per = [_half_decision("tables", a[..., c], half) for c in range(a.shape[-1])]
        use = all(u for u, _, _ in per)   # each channel's decision already follows ``half``
        out[name] = {"dtype": "float16" if use else "float32",
                     "half_max_abs_error": max((e for _, e, _ in per), default=0.0),
                     "tolerance_kind": "per channel: 1e-3 x max(value range, max abs value, 0.01)"}
    return out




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
                           "meaning": "arithmetic directional albedo per texel (trainer.core.albedo)"}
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
                                                   "outputs as trainer.core.lobes.LobeLayout.slices()"}
        if asset.closure_tables is not None:
            tab = asset.closure_tables
            arrays = tab.to_arrays()
            storage = _table_storage(arrays, half)
            _write_npz(root / "closure_tables.npz", arrays,
                       half=frozenset(k for k, e in storage.items() if e["dtype"] == "float16"))
            files["closure_tables"] = {"file": "closure_tables.npz", "views": tab.views, "rank": tab.rank,
                                       "clusters": tab.n_clusters, "flat_size": tab.flat_size,
                                       "layout": tab.layout.to_json(), "storage": storage,
                                       "arrays": "mean (H, W, C), coeffs (H, W, rank), basis (clusters, rank, views, "
                                                 "views, C) float16 or float32 (storage), clusters (H, W) int32; "
                                                 "see trainer.core.closure_tables"}
    else:
        arrays = {"basis": asset.pca_basis, "mean": asset.pca_mean}
        grid = asset.pca_grid  # computed by the fit (compute_pca_grid); written as it is, if present
        if grid is not None:
            arrays["grid"] = grid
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
                "interpolation": "trainer.core.interpolate (as trainer.core.reconstruct)"}
    return files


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


def _npz_entry(root: pathlib.Path, mpath: pathlib.Path, files: dict, what: str) -> tuple[pathlib.Path, dict]:
    """The manifest's ``files.<what>`` entry (an object naming an .npz): its path and its arrays."""
    entry = files.get(what)
    if not isinstance(entry, dict):
        raise AssetError(mpath, f"files.{what} must be an object")
    path = _safe_file(root, entry.get("file"), what)
    return path, _load_npz(path)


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


def closure_tables_are_older(entry) -> bool:
    """Tables written before the Toon lobes (no ``flat_size``): their channels are another layout. The asset
    reads without them, and the node group's builder says to re-export (never a silent resample)."""
    return isinstance(entry, dict) and "flat_size" not in entry


def _read_closure_tables(root: pathlib.Path, entry, lobe: LobeDecoderWeights | None, H: int,
                         W: int) -> ClosureTables | None:
    """The optional closure tables (None for older ones, see ``closure_tables_are_older``): errors name the
    file and the field."""
    mpath = root / MANIFEST
    if not isinstance(entry, dict):
        raise AssetError(mpath, "files.closure_tables must be an object")
    if lobe is None:
        raise AssetError(mpath, "files.closure_tables needs files.lobe_decoder")
    if closure_tables_are_older(entry):
        return None
    tpath = _safe_file(root, entry.get("file"), "closure_tables")
    arrays = _load_npz(tpath)
    missing = [a for a in ("mean", "coeffs", "basis") if a not in arrays]
    if missing:
        raise AssetError(tpath, f"needs arrays {', '.join(missing)} (has {', '.join(sorted(arrays))})")
    for name in ("mean", "coeffs", "basis"):
        if arrays[name].dtype not in (np.float16, np.float32):
            raise AssetError(tpath, f"{name} must be float16 or float32, got {arrays[name].dtype}")
    clusters = arrays.get("clusters")   # absent: tables of one cluster, written before the clusters
    if clusters is not None and not np.issubdtype(clusters.dtype, np.integer):
        raise AssetError(tpath, f"clusters must be integers, got {clusters.dtype}")
    try:
        tables = ClosureTables(TableLayout.for_lobes(lobe.layout), *(arrays[a].astype(np.float32)
                                                                     for a in ("mean", "coeffs", "basis")),
                               flat_size=entry["flat_size"], clusters=clusters)
    except ValueError as exc:
        raise AssetError(tpath, str(exc)) from None
    for field, value in (("views", tables.views), ("rank", tables.rank),
                         *((("clusters", tables.n_clusters),) if "clusters" in entry else ())):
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
