"""Bonn ``.btf`` files (UBO2014 and the older Bonn BTF database): lazy reader and test writers.

``read_bonn(path, orientation="btflib")`` reads every Bonn signature:
``!DFMF08FCR`` (DFMF, one factorisation per decorrelated colour channel),
``!FMF12FCER`` / ``!FMF06FCR`` / ``!FMF06FC`` (FMF, one factorisation of all
channels), ``!PVF06FCR`` / ``!PVF06FC`` (PVF, one PCA per view) and
``!BDIF06R2!`` (BDI, raw half floats in scan-line chunks). Byte layouts:
``docs/btf-formats.md`` section 1. ``write_dfmf``, ``write_dfmf_factors`` and
``write_bdi`` (in ``bonn_write.py``) make valid files with known content.

Laziness. Factorised files keep only their factors in memory (``U`` and
``SxV`` per channel, a few MB to a few tens of MB for UBO2014) and compute a
value on demand as the dot product of one ``U`` row and one ``SxV`` row, so a
random sample or a crop costs only what it touches. BDI files are memory
mapped (uncompressed and sparse) or decompressed chunk by chunk (bzip2, a
small cache).

Decoding order (per value): matrix product; undo the colour model; restore the
dynamic range (FMF ``dynamic_range_reduction != 0``: ``exp(x) - eps``); divide
by ``cos(theta_l)`` if the cosine flag is set. Nothing is clamped: the data is
HDR.

Cosine flag, our reading. The meta block's ``cosine_flag`` says that the
stored values *include* the foreshortening factor ``cos(theta_l)``; the
reader divides it out (by ``max(cos(theta_l), COS_FLOOR)`` so a light at
exactly 90 degrees stays finite). If the flag is not set, the stored values
are taken as they are, i.e. as values without the cosine. Either way the
dataset's ``info.cosine_included`` is False, and ``info.extra["cosine_flag"]``
records what the file said. The writers invert this: they store the dataset's
values as they are and set the flag to ``dataset.cosine_included``.

Texel order (``ORIENTATIONS``). The readers disagree on how the ``w*h`` texel
rows of ``SxV``/``W`` map to the image; let ``h, w`` be the file's height and
width and ``(y, x)`` the texel of the returned dataset (row, column, (0, 0)
top left). The stored row ``r`` read for ``(y, x)`` is:

- ``"btflib"`` (default; the MATLAB reader of the format's authors,
  ``sub2ind([h, w], y, x)``): ``r = x*h + y``, column-major; dataset h x w;
- ``"btfhh"`` (``btf.hh``): ``r = (h-1-y)*w + x``, row-major then flipped
  vertically; dataset h x w;
- ``"transpose"``: the btflib image transposed, ``r = y*h + x``; dataset
  w x h (swapped when the texture is not square);
- ``"flipud"``: the btflib image upside down, ``r = x*h + (h-1-y)``;
- ``"fliplr"``: the btflib image mirrored, ``r = (w-1-x)*h + y``.

(The layout table of btf-formats.md writes ``SxV[y*w + x]``, which is the
btf.hh reading before its flip; we follow btflib by default.) FMF uses the same
texel rows; PVF uses them for its weight rows ``W``.

BDI chunks store scan lines, ``[y][x]`` in C order, so for BDI ``"btflib"``
means the stored order; ``"transpose"``, ``"flipud"`` and ``"fliplr"`` apply
that transform to the scan-line image, and ``"btfhh"`` is read as ``"flipud"``
(btf.hh flips images vertically; an assumption, not verified on a real BDI).

BDI sparse compression (2), our reading: ``mask[w*h]`` (row-major, one byte per
texel) marks the texels that are stored; a chunk holds, in scan order, only the
masked-in texels of its lines, each as ``[v][l][c]`` half floats; texels not
stored read as 0. With compression 0 or 1 every texel is stored and the mask
is only recorded. Compression 1 is a bzip2 stream of the uncompressed chunk.

Colour models (DFMF): 0 RGB, 1 YUV, 3 PCA (``x @ M + mean``), 4 YCoCg,
9 Ylog-UV, 10 Ylog-Ulog-Vlog, 11 UBO2014 (``Y = exp(c0) - eps``,
``U = c1 (Y + eps)``, ``V = c2 (Y + eps)``, then the YUV matrix), 12 log RGB
(``exp(c) - eps``); ``eps = 1e-5``. 0, 3, 11 and 12 follow the documented
formulas; 1, 4, 9 and 10 use the standard definitions (see ``decode_color``).

Hostile input: every size field is checked against the remaining bytes
before anything is allocated; any problem is a ``BTFFormatError(path, ...)``.

This module reads the bodies (``read_bonn``); the lazy datasets, colour models and orientations are in
``trainer.formats.bonn_datasets`` (re-exported here; its ``GATHER_CHUNK`` and ``BLOCK_VALUES`` tune them).
"""

