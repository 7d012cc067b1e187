"""The asset's manifest: built from the asset and its files, its strict-JSON form, the source
fingerprint, and the summary (stored size, compression, held-out error) the panel shows.
Part of the asset reader/writer (``trainer.core.asset`` re-exports the public names); numpy only.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re

import numpy as np

from .asset_files import bytes_on_disk
from .asset_model import ASSET_VERSION, FORMAT_NAME, Asset, coefficient_counts
from .errors import AssetError
from .preprocess import LOG_EPS, LOG_MAX, LOG_MIN, STD_FLOOR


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


# -- manifest ------------------------------------------------------------------------------------
def build_manifest(asset: Asset, files: dict) -> dict:
    base = dict(asset.manifest or {})
    k = asset.k
    if asset.method == "neural":
        arch = {"type": "neural", **asset.decoder.architecture()}
    else:
        arch = {"type": "pca", "k": k, "n_configs": asset.sampling.n_configs,
                "interpolation": "barycentric over Delaunay triangulations of the measured light and "
                                 "view directions (trainer.core.interpolate)"}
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
        from .. import __version__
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
                   "closure_holdout_psnr_db", "closure_holdout_relative_rmse",
                   "nodes_holdout_psnr_db", "nodes_holdout_relative_rmse")
_SUMMARY_PSNRS = ("holdout_psnr_db", "closure_holdout_psnr_db", "nodes_holdout_psnr_db")   # may be negative


def build_summary(manifest: dict, stored_bytes: int) -> dict:
    """``manifest["summary"]``: stored size, compression against the source as float32, held-out error.

    The held-out figures are copied from ``training.holdout`` (the paper's decoder or PCA),
    ``training.holdout_closure`` (closure mode) and ``training.holdout_nodes`` (the closure node group);
    None where the fit held nothing out."""
    training = manifest.get("training") or {}
    shape = (manifest.get("source") or {}).get("shape")
    source_bytes = None
    if isinstance(shape, list) and shape and all(isinstance(v, int) and v > 0 for v in shape):
        source_bytes = int(np.prod(shape, dtype=np.int64)) * 4
    hold = training.get("holdout") or {}
    closure = training.get("holdout_closure") or {}
    nodes = training.get("holdout_nodes") or {}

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
        "nodes_holdout_psnr_db": num(nodes, "psnr"),
        "nodes_holdout_relative_rmse": num(nodes, "relative_rmse"),
    }


# a list of numbers as json.dumps(indent=2) writes it, one number a line; JSON strings hold no raw newline,
# so this matches only the document's own structure
_NUMBER_LIST = re.compile(r"\[\n\s*(-?[0-9][0-9.eE+-]*(?:,\n\s*-?[0-9][0-9.eE+-]*)*)\n\s*\]")


def manifest_json(manifest: dict) -> str:
    """The manifest's JSON, indented, with each list of numbers on one line: a sampling's configurations one
    a line (a fit on 2,080 configurations: 82 KB, where one number a line took 169 KB)."""
    text = json.dumps(manifest, indent=2, allow_nan=False)
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(",")) + "]", text)


def _manifest_text(manifest: dict, data_bytes: int) -> str:
    """The manifest's JSON text with ``summary.stored_bytes`` = the folder's size *including* this text.

    The size depends on its own digits: iterate to the fixed point; should the text come out shorter than
    the size it states (a digit fewer somewhere), pad it with spaces, which JSON ignores."""
    guess = int(data_bytes)
    for _ in range(16):
        manifest[SUMMARY_KEY] = build_summary(manifest, guess)
        text = manifest_json(manifest) + "\n"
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
                              or (key not in _SUMMARY_PSNRS and v < 0)):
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
    psnr = summ.get("holdout_psnr_db")
    modes = [f"{what} {summ[key]:.1f} dB" for key, what in (("closure_holdout_psnr_db", "closures"),
                                                            ("nodes_holdout_psnr_db", "node group"))
             if summ.get(key) is not None]
    if psnr is not None:
        parts.append(f"held-out {psnr:.1f} dB" + (f" ({', '.join(modes)})" if modes else ""))
    elif modes:
        parts.append(f"held-out {', '.join(modes)}")
    else:
        parts.append("no held-out error (nothing held out)")
    return ", ".join(parts)
