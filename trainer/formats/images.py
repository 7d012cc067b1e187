"""Image-folder BTF (btf-formats.md section 4): a folder with ``btf.json`` and one image per configuration.

Reading is lazy: ``read_image_folder`` validates ``btf.json``, checks that every
listed image exists and (from headers only) that every image has the same size;
pixels are decoded when a configuration is first needed and kept in a small LRU
cache. ``_block`` over many configurations decodes each image once.

Decoding:
- ``.exr``: linear RGB (half or float) through ``trainer.core.exr``; ``color_space``
  does not apply (EXR is linear by definition).
- ``.png`` / ``.jpg`` / ``.jpeg``: 8- or 16-bit, scaled to [0, 1] and, for
  ``color_space == "srgb"``, linearised with the exact sRGB EOTF (IEC 61966-2-1).
  Pillow decodes 8-bit images and 16-bit grey; 16-bit RGB(A) PNGs, which
  Pillow truncates to 8 bits, are decoded by a small PNG reader here.
  Grey images are replicated to RGB, alpha is dropped.

Texel (0, 0) is the top-left pixel, row 0 of the image as stored. The decoding lives in
``trainer.formats.pixels`` (re-exported here); this module holds btf.json, the lazy dataset and the writer.
"""

from __future__ import annotations

import collections
import json
import math
import os
import pathlib

import numpy as np

from ..core.atomic import atomic_dir
from ..core.dataset import Dataset, DatasetInfo
from ..core.errors import BTFFormatError, read_json
from ..core.sampling import AngularSampling, wrap_phi
from .pixels import (  # noqa: F401 (re-exported: the archive reader and tests import them from here)
    COLOR_SPACES,
    EXR_SUFFIXES,
    LDR_SUFFIXES,
    _paeth_row,
    _pil,
    _png_ihdr,
    _to_rgb,
    check_finite,
    image_size,
    ldr_size,
    read_image_file,
    read_ldr_bytes,
    read_png16,
    srgb_to_linear,
)

FORMAT_NAME = "btf-images"
FORMAT_VERSION = 1
DEFAULT_CACHE_IMAGES = 8
ANGLE_KEYS = ("theta_l", "phi_l", "theta_v", "phi_v")
PRODUCT_TOL_DEG = 1e-6


# -- product detection ------------------------------------------------------------------------------

def detect_product(rows_deg: np.ndarray) -> tuple[int, int] | None:
    """(n_lights, n_views) if rows (theta_l, phi_l, theta_v, phi_v) form a Bonn-order product, else None.

    Bonn order: index ``v * n_lights + l``; the light list repeats identically
    for every view. Phi must already be wrapped.
    """
    rows = np.asarray(rows_deg, dtype=np.float64).reshape(-1, 4)
    n = rows.shape[0]
    if n == 0:
        return None
    same_view = np.all(np.abs(rows[:, 2:] - rows[0, 2:]) <= PRODUCT_TOL_DEG, axis=1)
    nl = int(np.argmin(same_view)) if not same_view.all() else n
    if nl == 0 or n % nl:
        return None
    nv = n // nl
    grid = rows.reshape(nv, nl, 4)
    if not np.all(np.abs(grid[:, :, :2] - grid[0:1, :, :2]) <= PRODUCT_TOL_DEG):
        return None
    if not np.all(np.abs(grid[:, :, 2:] - grid[:, 0:1, 2:]) <= PRODUCT_TOL_DEG):
        return None
    return nl, nv


def sampling_from_degrees(rows_deg: np.ndarray, name: str = "explicit") -> AngularSampling:
    """A product sampling where the rows form one (Bonn order), else explicit."""
    rows = np.asarray(rows_deg, dtype=np.float64).reshape(-1, 4)
    prod = detect_product(rows)
    if prod is not None:
        nl, nv = prod
        r = np.radians(rows)
        lights, views = r[:nl, :2], r[::nl, 2:]
        return AngularSampling.product(lights[:, 0], lights[:, 1], views[:, 0], views[:, 1],
                                       name=name if name != "explicit" else "product")
    return AngularSampling.explicit_degrees(rows, name=name)


# -- btf.json validation -----------------------------------------------------------------------------