from __future__ import annotations

import os
import pathlib

import numpy as np

from ..core.dataset import Dataset
from ..core.errors import BTFFormatError
from .bonn_datasets import (  # noqa: F401 (re-exported: trainer.formats.bonn is their interface)
    BLOCK_VALUES,
    BZ2_CACHE_BYTES,
    COLOR_MODELS,
    COS_FLOOR,
    EPS,
    GATHER_CHUNK,
    ORIENTATIONS,
    YUV_TO_RGB,
    BDIBonnDataset,
    FactorizedBonnDataset,
    PVFBonnDataset,
    decode_color,
    factor_rows,
    oriented_shape,
    scanline_coords,
)
from .bonn_header import BonnHeader, Cursor, read_header, read_rotations, scalar_dtype


# -- bodies -------------------------------------------------------------------------------------
def _check_finite(cur: Cursor, a: np.ndarray, what: str) -> None:
    bad = a.size - int(np.count_nonzero(np.isfinite(a)))
    if bad:
        raise cur.fail(f"{bad} non-finite value(s) (NaN or Inf) in {what}")


def _read_factor(cur: Cursor, what: str, expect_rows: int, expect_cols: int, rows_label: str, cols_label: str):
    """``u8 scalar_size, u32 ncomp, u32 rows, u32 cols``, then S, U, SxV; returns (S, U, SxV) as float32/64."""
    ss = cur.u8(f"{what} scalar size")
    dt = scalar_dtype(cur, ss, what)
    ncomp = cur.u32(f"{what} component count")
    rows = cur.u32(f"{what} row count")
    cols = cur.u32(f"{what} column count")
    if rows != expect_rows:
        raise cur.fail(f"{what}: {rows} rows, expected {rows_label} = {expect_rows}")
    if cols != expect_cols:
        raise cur.fail(f"{what}: {cols} columns, expected {cols_label} = {expect_cols}")
    total = (ncomp + rows * ncomp + cols * ncomp) * ss
    if total > cur.remaining:
        raise cur.fail(f"{what}: {ncomp} components of {rows} x {cols} ({ss}-byte scalars) need {total} bytes "
                       f"at offset {cur.pos}, only {cur.remaining} remain")
    out_dt = np.float64 if ss == 8 else np.float32
    s = cur.array(dt, ncomp, f"{what} singular values").astype(out_dt)
    u = cur.array(dt, rows * ncomp, f"{what} U").astype(out_dt).reshape(rows, ncomp)
    sxv = cur.array(dt, cols * ncomp, f"{what} SxV").astype(out_dt).reshape(cols, ncomp)
    _check_finite(cur, u, f"{what} U")
    _check_finite(cur, sxv, f"{what} SxV")
    return s, u, sxv, ss


def _wh(hdr: BonnHeader) -> str:
    return f"width x height = {hdr.width} x {hdr.height}"


def _check_end(cur: Cursor, what: str) -> None:
    if cur.pos != cur.size:
        raise cur.fail(f"{cur.size - cur.pos} trailing bytes after {what} (offset {cur.pos} of {cur.size})")


def _require_rgb(cur: Cursor, hdr: BonnHeader) -> None:
    if hdr.n_channels != 3:
        raise cur.fail(f"{hdr.n_channels} colour channels {list(hdr.channels)}; only 3-channel (RGB) "
                       f"BTFs are supported")


