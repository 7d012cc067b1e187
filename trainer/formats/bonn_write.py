"""Writers of Bonn ``.btf`` files (``!DFMF08FCR`` and ``!BDIF06R2!``), so tests and users get known content.

Both stream the dataset by bands of texel rows (``Dataset.iter_blocks``), need a
product sampling, store the values as they are and set the cosine flag to
``dataset.cosine_included`` (unless told otherwise), write texel rows in the
btflib order (``r = x*h + y``; BDI: scan lines) and replace ``path``
atomically (``trainer.core.atomic.atomic_file``: a temporary
``.NAME.tmp-XXXX``, then ``os.replace``).
"""

from __future__ import annotations

import os
import pathlib
import struct

import numpy as np

from ..core.atomic import atomic_file
from ..core.dataset import Dataset
from ..core.errors import BTFFormatError
from .bonn_header import SCALAR_DTYPES, pack_meta, pack_sampling

EPS = 1e-5
YUV_TO_RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])
RGB_TO_YUV = np.linalg.inv(YUV_TO_RGB)
WRITABLE_COLOR_MODELS = (0, 11, 12)
MAX_NCOMP = 64
KEEP_ENCODED_BYTES = 256 << 20   # the SVD passes re-stream the dataset above this
FP16_MAX = 65504.0


def _require_product(dataset: Dataset, path) -> None:
    if not dataset.sampling.is_product:
        raise BTFFormatError(path, f"Bonn files need a product of a light list and a view list; the sampling "
                                   f"'{dataset.sampling.name}' of {dataset.n_configs} configurations is explicit")


def _header(dataset: Dataset, signature: bytes, cosine_flag: bool, ppmm: float | None, setup: str) -> bytes:
    if ppmm is None:
        ppmm = 1.0 / dataset.texel_size_mm if dataset.texel_size_mm else 0.0
    lt, lp = dataset.sampling.light_list()
    vt, vp = dataset.sampling.view_list()
    meta = pack_meta(setup=setup, sensor="", light_source="", ppmm=float(ppmm), cosine_flag=cosine_flag,
                     xml="", channels=("R", "G", "B"), version=4)
    return signature + meta + pack_sampling(lt, lp, vt, vp) + struct.pack("<II", dataset.width, dataset.height)


_atomic = atomic_file  # a temporary .NAME.tmp-XXXX beside the file, fsync, os.replace


def _cos_light(dataset: Dataset) -> np.ndarray:
    return np.cos(dataset.sampling.light_theta)


def _stored_values(block: np.ndarray, cos_factor: np.ndarray | None, path) -> np.ndarray:
    vals = np.asarray(block, dtype=np.float64)
    bad = vals.size - int(np.count_nonzero(np.isfinite(vals)))
    if bad:
        raise BTFFormatError(path, f"cannot write: the dataset holds {bad} non-finite value(s)")
    if cos_factor is not None:
        vals = vals * cos_factor[:, None]
    return vals


def encode_color(rgb: np.ndarray, model: int) -> np.ndarray:
    """RGB (..., 3) -> stored channels of colour model 0, 11 or 12 (inverse of ``bonn.decode_color``).

    11 and 12 take logarithms: luminance (11) or each channel (12) below 0 is stored as 0.
    """
    if model == 0:
        return rgb
    if model == 12:
        return np.log(np.maximum(rgb, 0.0) + EPS)
    yuv = rgb @ RGB_TO_YUV.T
    y_eps = np.maximum(yuv[..., 0], 0.0) + EPS
    return np.stack([np.log(y_eps), yuv[..., 1] / y_eps, yuv[..., 2] / y_eps], axis=-1)


def _texel_rows(h: int, w: int, y0: int, bh: int) -> np.ndarray:
    yy, xx = np.meshgrid(np.arange(y0, y0 + bh), np.arange(w), indexing="ij")
    return (xx * h + yy).ravel()       # btflib: column-major over the image


