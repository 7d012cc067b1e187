"""UBO2003 and ATRIUM BTFs: zip archives of one image per configuration (btf-formats.md section 2).

Member names carry the angles in integer degrees, e.g.
``UBO2003/MANYFILES/tv030_pv030/00008 tl000 pl000 tv030 pv030.jpg``; they are
parsed with ``ANGLE_RE`` on the member's base name, not fixed offsets. The
direction set comes from the archive listing: configurations are ordered by
view (theta_v, phi_v) and then light (theta_l, phi_l); when every view has the
same light list this is a product sampling in Bonn order (``v * n_lights + l``),
otherwise an explicit one.

Images: sRGB 8-bit JPEG (also PNG), decoded with pillow and linearised with the
exact sRGB EOTF; Radiance ``.hdr`` (RGBE, flat or new-style RLE scanlines),
decoded here because pillow cannot read it. Other members (directories, text,
thumbnails without angles, ``__MACOSX``) are ignored.

``cosine_included`` is True: UBO2003/ATRIUM images are raw rectified
photographs, i.e. reflected radiance under a directional light, which already
carries the foreshortening factor cos(theta_l). Pass ``cosine_included=False``
for an archive known to hold cosine-divided values.

Safety: each member is read with a byte bound (the first image's bound is
``MAX_FIRST_MEMBER_BYTES``; later ones are bounded relative to the image
dimensions), whatever its zip header claims, and image headers are checked for
the expected dimensions before pixels are decoded (zip/decompression bombs).
Duplicate angle tuples are an error.
"""

from __future__ import annotations

import io
import os
import pathlib
import re
import zipfile

import numpy as np

from ..core.dataset import DatasetInfo
from ..core.errors import BTFFormatError
from ..core.sampling import wrap_phi
from .images import DEFAULT_CACHE_IMAGES, LazyImageDataset, _pil, check_finite, read_ldr_bytes, sampling_from_degrees

ANGLE_RE = re.compile(r"tl(\d+)\s*pl(\d+)\s*tv(\d+)\s*pv(\d+)", re.IGNORECASE)
LDR_SUFFIXES = (".jpg", ".jpeg", ".png")
HDR_SUFFIXES = (".hdr", ".rgbe", ".pic")
MAX_FIRST_MEMBER_BYTES = 256 * 2 ** 20
MAX_PIXELS = 64 * 2 ** 20
# Bound on a member's bytes from the image size: 4 B/pixel (flat RGBE) times 2 plus a header allowance.
BYTES_PER_PIXEL_BOUND = 8
HEADER_ALLOWANCE = 2 ** 20


# -- Radiance RGBE ------------------------------------------------------------------------------------

def hdr_header(path, data: bytes) -> tuple[int, int, int, bool, bool, float]:
    """Parse a Radiance header: (height, width, data offset, flip_y, flip_x, exposure)."""
    if not (data.startswith(b"#?RADIANCE") or data.startswith(b"#?RGBE") or data.startswith(b"#?")):
        raise BTFFormatError(path, "not a Radiance .hdr file (missing '#?' signature)")
    pos = 0
    exposure = 1.0
    fmt = None
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise BTFFormatError(path, "truncated Radiance header")
        line = data[pos:end].strip()
        pos = end + 1
        if not line:
            break
        if line.startswith(b"FORMAT="):
            fmt = line[7:].decode("ascii", "replace").strip()
        elif line.startswith(b"EXPOSURE="):
            try:
                exposure *= float(line[9:])
            except ValueError:
                raise BTFFormatError(path, f"bad EXPOSURE line {line!r}") from None
        if pos > 65536:
            raise BTFFormatError(path, "Radiance header longer than 64 KiB")
    if fmt not in (None, "32-bit_rle_rgbe"):
        raise BTFFormatError(path, f"unsupported Radiance pixel format {fmt!r} (only 32-bit_rle_rgbe)")
    end = data.find(b"\n", pos)
    if end < 0:
        raise BTFFormatError(path, "truncated Radiance header (no resolution line)")
    res = data[pos:end].decode("ascii", "replace").split()
    pos = end + 1
    if len(res) != 4 or res[0] not in ("-Y", "+Y") or res[2] not in ("+X", "-X"):
        raise BTFFormatError(path, f"unsupported Radiance resolution line {' '.join(res)!r} "
                                   "(expected '-Y H +X W' or a flipped variant)")
    try:
        h, w = int(res[1]), int(res[3])
    except ValueError:
        raise BTFFormatError(path, f"bad Radiance resolution line {' '.join(res)!r}") from None
    if h < 1 or w < 1:
        raise BTFFormatError(path, f"bad Radiance image size {w} x {h}")
    if not (exposure > 0 and np.isfinite(exposure)):
        raise BTFFormatError(path, f"bad Radiance EXPOSURE product {exposure}")
    return h, w, pos, res[0] == "+Y", res[2] == "-X", exposure