def _read_dfmf(cur, hdr, path, orientation):
    if hdr.has_rotations:
        read_rotations(cur, hdr)
    _require_rgb(cur, hdr)
    ncomp_max = cur.u32("DFMF maximum component count")
    model = cur.i32("DFMF colour model")
    mean = np.array(cur.unpack("3f", "DFMF colour mean"), np.float64)
    transform = np.array(cur.unpack("9f", "DFMF colour transform"), np.float64).reshape(3, 3)
    if model not in COLOR_MODELS:
        raise cur.fail(f"unknown DFMF colour model {model} (known: {sorted(COLOR_MODELS)})")
    if model == 3 and not (np.isfinite(mean).all() and np.isfinite(transform).all()):
        raise cur.fail("DFMF PCA colour model has a non-finite mean or transform")
    n_cfg = hdr.n_lights * hdr.n_views
    factors, ncomps, sizes = [], [], []
    for c in range(3):
        _, u, sxv, ss = _read_factor(cur, f"DFMF channel {c}", n_cfg, hdr.width * hdr.height,
                                     f"lights x views = {hdr.n_lights} x {hdr.n_views}", _wh(hdr))
        factors.append((u, sxv))
        ncomps.append(u.shape[1])
        sizes.append(ss)
    _check_end(cur, "the last DFMF channel")
    extra = {"ncomp_max": ncomp_max, "ncomp": ncomps, "scalar_size": sizes, "color_model": model,
             "color_model_name": COLOR_MODELS[model], "color_mean": mean.tolist(),
             "color_transform": transform.tolist()}
    return FactorizedBonnDataset(path, hdr, orientation, "DFMF", factors, model, mean, transform, extra)


def _read_fmf(cur, hdr, path, orientation):
    if hdr.has_rotations:
        read_rotations(cur, hdr)
    _require_rgb(cur, hdr)
    extra = {"header_version": 0, "dynamic_range_reduction": 0}
    heightmap = None
    if hdr.extended:
        hv = cur.u8("FMF header version")
        extra["header_version"] = hv
        if hv >= 1:
            extra["dynamic_range_reduction"] = cur.u32("FMF dynamic range reduction")
        if hv >= 2:
            hw = cur.u32("height map width")
            hh = cur.u32("height map height")
            if hw * hh * 2 > cur.remaining:
                raise cur.fail(f"height map {hw} x {hh} needs {hw * hh * 2} bytes at offset {cur.pos}, "
                               f"only {cur.remaining} remain")
            heightmap = cur.array("<f2", hw * hh, "height map").astype(np.float32).reshape(hh, hw)
            extra["heightmap_shape"] = [hh, hw]
    ncomp_total = cur.u32("FMF component count")
    n_cfg = hdr.n_lights * hdr.n_views
    _, u, sxv, ss = _read_factor(cur, "FMF factors", 3 * n_cfg, hdr.width * hdr.height,
                                 f"channels x lights x views = 3 x {hdr.n_lights} x {hdr.n_views}", _wh(hdr))
    _check_end(cur, "the FMF factors")
    extra.update({"ncomp_max": ncomp_total, "ncomp": [u.shape[1]], "scalar_size": [ss]})
    factors = [(np.ascontiguousarray(u[c::3]), sxv) for c in range(3)]   # row (v*nL + l)*nC + c
    ds = FactorizedBonnDataset(path, hdr, orientation, "FMF", factors, 0, None, None, extra)
    ds.heightmap = heightmap
    return ds


def _read_pvf(cur, hdr, path, orientation):
    if hdr.has_rotations:
        read_rotations(cur, hdr)
    _require_rgb(cur, hdr)
    ncomp_total = cur.u32("PVF component count")
    n_slots = cur.u32("PVF view slot count")
    if n_slots != hdr.n_views:
        raise cur.fail(f"PVF has {n_slots} view slots but {hdr.n_views} views")
    cols, dim = hdr.width * hdr.height, 3 * hdr.n_lights
    views, ncomps = [], []
    for v in range(n_slots):
        what = f"PVF view {v}"
        ss = cur.u8(f"{what} scalar size")
        dt = scalar_dtype(cur, ss, what)
        ncomp = cur.u32(f"{what} component count")
        n_weights = cur.u32(f"{what} weight count")
        d = cur.u32(f"{what} dimension")
        if n_weights != cols:
            raise cur.fail(f"{what}: {n_weights} weight rows, expected {_wh(hdr)} = {cols}")
        if d != dim:
            raise cur.fail(f"{what}: dimension {d}, expected channels x lights = {dim}")
        total = (ncomp + d + d * ncomp + n_weights * ncomp) * ss
        if total > cur.remaining:
            raise cur.fail(f"{what}: needs {total} bytes at offset {cur.pos}, only {cur.remaining} remain")
        out_dt = np.float64 if ss == 8 else np.float32
        cur.array(dt, ncomp, f"{what} eigenvalues")
        mean = cur.array(dt, d, f"{what} mean").astype(np.float64)
        basis = cur.array(dt, d * ncomp, f"{what} basis").astype(out_dt).reshape(d, ncomp)
        weights = cur.array(dt, n_weights * ncomp, f"{what} weights").astype(out_dt).reshape(n_weights, ncomp)
        for a, name in ((mean, "mean"), (basis, "basis"), (weights, "weights")):
            _check_finite(cur, a, f"{what} {name}")
        views.append((weights, basis, mean))
        ncomps.append(ncomp)
    _check_end(cur, "the last PVF view")
    return PVFBonnDataset(path, hdr, orientation, views, {"ncomp_max": ncomp_total, "ncomp": ncomps})


