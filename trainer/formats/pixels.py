"""Pixel decoding of the image-folder and zip-archive readers (``trainer.formats.images`` re-exports it):
EXR through ``trainer.core.exr``; PNG / JPEG through Pillow, 16-bit RGB(A) PNGs by a small reader here; the
exact sRGB EOTF; header-only image sizes; finiteness checks.
"""

from __future__ import annotations

import pathlib
import struct
import zlib

import numpy as np

from ..core.errors import BTFFormatError

COLOR_SPACES = ("linear", "srgb")
EXR_SUFFIXES = (".exr",)
LDR_SUFFIXES = (".png", ".jpg", ".jpeg")


# -- pixel decoding (shared with the zip-archive reader) ----------------------------------------------

def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The exact sRGB EOTF on values in [0, 1]."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _pil(path):
    try:
        from PIL import Image  # noqa: PLC0415 (lazy: Blender may not ship pillow)
    except ImportError:
        raise BTFFormatError(path, "the pillow package is not installed; install it (pip install pillow) "
                                   "to read PNG or JPEG images") from None
    return Image


def _to_rgb(a: np.ndarray, path) -> np.ndarray:
    """(H, W), (H, W, 1..4) -> (H, W, 3): grey replicated, alpha dropped."""
    if a.ndim == 2:
        return np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim == 3 and a.shape[2] in (1, 2):
        return np.repeat(a[:, :, :1], 3, axis=2)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        return a[:, :, :3]
    raise BTFFormatError(path, f"unsupported image layout {a.shape}")


def _png_ihdr(data: bytes):
    if len(data) < 33 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    w, h, depth, ctype, _comp, _filt, interlace = struct.unpack(">IIBBBBB", data[16:29])
    return w, h, depth, ctype, interlace


def _paeth_row(cur: bytearray, prev: bytes, bpp: int, kind: int) -> None:
    n = len(cur)
    if kind == 3:
        for i in range(n):
            a = cur[i - bpp] if i >= bpp else 0
            cur[i] = (cur[i] + ((a + prev[i]) >> 1)) & 0xFF
        return
    for i in range(n):
        a = cur[i - bpp] if i >= bpp else 0
        b = prev[i]
        c = prev[i - bpp] if i >= bpp else 0
        p = a + b - c
        pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
        pred = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
        cur[i] = (cur[i] + pred) & 0xFF