def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _safe_relative(folder_json, name, index) -> pathlib.PurePosixPath:
    if not isinstance(name, str) or not name:
        raise BTFFormatError(folder_json, f"samples[{index}].file must be a non-empty string, got {name!r}")
    if "\\" in name or "\x00" in name:
        raise BTFFormatError(folder_json, f"samples[{index}].file {name!r}: use '/' as separator, no backslashes")
    p = pathlib.PurePosixPath(name)
    if p.is_absolute() or (len(name) > 1 and name[1] == ":"):
        raise BTFFormatError(folder_json, f"samples[{index}].file {name!r}: must be relative to the folder")
    if any(part == ".." for part in p.parts):
        raise BTFFormatError(folder_json, f"samples[{index}].file {name!r}: must not contain '..'")
    return p


def parse_btf_json(json_path: pathlib.Path, doc) -> dict:
    """Validate a parsed btf.json; returns the normalised fields. Raises BTFFormatError naming btf.json."""
    jp = json_path
    if not isinstance(doc, dict):
        raise BTFFormatError(jp, "top level must be a JSON object")
    if doc.get("format") != FORMAT_NAME:
        raise BTFFormatError(jp, f"'format' must be {FORMAT_NAME!r}, got {doc.get('format')!r}")
    version = doc.get("version")
    if not _is_number(version) or version != FORMAT_VERSION:
        raise BTFFormatError(jp, f"'version' must be {FORMAT_VERSION}, got {version!r} (unsupported version)")
    cs = doc.get("color_space")
    if cs not in COLOR_SPACES:
        raise BTFFormatError(jp, f"'color_space' must be one of {', '.join(COLOR_SPACES)}, got {cs!r}")
    cos = doc.get("cosine_included")
    if not isinstance(cos, bool):
        raise BTFFormatError(jp, f"'cosine_included' must be true or false, got {cos!r}")
    ts = doc.get("texel_size_mm")
    if ts is not None and (not _is_number(ts) or not math.isfinite(ts) or ts <= 0):
        raise BTFFormatError(jp, f"'texel_size_mm' must be a positive number or absent, got {ts!r}")
    samples = doc.get("samples")
    if not isinstance(samples, list) or not samples:
        raise BTFFormatError(jp, "'samples' must be a non-empty list")
    files, rows = [], np.empty((len(samples), 4), dtype=np.float64)
    for i, s in enumerate(samples):
        if not isinstance(s, dict):
            raise BTFFormatError(jp, f"samples[{i}] must be an object")
        files.append(_safe_relative(jp, s.get("file"), i))
        for j, key in enumerate(ANGLE_KEYS):
            v = s.get(key)
            if not _is_number(v) or not math.isfinite(v):
                raise BTFFormatError(jp, f"samples[{i}].{key} must be a finite number of degrees, got {v!r}")
            if key.startswith("theta") and not (0.0 <= v < 90.0):
                raise BTFFormatError(jp, f"samples[{i}].{key} = {v} is outside [0, 90) degrees")
            rows[i, j] = v
    rows[:, 1] = np.degrees(wrap_phi(np.radians(rows[:, 1])))
    rows[:, 3] = np.degrees(wrap_phi(np.radians(rows[:, 3])))
    return {"color_space": cs, "cosine_included": cos, "texel_size_mm": None if ts is None else float(ts),
            "files": files, "rows_deg": rows, "doc": doc}


# -- the dataset -------------------------------------------------------------------------------------