def _read_bdi(cur, hdr, path, orientation):
    _require_rgb(cur, hdr)
    lines = cur.u32("BDI scan lines per chunk")
    compression = cur.u8("BDI compression")
    if lines < 1:
        raise cur.fail("BDI scan lines per chunk is 0")
    if compression not in (0, 1, 2):
        raise cur.fail(f"unknown BDI compression {compression} (0 none, 1 bzip2, 2 sparse)")
    h, w = hdr.height, hdr.width
    mask = cur.array(np.uint8, w * h, f"BDI mask of {w} x {h} texels").reshape(h, w)
    if hdr.has_rotations:
        read_rotations(cur, hdr)
    texel_bytes = hdr.n_lights * hdr.n_views * 3 * 2
    n_chunks = -(-h // lines)
    chunks = []
    for i in range(n_chunks):
        y0 = i * lines
        rows = min(lines, h - y0)
        nbytes = cur.u32(f"BDI chunk {i} size")
        if compression == 2:
            stored = int(np.count_nonzero(mask[y0:y0 + rows]))
        else:
            stored = rows * w
        if compression != 1 and nbytes != stored * texel_bytes:
            raise cur.fail(f"BDI chunk {i} holds {nbytes} bytes, expected {stored} texels x {texel_bytes} "
                           f"bytes = {stored * texel_bytes}")
        chunks.append((cur.pos, nbytes))
        cur.skip(nbytes, f"BDI chunk {i} data")
    _check_end(cur, "the last BDI chunk")
    extra = {"compression": compression, "lines_per_chunk": lines,
             "masked_texels": int(np.count_nonzero(mask == 0))}
    return BDIBonnDataset(path, hdr, orientation, lines, compression, mask, chunks, extra)


_BODIES = {"DFMF": _read_dfmf, "FMF": _read_fmf, "PVF": _read_pvf, "BDI": _read_bdi}


def read_bonn(path: str | os.PathLike, orientation: str = "btflib") -> Dataset:
    """Open a Bonn ``.btf`` lazily (see the module docstring); raises ``BTFFormatError``."""
    p = pathlib.Path(path)
    if orientation not in ORIENTATIONS:
        raise BTFFormatError(p, f"unknown orientation {orientation!r}; choose one of {', '.join(ORIENTATIONS)}")
    try:
        f = open(p, "rb")
    except OSError as exc:
        raise BTFFormatError(p, f"cannot open: {exc.strerror or exc}") from None
    with f:
        try:
            size = os.fstat(f.fileno()).st_size
            cur = Cursor(f, p, size)
            hdr = read_header(cur)
            return _BODIES[hdr.kind](cur, hdr, p, orientation)
        except BTFFormatError:
            raise
        except (OSError, ValueError, OverflowError, MemoryError) as exc:  # safety net, should not happen
            raise BTFFormatError(p, f"cannot read Bonn BTF: {type(exc).__name__}: {exc}") from None


from .bonn_write import write_bdi, write_dfmf, write_dfmf_factors  # noqa: E402  (re-exported for formats/__init__.py)

__all__ = ["ORIENTATIONS", "read_bonn", "write_dfmf", "write_bdi", "write_dfmf_factors", "decode_color", "factor_rows",
           "FactorizedBonnDataset", "PVFBonnDataset", "BDIBonnDataset"]