def read_png16(path, data: bytes) -> np.ndarray:
    """Decode a non-interlaced 16-bit PNG: uint16 (H, W, channels)."""
    ihdr = _png_ihdr(data)
    if ihdr is None:
        raise BTFFormatError(path, "not a PNG file")
    w, h, depth, ctype, interlace = ihdr
    channels = {0: 1, 2: 3, 4: 2, 6: 4}.get(ctype)
    if depth != 16 or channels is None:
        raise BTFFormatError(path, f"16-bit PNG reader: unsupported bit depth {depth} / colour type {ctype}")
    if interlace:
        raise BTFFormatError(path, "interlaced 16-bit PNG is not supported; save it non-interlaced")
    pos, idat = 8, []
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        ctype_b = data[pos + 4:pos + 8]
        if ctype_b == b"IDAT":
            idat.append(data[pos + 8:pos + 8 + length])
        elif ctype_b == b"IEND":
            break
        pos += 12 + length
    bpp = 2 * channels
    stride = w * bpp
    expected = h * (stride + 1)
    try:
        dec = zlib.decompressobj()
        raw = dec.decompress(b"".join(idat), expected + 1)
    except zlib.error as exc:
        raise BTFFormatError(path, f"corrupt PNG data: {exc}") from None
    if len(raw) < expected:
        raise BTFFormatError(path, f"truncated PNG data ({len(raw)} of {expected} bytes)")
    rows = np.frombuffer(raw[:expected], dtype=np.uint8).reshape(h, stride + 1)
    out = np.zeros((h, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.uint8)
    for y in range(h):
        kind, line = int(rows[y, 0]), rows[y, 1:]
        if kind == 0:
            cur = line.copy()
        elif kind == 1:
            lanes = line.reshape(w, bpp).astype(np.int64)
            cur = (np.cumsum(lanes, axis=0) & 0xFF).astype(np.uint8).reshape(-1)
        elif kind == 2:
            cur = (line.astype(np.uint16) + prev).astype(np.uint8)
        elif kind in (3, 4):
            buf = bytearray(line.tobytes())
            _paeth_row(buf, prev.tobytes(), bpp, kind)
            cur = np.frombuffer(bytes(buf), dtype=np.uint8)
        else:
            raise BTFFormatError(path, f"corrupt PNG: unknown filter type {kind} in row {y}")
        out[y] = cur
        prev = cur
    return out.view(">u2").reshape(h, w, channels).astype(np.uint16)


def read_ldr_bytes(path, data: bytes, color_space: str) -> np.ndarray:
    """Decode PNG/JPEG bytes to linear float32 (H, W, 3) per ``color_space``."""
    ihdr = _png_ihdr(data)
    if ihdr is not None and ihdr[2] == 16 and ihdr[3] in (2, 4, 6):
        arr = read_png16(path, data).astype(np.float64) / 65535.0
    else:
        Image = _pil(path)
        import io  # noqa: PLC0415
        try:
            with Image.open(io.BytesIO(data)) as im:
                im.load()
                if im.mode in ("I;16", "I;16B", "I;16L", "I;16N"):
                    arr = np.asarray(im, dtype=np.uint16).astype(np.float64) / 65535.0
                elif im.mode == "I":
                    arr = np.asarray(im, dtype=np.int64).astype(np.float64) / 65535.0
                elif im.mode in ("L", "LA", "RGB", "RGBA"):
                    arr = np.asarray(im, dtype=np.uint8).astype(np.float64) / 255.0
                elif im.mode == "F":
                    arr = np.asarray(im, dtype=np.float64)
                else:
                    arr = np.asarray(im.convert("RGB"), dtype=np.uint8).astype(np.float64) / 255.0
        except BTFFormatError:
            raise
        except Exception as exc:  # pillow raises many types (OSError, SyntaxError, ValueError...)
            raise BTFFormatError(path, f"cannot decode image: {exc}") from None
    arr = _to_rgb(arr, path)
    if color_space == "srgb":
        arr = srgb_to_linear(arr)
    return arr.astype(np.float32)


def ldr_size(path, data_head: bytes | None = None) -> tuple[int, int]:
    """(height, width) of a PNG/JPEG from its header."""
    if data_head is None:
        with open(path, "rb") as f:
            data_head = f.read(64)
    ihdr = _png_ihdr(data_head)
    if ihdr is not None:
        return ihdr[1], ihdr[0]
    Image = _pil(path)
    try:
        with Image.open(path) as im:
            return im.size[1], im.size[0]
    except Exception as exc:
        raise BTFFormatError(path, f"cannot read image header: {exc}") from None


def check_finite(path, arr: np.ndarray) -> np.ndarray:
    bad = int(np.count_nonzero(~np.isfinite(arr)))
    if bad:
        raise BTFFormatError(path, f"image holds {bad} non-finite values (NaN or Inf)")
    return arr


def read_image_file(path: pathlib.Path, color_space: str) -> np.ndarray:
    """One image of the folder as linear float32 (H, W, 3)."""
    suffix = path.suffix.lower()
    if suffix in EXR_SUFFIXES:
        from ..core import exr  # noqa: PLC0415
        arr = exr.read_rgba(path)[:, :, :3]
    else:
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise BTFFormatError(path, f"cannot read image: {exc.strerror or exc}") from None
        arr = read_ldr_bytes(path, data, color_space)
    return check_finite(path, np.ascontiguousarray(arr, dtype=np.float32))


def image_size(path: pathlib.Path) -> tuple[int, int]:
    if path.suffix.lower() in EXR_SUFFIXES:
        from ..core import exr  # noqa: PLC0415
        return exr.exr_size(path)
    return ldr_size(path)
