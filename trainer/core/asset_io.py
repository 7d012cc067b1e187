"""Write and read an asset folder NAME.nbtf (see ``trainer.core.asset`` and docs/asset-format.md).

The writer writes what it is given (the fit computes everything derived, the PCA grid atlas included)
into a temporary folder renamed into place by ``trainer.core.atomic.atomic_dir``: a kill leaves the old asset,
the new one or (for a moment, with ``overwrite``) none, never a half-written one. numpy only.
"""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np

from . import atomic
from .asset_files import (
    _npz_entry,
    _read_closure_tables,
    _read_lobe_decoder,
    _read_map_group,
    _read_rgb,
    _req,
    _write_contents,
    bytes_on_disk,
)
from .asset_manifest import _manifest_text, build_manifest, read_summary
from .asset_model import MANIFEST, METHODS, SUPPORTED_VERSIONS, Asset, _check_pca_grid
from .decoder import ACTIVATIONS, DecoderWeights
from .errors import AssetError, NBTFError, UsageError
from .preprocess import LOG_EPS, LOG_MAX, LOG_MIN, STD_FLOOR, Whitening
from .sampling import AngularSampling

STALE_TMP_SECONDS = atomic.STALE_TMP_S  # a temp folder this old belongs to a killed writer, not a running one
glob_escape = atomic.glob_escape


def _is_asset(folder: pathlib.Path) -> bool:
    return (folder / MANIFEST).is_file()


def recover_leftovers(dest) -> None:
    """Clean up after a writer of ``dest`` that was killed (``trainer.core.atomic.recover_dir``).

    A kill between moving the old asset aside and moving the new one in leaves
    ``.NAME.old-*`` and no ``NAME``: the old asset is put back (nothing is lost).
    Other ``.NAME.old-*`` folders and ``.NAME.tmp-*`` folders older than
    ``STALE_TMP_SECONDS`` are removed.
    """
    atomic.recover_dir(dest, _is_asset, STALE_TMP_SECONDS)


def write_asset(asset: Asset, path, overwrite: bool = False, half="auto") -> pathlib.Path:
    """Write ``asset`` as the folder ``path`` atomically (``trainer.core.atomic.atomic_dir``); returns the path.

    Writes what it is given and computes nothing derived: a PCA asset's grid atlas (``asset.pca_grid``,
    computed by the fit, see ``trainer.core.asset_model.compute_pca_grid``) is stored if present.
    ``half``: "auto" (half float per file where within tolerance), True (half
    wherever representable) or False (always float). An existing ``path`` is
    replaced only with ``overwrite=True`` and only if it is an asset folder.
    """
    dest = pathlib.Path(path)
    asset.validate()
    if (dest.parent if str(dest.parent) else pathlib.Path(".")).is_dir():
        recover_leftovers(dest)   # first: a killed overwrite's old asset is back before the checks below
    if dest.exists() or dest.is_symlink():
        if not overwrite:
            raise AssetError(dest, "already exists; pass overwrite=True (--overwrite) to replace it")
        if not dest.is_dir() or dest.is_symlink() or not _is_asset(dest):
            raise AssetError(dest, "exists and is not an asset folder (no manifest.json); refusing to replace it")
    parent = dest.parent if str(dest.parent) else pathlib.Path(".")
    if not parent.is_dir():
        raise AssetError(dest, f"parent folder {parent} does not exist")
    with atomic.atomic_dir(dest, overwrite=overwrite, is_complete=_is_asset) as tmp:
        files = _write_contents(asset, tmp, half)
        manifest = build_manifest(asset, files)
        text = _manifest_text(manifest, bytes_on_disk(tmp))
        with open(tmp / MANIFEST, "w", encoding="utf-8") as f:
            f.write(text)
    asset.manifest = manifest
    asset.path = dest
    return dest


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
        dpath, arrays = _npz_entry(root, mpath, files, "decoder")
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
        ppath, arrays = _npz_entry(root, mpath, files, "pca_basis")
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
