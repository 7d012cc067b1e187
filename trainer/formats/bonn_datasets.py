"""The lazy Bonn datasets (``trainer.formats.bonn`` re-exports them; see its docstring for the format):
the colour models, the texel orientations, and the factorised (DFMF/FMF), PVF and BDI datasets that
decode values on demand.
"""

from __future__ import annotations

import bz2
import collections
import pathlib

import numpy as np

from ..core.dataset import Dataset, DatasetInfo
from ..core.errors import BTFFormatError
from ..core.sampling import AngularSampling
from .bonn_header import BonnHeader

ORIENTATIONS = ("btflib", "btfhh", "transpose", "flipud", "fliplr")
EPS = 1e-5
COS_FLOOR = 1e-4
YUV_TO_RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])
COLOR_MODELS = {0: "RGB", 1: "YUV", 3: "PCA", 4: "YCoCg", 9: "Ylog-UV", 10: "Ylog-Ulog-Vlog",
                11: "UBO2014 Ylog-U/Y-V/Y", 12: "log RGB"}
GATHER_CHUNK = 1 << 16          # samples per vectorised step (bounds temporaries to a few MB)
BZ2_CACHE_BYTES = 256 << 20
BLOCK_VALUES = 1 << 22           # float64 temporaries per block step (32 MB)


# -- colour models ------------------------------------------------------------------------------
def decode_color(ch: np.ndarray, model: int, mean: np.ndarray | None = None,
                 transform: np.ndarray | None = None) -> np.ndarray:
    """Stored channels (..., 3) -> RGB (..., 3), float64. See the module docstring."""
    ch = np.asarray(ch, dtype=np.float64)
    c0, c1, c2 = ch[..., 0], ch[..., 1], ch[..., 2]
    if model == 0:
        return ch
    if model == 3:
        return ch @ np.asarray(transform, np.float64).reshape(3, 3) + np.asarray(mean, np.float64).reshape(3)
    if model == 12:
        return np.exp(ch) - EPS
    if model == 4:
        # Standard YCoCg (Malvar & Sullivan): R = Y + Co - Cg, G = Y + Cg, B = Y - Co - Cg.
        t = c0 - c2
        return np.stack([t + c1, c0 + c2, t - c1], axis=-1)
    if model == 1:
        yuv = ch
    elif model == 11:
        y = np.exp(c0) - EPS
        yuv = np.stack([y, c1 * (y + EPS), c2 * (y + EPS)], axis=-1)
    elif model == 9:
        # Assumed (undocumented): log luminance, U and V stored plainly.
        yuv = np.stack([np.exp(c0) - EPS, c1, c2], axis=-1)
    elif model == 10:
        # Assumed (undocumented): every channel stored as log(x + eps).
        yuv = np.exp(ch) - EPS
    else:
        raise ValueError(f"colour model {model}")
    return yuv @ YUV_TO_RGB.T


# -- orientation --------------------------------------------------------------------------------
def oriented_shape(orientation: str, h: int, w: int) -> tuple[int, int]:
    return (w, h) if orientation == "transpose" else (h, w)