def read_hdr_bytes(path, data: bytes) -> np.ndarray:
    """Decode a Radiance RGBE image to linear float32 (H, W, 3), row 0 = top.

    Supports flat and new-style run-length-encoded scanlines (old-style RLE is
    not supported). Value = (mantissa + 0.5) * 2**(exponent - 136), as Radiance's
    ``colr_color``; exponent 0 is black. Values are divided by the EXPOSURE
    product of the header (the Radiance convention).
    """
    h, w, pos, flip_y, flip_x, exposure = hdr_header(path, data)
    n = len(data)
    out = np.empty((h, w, 4), dtype=np.uint8)
    buf = memoryview(data)
    for y in range(h):
        if pos + 4 > n:
            raise BTFFormatError(path, f"truncated Radiance data at scanline {y} of {h}")
        b0, b1, b2, b3 = data[pos:pos + 4]
        if 8 <= w < 32768 and b0 == 2 and b1 == 2 and not (b2 & 0x80):
            if (b2 << 8 | b3) != w:
                raise BTFFormatError(path, f"corrupt RLE scanline {y}: length {(b2 << 8) | b3} != width {w}")
            pos += 4
            for ch in range(4):
                row = out[y, :, ch]
                x = 0
                while x < w:
                    if pos >= n:
                        raise BTFFormatError(path, f"truncated Radiance RLE data at scanline {y}")
                    count = data[pos]
                    pos += 1
                    if count > 128:
                        count -= 128
                        if x + count > w:
                            raise BTFFormatError(path, f"corrupt RLE run in scanline {y}")
                        if pos >= n:
                            raise BTFFormatError(path, f"truncated Radiance RLE data at scanline {y}")
                        row[x:x + count] = data[pos]
                        pos += 1
                    else:
                        if count == 0 or x + count > w:
                            raise BTFFormatError(path, f"corrupt RLE literal in scanline {y}")
                        if pos + count > n:
                            raise BTFFormatError(path, f"truncated Radiance RLE data at scanline {y}")
                        row[x:x + count] = np.frombuffer(buf[pos:pos + count], dtype=np.uint8)
                        pos += count
                    x += count
        else:
            if pos + 4 * w > n:
                raise BTFFormatError(path, f"truncated Radiance data at scanline {y} of {h}")
            out[y] = np.frombuffer(buf[pos:pos + 4 * w], dtype=np.uint8).reshape(w, 4)
            pos += 4 * w
    e = out[:, :, 3].astype(np.int32)
    scale = np.where(e == 0, 0.0, np.ldexp(1.0, e - 136)) / exposure
    rgb = (out[:, :, :3].astype(np.float64) + 0.5) * scale[:, :, None]
    if flip_y:
        rgb = rgb[::-1]
    if flip_x:
        rgb = rgb[:, ::-1]
    return np.ascontiguousarray(rgb, dtype=np.float32)