def _factorize(dataset: Dataset, model: int, cos_factor, ncomp: int, band_rows: int, seed: int, path):
    """Streaming randomised SVD per channel of the (configs x texels) matrix; exact at full rank.

    Returns [(S (k,), U (rows, k), SxV (cols, k))] x 3 in float64.
    """
    rows, cols = dataset.n_configs, dataset.n_texels
    h, w = dataset.height, dataset.width
    full = min(rows, cols)
    k = min(ncomp, full)
    l = min(k + 10, full)
    power = 0 if l == full else 2
    rng = np.random.default_rng(seed)

    # Small datasets are encoded once and kept; big ones are re-read (streamed) for every pass.
    kept: list | None = [] if rows * cols * 3 * 8 <= KEEP_ENCODED_BYTES else None

    def bands():
        if kept:
            yield from kept
            return
        for y0, block in dataset.iter_blocks(rows=band_rows):
            stored = encode_color(_stored_values(block, cos_factor, path), model)   # (bh, w, n, 3)
            a = np.ascontiguousarray(np.moveaxis(stored.reshape(-1, rows, 3), 2, 0))   # (3, texels, n)
            band = (_texel_rows(h, w, y0, block.shape[0]), a)
            if kept is not None:
                kept.append(band)
            yield band

    omega = rng.standard_normal((cols, l))
    y = np.zeros((3, rows, l))
    for r, a in bands():
        for c in range(3):
            y[c] += a[c].T @ omega[r]
    del omega
    for _ in range(power):
        q = [np.linalg.qr(y[c])[0] for c in range(3)]
        y = np.zeros((3, rows, l))
        for _, a in bands():
            for c in range(3):
                z = a[c] @ q[c]                 # (texels, l) = A_band^T Q
                y[c] += a[c].T @ z
    q = [np.linalg.qr(y[c])[0] for c in range(3)]
    del y
    bt = [np.zeros((cols, l)) for _ in range(3)]      # A^T Q
    for r, a in bands():
        for c in range(3):
            bt[c][r] = a[c] @ q[c]
    out = []
    for c in range(3):
        wv, s, zt = np.linalg.svd(bt[c], full_matrices=False)   # A^T Q = W S Z^T  ->  A = (Q Z) S W^T
        u = q[c] @ zt.T[:, :k]
        sxv = wv[:, :k] * s[:k]
        # deterministic signs: the largest |entry| of every U column is positive
        flip = np.sign(u[np.argmax(np.abs(u), axis=0), np.arange(k)])
        flip[flip == 0] = 1.0
        out.append((s[:k], u * flip, sxv * flip))
    return out


def write_dfmf(dataset: Dataset, path: str | os.PathLike, ncomp: int | None = None, scalar_size: int = 4,
               color_model: int = 0, cosine_flag: bool | None = None, ppmm: float | None = None,
               band_rows: int = 8, seed: int = 0, setup: str = "neural-btf write_dfmf") -> pathlib.Path:
    """Write ``dataset`` as a ``!DFMF08FCR`` file by a truncated SVD per colour channel.

    ``ncomp`` components per channel (default: full rank ``min(configs, texels)``, at most
    64). ``scalar_size`` 2, 4 or 8 (fp16, f32, f64). ``color_model`` 0 (RGB), 11 (UBO2014
    log luminance + chroma ratios) or 12 (log RGB). ``cosine_flag``: None stores the values
    as they are with the flag set to ``dataset.cosine_included``; True or False forces the
    flag and converts the values (multiplying or dividing by ``cos(theta_l)``). ``ppmm``
    defaults to ``1 / texel_size_mm`` (0 when unknown).
    """
    p = pathlib.Path(path)
    _require_product(dataset, p)
    if scalar_size not in SCALAR_DTYPES:
        raise BTFFormatError(p, f"cannot write: scalar size {scalar_size} is not 2, 4 or 8")
    if color_model not in WRITABLE_COLOR_MODELS:
        raise BTFFormatError(p, f"cannot write colour model {color_model}; writable: {WRITABLE_COLOR_MODELS}")
    full = min(dataset.n_configs, dataset.n_texels)
    k = min(full, MAX_NCOMP) if ncomp is None else int(ncomp)
    if k < 1 or k > full:
        raise BTFFormatError(p, f"cannot write: ncomp {k} must be in 1..{full} (min of configurations and texels)")
    cos_l = _cos_light(dataset)
    if cosine_flag is None or bool(cosine_flag) == dataset.cosine_included:
        flag, factor = dataset.cosine_included, None
    elif cosine_flag:
        flag, factor = True, cos_l                                   # add the cosine
    else:
        flag, factor = False, 1.0 / np.maximum(cos_l, 1e-4)          # remove it
    factors = _factorize(dataset, color_model, factor, k, max(1, int(band_rows)), seed, p)
    if scalar_size == 2:
        big = max(float(np.abs(a).max()) for f in factors for a in f)
        if big > FP16_MAX:
            raise BTFFormatError(p, f"cannot write fp16 factors: a factor entry of {big:.4g} exceeds the "
                                    f"half-float range ({FP16_MAX}); use scalar_size=4")
    if ppmm is None:
        ppmm = 1.0 / dataset.texel_size_mm if dataset.texel_size_mm else 0.0
    return write_dfmf_factors(p, dataset.sampling, dataset.height, dataset.width, factors,
                              color_model=color_model, scalar_size=scalar_size, cosine_flag=flag, ppmm=ppmm,
                              setup=setup)