class LazyImageDataset(Dataset):
    """A BTF stored as one image per configuration, decoded on demand and kept in a small LRU cache.

    Subclasses implement ``_read_image(config) -> float32 (H, W, 3)`` and
    ``_image_name(config)`` (the file or member named in errors).
    """

    def __init__(self, sampling: AngularSampling, info: DatasetInfo, height: int, width: int,
                 cache_images: int = DEFAULT_CACHE_IMAGES):
        super().__init__(height, width, sampling, info)
        self.cache_images = max(1, int(cache_images))
        self._cache: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()

    def _read_image(self, config: int) -> np.ndarray:
        raise NotImplementedError

    def _image_name(self, config: int) -> str:
        raise NotImplementedError

    def image(self, config: int) -> np.ndarray:
        """Decoded image of one configuration, float32 (H, W, 3) (cached, read-only)."""
        c = int(config)
        hit = self._cache.get(c)
        if hit is not None:
            self._cache.move_to_end(c)
            return hit
        arr = self._read_image(c)
        if arr.shape[:2] != (self.height, self.width):
            raise BTFFormatError(self._image_name(c), f"image is {arr.shape[1]} x {arr.shape[0]} pixels, but "
                                                      f"the source's images are {self.width} x {self.height}")
        arr.setflags(write=False)
        self._cache[c] = arr
        while len(self._cache) > self.cache_images:
            self._cache.popitem(last=False)
        return arr

    def clear_cache(self) -> None:
        self._cache.clear()

    def _gather(self, ty, tx, configs):
        ty = np.asarray(ty, dtype=np.int64).reshape(-1)
        tx = np.asarray(tx, dtype=np.int64).reshape(-1)
        cfg = np.asarray(configs, dtype=np.int64).reshape(-1)
        out = np.empty((cfg.size, 3), dtype=np.float32)
        if cfg.size == 0:
            return out
        order = np.argsort(cfg, kind="stable")
        uniq, starts = np.unique(cfg[order], return_index=True)
        bounds = list(starts) + [cfg.size]
        for k, c in enumerate(uniq):
            sel = order[bounds[k]:bounds[k + 1]]
            out[sel] = self.image(c)[ty[sel], tx[sel]]
        return out

    def _block(self, y, x, h, w, configs):
        cfg = np.asarray(configs, dtype=np.int64).reshape(-1)
        out = np.empty((h, w, cfg.size, 3), dtype=np.float32)
        done: dict[int, int] = {}
        for i, c in enumerate(cfg):
            c = int(c)
            if c in done:
                out[:, :, i] = out[:, :, done[c]]
                continue
            out[:, :, i] = self.image(c)[y:y + h, x:x + w]
            done[c] = i
        return out


class ImageFolderDataset(LazyImageDataset):
    """A lazy image-folder BTF (``read_image_folder``)."""

    def __init__(self, folder: pathlib.Path, files: list[pathlib.Path], sampling: AngularSampling,
                 info: DatasetInfo, color_space: str, height: int, width: int,
                 cache_images: int = DEFAULT_CACHE_IMAGES):
        super().__init__(sampling, info, height, width, cache_images)
        self.folder = folder
        self.files = files
        self.color_space = color_space

    def _read_image(self, config):
        return read_image_file(self.files[config], self.color_space)

    def _image_name(self, config):
        return str(self.files[config])


def read_image_folder(path: str | os.PathLike, cache_images: int = DEFAULT_CACHE_IMAGES,
                      check_sizes: bool = True, **_ignored) -> ImageFolderDataset:
    """Open an image-folder BTF (the folder or its ``btf.json``) lazily.

    Checks at open time: btf.json is valid, every listed image exists and (with
    ``check_sizes``, from image headers only) all have the same size. Pixel data
    is read, and checked for NaN/Inf, when a configuration is first used.
    """
    p = pathlib.Path(path)
    folder = p.parent if p.name == "btf.json" and not p.is_dir() else p
    json_path = folder / "btf.json"
    if not folder.is_dir():
        raise BTFFormatError(folder, "no such image folder")
    doc = read_json(json_path, BTFFormatError, "missing btf.json (image-folder BTF expected)")
    meta = parse_btf_json(json_path, doc)
    files = []
    for i, rel in enumerate(meta["files"]):
        fp = folder.joinpath(*rel.parts)
        suffix = fp.suffix.lower()
        if suffix not in EXR_SUFFIXES + LDR_SUFFIXES:
            raise BTFFormatError(fp, f"samples[{i}]: unsupported image type {suffix or '(none)'!r}; "
                                     "use .exr, .png, .jpg or .jpeg")
        if not fp.is_file():
            raise BTFFormatError(fp, f"image listed in btf.json (samples[{i}]) is missing")
        files.append(fp)
    height, width = image_size(files[0])
    if check_sizes:
        seen = {}
        for fp in files:
            if fp in seen:
                continue
            hw = image_size(fp)
            seen[fp] = hw
            if hw != (height, width):
                raise BTFFormatError(fp, f"image is {hw[1]} x {hw[0]} pixels, but {files[0].name} is "
                                         f"{width} x {height}; all images must have the same size")
    sampling = sampling_from_degrees(meta["rows_deg"], name=str(doc.get("sampling_name", "explicit")))
    extra = {k: v for k, v in doc.items() if k not in ("format", "version", "color_space", "cosine_included",
                                                        "texel_size_mm", "samples")}
    extra["color_space"] = meta["color_space"]
    info = DatasetInfo(cosine_included=meta["cosine_included"], texel_size_mm=meta["texel_size_mm"],
                       source=f"image folder {folder}", extra=extra)
    return ImageFolderDataset(folder, files, sampling, info, meta["color_space"], height, width,
                              cache_images=cache_images)