# -- the dataset --------------------------------------------------------------------------------------

class ZipArchiveDataset(LazyImageDataset):
    """A lazy UBO2003/ATRIUM zip archive: members decoded on demand (LRU cache)."""

    def __init__(self, path: pathlib.Path, members: list[zipfile.ZipInfo], sampling, info: DatasetInfo,
                 height: int, width: int, cache_images: int = DEFAULT_CACHE_IMAGES):
        super().__init__(sampling, info, height, width, cache_images)
        self.path = path
        self.members = members
        self._zf: zipfile.ZipFile | None = None

    @property
    def member_bound(self) -> int:
        return self.height * self.width * BYTES_PER_PIXEL_BOUND + HEADER_ALLOWANCE

    def _zip(self) -> zipfile.ZipFile:
        if self._zf is None:
            self._zf = _open_zip(self.path)
        return self._zf

    def close(self) -> None:
        if self._zf is not None:
            self._zf.close()
            self._zf = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_zf"] = None
        state["_cache"] = type(self._cache)()
        return state

    def _image_name(self, config):
        return f"{self.path}!{self.members[config].filename}"

    def _read_image(self, config):
        return decode_member(self.path, self._zip(), self.members[config], self.member_bound,
                             expect=(self.height, self.width))


def _open_zip(path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except FileNotFoundError:
        raise BTFFormatError(path, "no such archive") from None
    except (zipfile.BadZipFile, OSError, ValueError, NotImplementedError, EOFError) as exc:
        raise BTFFormatError(path, f"not a readable zip archive: {exc}") from None


def _read_member(path, zf: zipfile.ZipFile, info: zipfile.ZipInfo, bound: int) -> bytes:
    name = f"{path}!{info.filename}"
    if info.file_size > bound:
        raise BTFFormatError(name, f"member claims {info.file_size} bytes, more than the {bound} bytes an image "
                                   "of this size can need (corrupt archive or zip bomb)")
    archive_size = os.path.getsize(path) if os.path.isfile(path) else None
    if archive_size is not None and info.compress_size > archive_size:
        raise BTFFormatError(name, f"member claims {info.compress_size} compressed bytes in a {archive_size}-byte "
                                   "archive (corrupt archive)")
    try:
        with zf.open(info) as f:
            # small reads: one read(bound) would make the file layer allocate the whole bound up front
            parts, total = [], 0
            while total <= bound:
                chunk = f.read(min(1 << 20, bound + 1 - total))
                if not chunk:
                    break
                parts.append(chunk)
                total += len(chunk)
            data = b"".join(parts)
    except (zipfile.BadZipFile, OSError, EOFError, RuntimeError, NotImplementedError, zipfile.LargeZipFile) as exc:
        raise BTFFormatError(name, f"cannot extract: {exc}") from None
    except Exception as exc:  # zlib.error, bz2/lzma errors
        raise BTFFormatError(name, f"cannot extract (corrupt data): {exc}") from None
    if len(data) > bound:
        raise BTFFormatError(name, f"member decompresses to more than {bound} bytes (corrupt archive or zip bomb)")
    return data


def _image_dims(name, data: bytes, suffix: str) -> tuple[int, int]:
    if suffix in HDR_SUFFIXES:
        h, w = hdr_header(name, data)[:2]
        return h, w
    Image = _pil(name)
    try:
        with Image.open(io.BytesIO(data)) as im:
            return im.size[1], im.size[0]
    except Exception as exc:
        raise BTFFormatError(name, f"cannot read image header: {exc}") from None


def decode_member(path, zf: zipfile.ZipFile, info: zipfile.ZipInfo, bound: int,
                  expect: tuple[int, int] | None = None) -> np.ndarray:
    """Read, size-check and decode one image member to linear float32 (H, W, 3)."""
    name = f"{path}!{info.filename}"
    data = _read_member(path, zf, info, bound)
    suffix = pathlib.PurePosixPath(info.filename).suffix.lower()
    h, w = _image_dims(name, data, suffix)
    if h * w > MAX_PIXELS:
        raise BTFFormatError(name, f"image header claims {w} x {h} pixels, beyond the {MAX_PIXELS} pixel limit")
    if expect is not None and (h, w) != expect:
        raise BTFFormatError(name, f"image is {w} x {h} pixels, but the archive's images are "
                                   f"{expect[1]} x {expect[0]}")
    if suffix in HDR_SUFFIXES:
        arr = read_hdr_bytes(name, data)
    else:
        arr = read_ldr_bytes(name, data, "srgb")
    return check_finite(name, arr)


def list_angle_members(path, zf: zipfile.ZipFile) -> list[tuple[tuple[int, int, int, int], zipfile.ZipInfo]]:
    """(angle tuple, member) for every image member whose name carries angles."""
    found = []
    seen: dict[tuple[int, int, int, int], str] = {}
    for info in zf.infolist():
        if not info.filename or info.is_dir():  # an empty name makes is_dir() raise IndexError
            continue
        pp = pathlib.PurePosixPath(info.filename)
        if "__MACOSX" in pp.parts or pp.name.startswith("._"):
            continue
        if pp.suffix.lower() not in LDR_SUFFIXES + HDR_SUFFIXES:
            continue
        m = ANGLE_RE.search(pp.name)
        if m is None:
            continue
        key = tuple(int(g) for g in m.groups())
        if key in seen:
            raise BTFFormatError(path, f"members {seen[key]!r} and {info.filename!r} carry the same angles "
                                       f"tl{key[0]} pl{key[1]} tv{key[2]} pv{key[3]}")
        if not (0 <= key[0] < 90 and 0 <= key[2] < 90):
            raise BTFFormatError(f"{path}!{info.filename}", "theta outside [0, 90) degrees in the member name")
        seen[key] = info.filename
        found.append((key, info))
    return found


def read_zip_archive(path: str | os.PathLike, cache_images: int = DEFAULT_CACHE_IMAGES,
                     cosine_included: bool = True, **_ignored) -> ZipArchiveDataset:
    """Open a UBO2003/ATRIUM zip archive lazily (only the first image is decoded at open time)."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise BTFFormatError(p, "no such archive")
    zf = _open_zip(p)
    try:
        found = list_angle_members(p, zf)
        if not found:
            raise BTFFormatError(p, "no image members with angles in their names (expected names like "
                                    "'... tl000 pl000 tv030 pv030.jpg')")
        # Order: view (theta_v, phi_v) then light (theta_l, phi_l): Bonn order when it is a product.
        found.sort(key=lambda kv: (kv[0][2], kv[0][3], kv[0][0], kv[0][1]))
        kinds = {pathlib.PurePosixPath(i.filename).suffix.lower() in HDR_SUFFIXES for _, i in found}
        first = decode_member(p, zf, found[0][1], MAX_FIRST_MEMBER_BYTES)
    except BaseException:
        zf.close()
        raise
    rows = np.array([k for k, _ in found], dtype=np.float64)
    rows[:, 1] = np.degrees(wrap_phi(np.radians(rows[:, 1])))
    rows[:, 3] = np.degrees(wrap_phi(np.radians(rows[:, 3])))
    sampling = sampling_from_degrees(rows, name="archive")
    height, width = first.shape[:2]
    info = DatasetInfo(cosine_included=bool(cosine_included), texel_size_mm=None,
                       source=f"zip archive {p}",
                       extra={"format": "UBO2003/ATRIUM zip", "n_members": len(found),
                              "hdr": sorted(kinds) == [True], "mixed_ldr_hdr": len(kinds) > 1})
    ds = ZipArchiveDataset(p, [i for _, i in found], sampling, info, height, width, cache_images)
    ds._zf = zf
    first.setflags(write=False)
    ds._cache[0] = first
    return ds