def write_dfmf_factors(path: str | os.PathLike, sampling, height: int, width: int, factors,
                       color_model: int = 0, scalar_size: int = 4, cosine_flag: bool = False, ppmm: float = 0.0,
                       setup: str = "neural-btf write_dfmf_factors") -> pathlib.Path:
    """Write given factors as a ``!DFMF08FCR`` file, without ever expanding the tensor.

    ``factors``: three (S (k,), U (n_configs, k), SxV (height*width, k)) triples (S may be
    None: ones), SxV rows in file order (btflib: ``x*height + y``). ``sampling`` must be a
    product sampling. For benchmarks and tests that need a big file with known content.
    """
    p = pathlib.Path(path)
    if not sampling.is_product:
        raise BTFFormatError(p, "Bonn files need a product of a light list and a view list")
    if scalar_size not in SCALAR_DTYPES:
        raise BTFFormatError(p, f"cannot write: scalar size {scalar_size} is not 2, 4 or 8")
    if len(factors) != 3:
        raise BTFFormatError(p, f"cannot write: DFMF needs 3 channels of factors, got {len(factors)}")
    dt = SCALAR_DTYPES[scalar_size]
    n_texels = int(height) * int(width)
    lt, lp = sampling.light_list()
    vt, vp = sampling.view_list()
    meta = pack_meta(setup=setup, ppmm=float(ppmm), cosine_flag=bool(cosine_flag), channels=("R", "G", "B"))
    ks = []
    for c, (_, u, sxv) in enumerate(factors):
        if u.ndim != 2 or sxv.ndim != 2 or u.shape != (sampling.n_configs, sxv.shape[1]) or sxv.shape[0] != n_texels:
            raise BTFFormatError(p, f"cannot write channel {c}: U {u.shape} and SxV {sxv.shape} do not match "
                                    f"({sampling.n_configs}, k) and ({n_texels}, k)")
        ks.append(u.shape[1])
    with _atomic(p) as f:
        f.write(b"!DFMF08FCR" + meta + pack_sampling(lt, lp, vt, vp) + struct.pack("<II", width, height))
        f.write(struct.pack("<I", 0))                                 # no rotations
        f.write(struct.pack("<Ii3f9f", max(ks), color_model, 0.0, 0.0, 0.0, *np.eye(3).ravel()))
        for (s, u, sxv), k in zip(factors, ks):
            f.write(struct.pack("<BIII", scalar_size, k, sampling.n_configs, n_texels))
            f.write(np.ascontiguousarray(np.ones(k) if s is None else s, dtype=dt).tobytes())
            f.write(np.ascontiguousarray(u, dtype=dt).tobytes())
            f.write(np.ascontiguousarray(sxv, dtype=dt).tobytes())
    return p


def write_bdi(dataset: Dataset, path: str | os.PathLike, lines_per_chunk: int | None = None,
              ppmm: float | None = None, setup: str = "neural-btf write_bdi") -> pathlib.Path:
    """Write ``dataset`` as an uncompressed ``!BDIF06R2!`` file (half floats, scan-line chunks).

    Values are stored as they are; the cosine flag is ``dataset.cosine_included``. Values
    outside the half-float range are refused.
    """
    p = pathlib.Path(path)
    _require_product(dataset, p)
    texel_bytes = dataset.n_configs * 3 * 2
    line_bytes = dataset.width * texel_bytes
    if lines_per_chunk is None:
        lines_per_chunk = max(1, min(dataset.height, (64 << 20) // line_bytes))
    lines_per_chunk = int(lines_per_chunk)
    if lines_per_chunk < 1 or lines_per_chunk * line_bytes >= 1 << 32:
        raise BTFFormatError(p, f"cannot write: {lines_per_chunk} lines per chunk of {line_bytes} bytes each "
                                f"do not fit a chunk's 32-bit size")
    with _atomic(p) as f:
        f.write(_header(dataset, b"!BDIF06R2!", dataset.cosine_included, ppmm, setup))
        f.write(struct.pack("<IB", lines_per_chunk, 0))
        f.write(np.ones(dataset.n_texels, dtype=np.uint8).tobytes())   # every texel stored
        f.write(struct.pack("<I", 0))                                   # no rotations
        for y0, block in dataset.iter_blocks(rows=lines_per_chunk):
            vals = _stored_values(block, None, p)
            big = float(np.abs(vals).max())
            if big > FP16_MAX:
                raise BTFFormatError(p, f"cannot write BDI: value {big:.4g} in texel rows {y0}.. exceeds the "
                                        f"half-float range ({FP16_MAX})")
            data = vals.astype("<f2").tobytes()                          # [y][x][v][l][c]
            f.write(struct.pack("<I", len(data)))
            f.write(data)
    return p