# -- writer ------------------------------------------------------------------------------------------

def write_image_folder(dataset: Dataset, path: str | os.PathLike, fmt: str = "exr", half: bool = False,
                       overwrite: bool = False, **_ignored) -> pathlib.Path:
    """Write ``dataset`` as an image folder: one EXR per configuration plus btf.json.

    Streams configuration by configuration. Atomic (``trainer.core.atomic.atomic_dir``): writes into
    ``.NAME.tmp-XXXX`` beside it and renames it into place at the end; an existing
    non-empty folder is replaced only with ``overwrite=True``. Float32 EXR by
    default; ``half=True`` stores float16 and refuses values beyond its range.
    Returns the folder path.
    """
    from ..core import exr  # noqa: PLC0415
    out = pathlib.Path(path)
    if out.name == "btf.json":
        out = out.parent
    if fmt != "exr":
        raise BTFFormatError(out, f"image folder output format {fmt!r} is not supported; use 'exr'")
    if out.exists():
        if not out.is_dir():
            raise BTFFormatError(out, "exists and is not a folder; choose another output path")
        if any(out.iterdir()) and not overwrite:
            raise BTFFormatError(out, "folder exists and is not empty; pass overwrite=True to replace it")
    if not out.parent.is_dir():
        raise BTFFormatError(out, f"parent folder {out.parent} does not exist")
    deg = dataset.sampling.degrees()
    if np.any(~np.isfinite(deg)) or np.any(deg[:, [0, 2]] < 0) or np.any(deg[:, [0, 2]] >= 90):
        raise BTFFormatError(out, "the dataset has directions outside theta in [0, 90) degrees; "
                                  "the image-folder format cannot store them")
    with atomic_dir(out, overwrite=True) as tmp:  # the checks above decided that ``out`` may be replaced
        samples = []
        ndig = max(6, len(str(dataset.n_configs - 1)))
        for i in range(dataset.n_configs):
            img = dataset.configuration(i)
            bad = int(np.count_nonzero(~np.isfinite(img)))
            if bad:
                raise BTFFormatError(out, f"configuration {i} holds {bad} non-finite values (NaN or Inf)")
            if half and np.abs(img).max(initial=0.0) > exr.HALF_MAX:
                raise BTFFormatError(out, f"configuration {i} holds values beyond the half-float range "
                                          f"({exr.HALF_MAX}); write with half=False")
            name = f"{i:0{ndig}d}.exr"
            exr.write_rgba(tmp / name, img, half=half)
            tl, pl, tv, pv = (float(v) for v in deg[i])
            samples.append({"file": name, "theta_l": tl, "phi_l": pl, "theta_v": tv, "phi_v": pv})
        doc = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "color_space": "linear",
               "cosine_included": bool(dataset.info.cosine_included),
               "texel_size_mm": None if dataset.info.texel_size_mm is None else float(dataset.info.texel_size_mm),
               "sampling_name": dataset.sampling.name, "source": dataset.info.source,
               "pixel_type": "half" if half else "float", "samples": samples}
        if doc["texel_size_mm"] is None:
            del doc["texel_size_mm"]
        (tmp / "btf.json").write_text(json.dumps(doc, indent=1), encoding="utf-8")
    return out