def factor_rows(orientation: str, h: int, w: int, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Stored texel row (of SxV / W) for dataset texels (y, x); h, w are the file's sizes."""
    y = np.asarray(y, np.int64)
    x = np.asarray(x, np.int64)
    if orientation == "btflib":
        return x * h + y
    if orientation == "btfhh":
        return (h - 1 - y) * w + x
    if orientation == "transpose":
        return y * h + x
    if orientation == "flipud":
        return x * h + (h - 1 - y)
    return (w - 1 - x) * h + y   # fliplr


def scanline_coords(orientation: str, h: int, w: int, y: np.ndarray, x: np.ndarray):
    """Stored (row, column) of a BDI scan-line image for dataset texels (y, x)."""
    y = np.asarray(y, np.int64)
    x = np.asarray(x, np.int64)
    if orientation == "btflib":
        return y, x
    if orientation in ("btfhh", "flipud"):
        return h - 1 - y, x
    if orientation == "transpose":
        return x, y
    return y, w - 1 - x          # fliplr


def _sampling(hdr: BonnHeader) -> AngularSampling:
    return AngularSampling.product(hdr.light_theta, hdr.light_phi, hdr.view_theta, hdr.view_phi,
                                   name=f"bonn {hdr.n_lights}x{hdr.n_views}")


class _BonnDataset(Dataset):
    """Shared decoding: dynamic range, cosine flag, orientation."""

    def __init__(self, path, hdr: BonnHeader, orientation: str, fmt: str, extra: dict):
        self.path = pathlib.Path(path)
        self.header = hdr
        self.orientation = orientation
        self.file_height, self.file_width = hdr.height, hdr.width
        self.rotations = hdr.rotations
        self.dynamic_range_reduction = int(extra.get("dynamic_range_reduction", 0))
        meta = hdr.extra()
        meta.update(extra)
        meta["orientation"] = orientation
        if hdr.cosine_flag:
            meta["cos_floor"] = COS_FLOOR
        label = f"colour model {extra['color_model']}" if "color_model" in extra else f"{hdr.n_channels} channels"
        info = DatasetInfo(cosine_included=False,
                           texel_size_mm=(1.0 / hdr.ppmm) if hdr.ppmm > 0 and np.isfinite(hdr.ppmm) else None,
                           source=f"{path} ({fmt}, {label})", extra=meta)
        h, w = oriented_shape(orientation, hdr.height, hdr.width)
        super().__init__(h, w, _sampling(hdr), info)
        cos_l = np.cos(self.sampling.light_theta)
        self._inv_cos = 1.0 / np.maximum(cos_l, COS_FLOOR) if hdr.cosine_flag else None

    @staticmethod
    def _texel_steps(n_texels: int, n_configs: int):
        """Slices of texels so that one step's float64 temporaries hold about ``BLOCK_VALUES`` values."""
        step = max(1, BLOCK_VALUES // max(1, 3 * n_configs))
        for s in range(0, max(n_texels, 1), step):
            yield slice(s, s + step)

    def _finish(self, rgb: np.ndarray, configs: np.ndarray) -> np.ndarray:
        """Dynamic range and cosine; ``rgb`` is (N, 3) with ``configs`` (N,) or (T, n, 3) with (n,)."""
        if self.dynamic_range_reduction:
            rgb = np.exp(rgb) - EPS
        if self._inv_cos is not None:
            rgb = rgb * self._inv_cos[configs][..., None]
        return rgb.astype(np.float32, copy=False)


class FactorizedBonnDataset(_BonnDataset):
    """DFMF / FMF: per channel ``value_c = U_c[config] . SxV_c[texel row]``, then decoding."""

    def __init__(self, path, hdr, orientation, fmt, factors, color_model=0, color_mean=None,
                 color_transform=None, extra=None):
        extra = dict(extra or {})
        super().__init__(path, hdr, orientation, fmt, extra)
        self.factors = factors                       # [(U (rows, k), SxV (cols, k))] x 3
        self.color_model = int(color_model)
        self.color_mean = None if color_mean is None else np.asarray(color_mean, np.float64)
        self.color_transform = None if color_transform is None else np.asarray(color_transform, np.float64)

    @property
    def factor_nbytes(self) -> int:
        seen, total = set(), 0
        for pair in self.factors:
            for a in pair:
                if id(a) not in seen:
                    seen.add(id(a))
                    total += a.nbytes
        return total

    def _rows(self, ty, tx):
        return factor_rows(self.orientation, self.file_height, self.file_width, ty, tx)

    def _decode(self, ch, configs):
        rgb = decode_color(ch, self.color_model, self.color_mean, self.color_transform)
        return self._finish(rgb, configs)

    def _gather(self, ty, tx, configs):
        rows = self._rows(ty, tx)
        configs = np.asarray(configs, np.int64)
        out = np.empty((rows.size, 3), dtype=np.float32)
        for s in range(0, rows.size, GATHER_CHUNK):
            r, c = rows[s:s + GATHER_CHUNK], configs[s:s + GATHER_CHUNK]
            ch = np.empty((r.size, 3), dtype=np.float64)
            cache: dict[int, np.ndarray] = {}
            for i, (u, sxv) in enumerate(self.factors):
                t = cache.get(id(sxv))
                if t is None:
                    t = cache[id(sxv)] = sxv[r]
                ch[:, i] = np.einsum("nk,nk->n", u[c], t, dtype=np.float64, casting="unsafe")
            out[s:s + GATHER_CHUNK] = self._decode(ch, c)
        return out

    def _block(self, y, x, h, w, configs):
        yy, xx = np.meshgrid(np.arange(y, y + h), np.arange(x, x + w), indexing="ij")
        rows = self._rows(yy.ravel(), xx.ravel())
        configs = np.asarray(configs, np.int64)
        u_sel = [np.asarray(u[configs], np.float64).T for u, _ in self.factors]
        out = np.empty((rows.size, configs.size, 3), dtype=np.float32)
        for sl in self._texel_steps(rows.size, configs.size):
            r = rows[sl]
            ch = np.empty((r.size, configs.size, 3), dtype=np.float64)
            cache: dict[int, np.ndarray] = {}
            for i, (_, sxv) in enumerate(self.factors):
                t = cache.get(id(sxv))
                if t is None:
                    t = cache[id(sxv)] = np.asarray(sxv[r], np.float64)
                ch[:, :, i] = t @ u_sel[i]
            out[sl] = self._decode(ch, configs)
        return out.reshape(h, w, configs.size, 3)


class PVFBonnDataset(_BonnDataset):
    """PVF: per view ``v``, ``value[r, l, c] = W_v[r] . C_v[l*nC + c] + mean_v[l*nC + c]``."""

    def __init__(self, path, hdr, orientation, views, extra=None):
        super().__init__(path, hdr, orientation, "PVF", dict(extra or {}))
        self.views = views                           # [(W (cols, k), C (dim, k), mean (dim,))] per view

    @property
    def factor_nbytes(self) -> int:
        return sum(a.nbytes for view in self.views for a in view)

    def _rows(self, ty, tx):
        return factor_rows(self.orientation, self.file_height, self.file_width, ty, tx)

    def _gather(self, ty, tx, configs):
        rows = self._rows(ty, tx)
        configs = np.asarray(configs, np.int64)
        nl = self.sampling.n_lights
        out = np.empty((rows.size, 3), dtype=np.float64)
        view = configs // nl
        for v in np.unique(view):
            sel = np.nonzero(view == v)[0]
            w_v, c_v, mean_v = self.views[v]
            dims = (configs[sel] % nl)[:, None] * 3 + np.arange(3)
            wt = np.asarray(w_v[rows[sel]], np.float64)
            out[sel] = np.einsum("nk,nck->nc", wt, c_v[dims]) + mean_v[dims]
        return self._finish(out, configs)

    def _block(self, y, x, h, w, configs):
        yy, xx = np.meshgrid(np.arange(y, y + h), np.arange(x, x + w), indexing="ij")
        rows = self._rows(yy.ravel(), xx.ravel())
        configs = np.asarray(configs, np.int64)
        nl = self.sampling.n_lights
        view = configs // nl
        per_view = []
        for v in np.unique(view):
            sel = np.nonzero(view == v)[0]
            w_v, c_v, mean_v = self.views[v]
            dims = ((configs[sel] % nl)[:, None] * 3 + np.arange(3)).ravel()
            per_view.append((w_v, sel, np.asarray(c_v[dims], np.float64).T, mean_v[dims]))
        out = np.empty((rows.size, configs.size, 3), dtype=np.float32)
        for sl in self._texel_steps(rows.size, configs.size):
            r = rows[sl]
            vals = np.empty((r.size, configs.size, 3), dtype=np.float64)
            for w_v, sel, basis_t, mean in per_view:
                vals[:, sel, :] = (np.asarray(w_v[r], np.float64) @ basis_t + mean).reshape(r.size, sel.size, 3)
            out[sl] = self._finish(vals, configs)
        return out.reshape(h, w, configs.size, 3)


class BDIBonnDataset(_BonnDataset):
    """BDI: half floats in chunks of scan lines, ``[y_in_chunk][x][v][l][c]``."""

    def __init__(self, path, hdr, orientation, lines_per_chunk, compression, mask, chunks, extra=None):
        super().__init__(path, hdr, orientation, "BDI", dict(extra or {}))
        self.lines_per_chunk = lines_per_chunk
        self.compression = compression
        self.mask = mask                             # (h, w) uint8
        self.chunks = chunks                         # [(data offset, nbytes)]
        self._map = np.memmap(self.path, dtype=np.uint8, mode="r") if compression != 1 else None
        h, w = hdr.height, hdr.width
        # slot[y, x]: index of the texel among the stored texels of its chunk, -1 if not stored
        if compression == 2:
            stored = (mask != 0).reshape(-1)
            slot = np.full(h * w, -1, dtype=np.int64)
            per_chunk = lines_per_chunk * w
            for i in range(len(chunks)):
                s = stored[i * per_chunk:(i + 1) * per_chunk]
                idx = np.nonzero(s)[0]
                slot[i * per_chunk + idx] = np.arange(idx.size)
            self._slot = slot.reshape(h, w)
        else:
            self._slot = np.arange(h * w, dtype=np.int64).reshape(h, w) % (lines_per_chunk * w)
        self._cache: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()

    @property
    def factor_nbytes(self) -> int:
        return self.mask.nbytes + self._slot.nbytes

    def _chunk(self, i: int) -> np.ndarray:
        """Chunk ``i`` as (stored texels, n_configs, 3) float16 (a memory-map view, or decompressed)."""
        off, nbytes = self.chunks[i]
        n_cfg = self.n_configs
        if self.compression != 1:
            return self._map[off:off + nbytes].view("<f2").reshape(-1, n_cfg, 3)
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        lines = min(self.lines_per_chunk, self.file_height - i * self.lines_per_chunk)
        expect = lines * self.file_width * n_cfg * 3 * 2
        with open(self.path, "rb") as f:
            f.seek(off)
            raw = f.read(nbytes)
        dec = bz2.BZ2Decompressor()
        try:
            data = dec.decompress(raw, max_length=expect + 1)
        except (OSError, ValueError, EOFError) as exc:
            raise BTFFormatError(self.path, f"BDI chunk {i}: bzip2 data is corrupt ({exc})") from None
        if len(data) != expect or not dec.eof:
            raise BTFFormatError(self.path, f"BDI chunk {i}: bzip2 data decompresses to "
                                            f"{len(data)}{'+' if not dec.eof else ''} bytes, expected {expect}")
        arr = np.frombuffer(data, dtype="<f2").reshape(-1, n_cfg, 3)
        self._cache[i] = arr
        while len(self._cache) > 1 and sum(a.nbytes for a in self._cache.values()) > BZ2_CACHE_BYTES:
            self._cache.popitem(last=False)
        return arr

    def _locate(self, ty, tx):
        ys, xs = scanline_coords(self.orientation, self.file_height, self.file_width, ty, tx)
        return ys // self.lines_per_chunk, self._slot[ys, xs]

    def _gather(self, ty, tx, configs):
        chunk, slot = self._locate(ty, tx)
        configs = np.asarray(configs, np.int64)
        out = np.zeros((chunk.size, 3), dtype=np.float64)
        for i in np.unique(chunk):
            sel = np.nonzero((chunk == i) & (slot >= 0))[0]
            if sel.size:
                out[sel] = self._chunk(int(i))[slot[sel], configs[sel]]
        return self._finish(out, configs)

    def _block(self, y, x, h, w, configs):
        yy, xx = np.meshgrid(np.arange(y, y + h), np.arange(x, x + w), indexing="ij")
        chunk, slot = self._locate(yy.ravel(), xx.ravel())
        configs = np.asarray(configs, np.int64)
        all_cfg = configs.size == self.n_configs and np.array_equal(configs, np.arange(self.n_configs))
        out = np.zeros((chunk.size, configs.size, 3), dtype=np.float32)
        step = next(iter(self._texel_steps(chunk.size, configs.size))).stop
        for i in np.unique(chunk):
            sel = np.nonzero((chunk == i) & (slot >= 0))[0]
            data = self._chunk(int(i)) if sel.size else None
            for s in range(0, sel.size, step):
                part = sel[s:s + step]
                vals = data[slot[part]]
                out[part] = self._finish(vals if all_cfg else vals[:, configs], configs)
        return out.reshape(h, w, configs.size, 3)
