"""Bonn ``.btf`` headers: a bounds-checked byte cursor, signature, meta block, angular sampling.

Every size field is checked against the bytes that remain in the file *before*
anything is allocated, so a hostile or truncated file fails with a
``BTFFormatError`` naming the file, the field and the offending numbers.
See ``bonn.py`` for the bodies and the public ``read_bonn``.
"""

from __future__ import annotations

import dataclasses
import os
import struct

import numpy as np

from ..core.errors import BTFFormatError

# signature -> (body kind, has rotation block, extended FMF header with version byte)
SIGNATURES: tuple[tuple[bytes, str, bool, bool], ...] = (
    (b"!DFMF08FCR", "DFMF", True, False),
    (b"!FMF12FCER", "FMF", True, True),
    (b"!FMF06FCR", "FMF", True, False),
    (b"!FMF06FC", "FMF", False, False),
    (b"!PVF06FCR", "PVF", True, False),
    (b"!PVF06FC", "PVF", False, False),
    (b"!BDIF06R2!", "BDI", True, False),
)
PVF_LEGACY_MAGIC = 301074
SCALAR_DTYPES = {2: np.dtype("<f2"), 4: np.dtype("<f4"), 8: np.dtype("<f8")}
META_FIXED_BYTES = 264          # size, version, 3 x char[80], ppmm, rgb scale
THETA_TOLERANCE = 1e-6          # float32 rounding of pi/2


class Cursor:
    """Sequential little-endian reads from an open file; never reads or allocates past its end."""

    def __init__(self, f, path: str | os.PathLike, size: int):
        self.f = f
        self.path = path
        self.size = int(size)
        self.pos = 0

    @property
    def remaining(self) -> int:
        return self.size - self.pos

    def fail(self, problem: str) -> BTFFormatError:
        return BTFFormatError(self.path, problem)

    def need(self, nbytes: int, what: str) -> None:
        if nbytes < 0 or nbytes > self.remaining:
            raise self.fail(f"truncated or corrupt: {what} needs {nbytes} bytes at offset {self.pos}, "
                            f"but only {self.remaining} of the file's {self.size} bytes remain")

    def read(self, nbytes: int, what: str) -> bytes:
        self.need(nbytes, what)
        data = self.f.read(nbytes)
        if len(data) != nbytes:  # the file shrank under us
            raise self.fail(f"{what}: short read at offset {self.pos} ({len(data)} of {nbytes} bytes)")
        self.pos += nbytes
        return data

    def skip(self, nbytes: int, what: str) -> None:
        self.need(nbytes, what)
        self.pos += nbytes
        self.f.seek(self.pos)

    def unpack(self, fmt: str, what: str):
        return struct.unpack("<" + fmt, self.read(struct.calcsize("<" + fmt), what))

    def u8(self, what: str) -> int:
        return self.unpack("B", what)[0]

    def u32(self, what: str) -> int:
        return self.unpack("I", what)[0]

    def i32(self, what: str) -> int:
        return self.unpack("i", what)[0]

    def f32(self, what: str) -> float:
        return self.unpack("f", what)[0]

    def array(self, dtype, count: int, what: str) -> np.ndarray:
        dt = np.dtype(dtype)
        return np.frombuffer(self.read(int(count) * dt.itemsize, what), dtype=dt, count=int(count))

    def peek_i32(self) -> int | None:
        if self.remaining < 4:
            return None
        value = struct.unpack("<i", self.f.read(4))[0]
        self.f.seek(self.pos)
        return value

    def string(self, nbytes: int, what: str) -> str:
        raw = self.read(nbytes, what)
        return raw.split(b"\0", 1)[0].decode("utf-8", errors="replace")


def scalar_dtype(cur: Cursor, size: int, what: str) -> np.dtype:
    if size not in SCALAR_DTYPES:
        raise cur.fail(f"{what}: scalar size {size} is not 2, 4 or 8 bytes")
    return SCALAR_DTYPES[size]


@dataclasses.dataclass
class BonnHeader:
    """Everything before the body of a Bonn file."""

    signature: str
    kind: str                       # DFMF, FMF, PVF, BDI
    has_rotations: bool
    extended: bool
    version: int = 0
    setup: str = ""
    sensor: str = ""
    light_source: str = ""
    ppmm: float = 0.0
    rgb_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    cosine_flag: bool = False
    xml: str = ""
    channels: tuple[str, ...] = ("R", "G", "B")
    light_theta: np.ndarray | None = None
    light_phi: np.ndarray | None = None
    view_theta: np.ndarray | None = None
    view_phi: np.ndarray | None = None
    width: int = 0
    height: int = 0
    rotations: np.ndarray | None = None   # (nRot, 3, 3)

    @property
    def n_lights(self) -> int:
        return int(self.light_theta.size)

    @property
    def n_views(self) -> int:
        return int(self.view_theta.size)

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    def extra(self) -> dict:
        """JSON-friendly metadata for ``DatasetInfo.extra``."""
        return {"signature": self.signature, "format": self.kind, "meta_version": self.version,
                "measurement_setup": self.setup, "image_sensor": self.sensor, "light_source": self.light_source,
                "ppmm": self.ppmm, "rgb_scale": list(self.rgb_scale), "cosine_flag": self.cosine_flag,
                "xml": self.xml, "channels": list(self.channels), "n_lights": self.n_lights,
                "n_views": self.n_views, "file_width": self.width, "file_height": self.height,
                "n_rotations": 0 if self.rotations is None else int(self.rotations.shape[0])}


def read_signature(cur: Cursor) -> BonnHeader:
    if cur.size == 0:
        raise cur.fail("file is empty (0 bytes)")
    head = cur.f.read(32)
    cur.f.seek(0)
    matches = [entry for entry in SIGNATURES if head.startswith(entry[0])]
    if len(matches) > 1:
        # '!FMF06FC' + a meta size whose low byte is 'R' (e.g. 338) also starts with '!FMF06FCR':
        # keep the reading whose meta block looks sane (size >= 264, version < 256).
        sane = [m for m in matches if _plausible_meta(head, len(m[0]), m[1])]
        matches = sane or matches
    if matches:
        sig, kind, rot, ext = matches[0]
        cur.skip(len(sig), "signature")
        return BonnHeader(signature=sig.decode("ascii"), kind=kind, has_rotations=rot, extended=ext)
    known = ", ".join(s.decode("ascii") for s, *_ in SIGNATURES)
    raise cur.fail(f"unknown Bonn BTF signature {head[:10]!r} (expected one of {known})")


def _plausible_meta(head: bytes, offset: int, kind: str) -> bool:
    if kind == "PVF" and head[offset:offset + 4] == struct.pack("<i", PVF_LEGACY_MAGIC):
        offset += 4
    if len(head) < offset + 8:
        return False
    size, version = struct.unpack_from("<II", head, offset)
    return size >= META_FIXED_BYTES and version < 256


def read_meta(cur: Cursor, hdr: BonnHeader) -> None:
    """The meta block: size (this field included), version and version-dependent fields."""
    start = cur.pos
    size = cur.u32("meta block size")
    end = start + size
    if size < META_FIXED_BYTES:
        raise cur.fail(f"meta block size {size} at offset {start} is below the minimum {META_FIXED_BYTES}")
    if end > cur.size:
        raise cur.fail(f"meta block size {size} at offset {start} runs past the end of the "
                       f"{cur.size}-byte file")

    def need_in_block(nbytes: int, what: str) -> None:
        if cur.pos + nbytes > end:
            raise cur.fail(f"meta block: {what} needs {nbytes} bytes at offset {cur.pos}, "
                           f"but the block (size {size}) ends at offset {end}")

    hdr.version = cur.u32("meta version")
    hdr.setup = cur.string(80, "measurement setup")
    hdr.sensor = cur.string(80, "image sensor")
    hdr.light_source = cur.string(80, "light source")
    hdr.ppmm = cur.f32("ppmm")
    hdr.rgb_scale = tuple(float(v) for v in cur.unpack("3f", "RGB scale factor"))
    if hdr.version > 1:
        need_in_block(4, "cosine flag")
        hdr.cosine_flag = cur.u32("cosine flag") != 0
    if hdr.version > 2:
        need_in_block(4, "XML length")
        n = cur.u32("XML length")
        need_in_block(n, f"XML description of {n} bytes")
        hdr.xml = cur.string(n, "XML description")
    if hdr.version > 3:
        need_in_block(4, "channel count")
        n_channels = cur.u32("channel count")
        if n_channels * 4 > end - cur.pos:
            raise cur.fail(f"meta block: channel count {n_channels} does not fit in the "
                           f"{end - cur.pos} bytes left of the block")
        names = []
        for i in range(n_channels):
            need_in_block(4, f"length of channel name {i}")
            n = cur.u32(f"length of channel name {i}")
            need_in_block(n, f"channel name {i} of {n} bytes")
            names.append(cur.string(n, f"channel name {i}"))
        hdr.channels = tuple(names)
    if cur.pos != end:
        raise cur.fail(f"meta block (version {hdr.version}) declares {size} bytes but its fields "
                       f"take {cur.pos - start}")


def _check_angles(cur: Cursor, theta: np.ndarray, phi: np.ndarray, what: str) -> None:
    bad = ~(np.isfinite(theta) & np.isfinite(phi))
    if bad.any():
        raise cur.fail(f"{int(bad.sum())} {what} direction(s) have non-finite angles")
    out = (theta < -THETA_TOLERANCE) | (theta > np.pi / 2 + THETA_TOLERANCE)
    if out.any():
        i = int(np.argmax(out))
        raise cur.fail(f"{int(out.sum())} {what} direction(s) have theta outside [0, pi/2], "
                       f"e.g. {what} {i}: theta = {float(theta[i])!r} rad")


def read_sampling(cur: Cursor, hdr: BonnHeader) -> None:
    """``u32 nV``; per view ``f32 theta_v, f32 phi_v, u32 nL, nL x (f32 theta_l, f32 phi_l)``."""
    n_views = cur.u32("view count")
    if n_views < 1:
        raise cur.fail("view count is 0")
    if n_views * 12 > cur.remaining:
        raise cur.fail(f"view count {n_views} needs at least {n_views * 12} bytes, "
                       f"only {cur.remaining} remain at offset {cur.pos}")
    start = cur.pos
    cur.skip(8, "first view direction")
    n_lights = cur.u32("light count of view 0")
    cur.f.seek(start)
    cur.pos = start
    if n_lights < 1:
        raise cur.fail("light count of view 0 is 0")
    per_view = 12 + 8 * n_lights
    if n_views * per_view > cur.remaining:
        raise cur.fail(f"angular sampling of {n_views} views x {n_lights} lights needs "
                       f"{n_views * per_view} bytes at offset {cur.pos}, only {cur.remaining} remain")
    rec = np.dtype([("theta", "<f4"), ("phi", "<f4"), ("n_lights", "<u4"), ("lights", "<f4", (n_lights, 2))])
    views = np.frombuffer(cur.read(n_views * per_view, "angular sampling"), dtype=rec, count=n_views)
    counts = views["n_lights"]
    if (counts != n_lights).any():
        v = int(np.argmax(counts != n_lights))
        raise cur.fail(f"view {v} has {int(counts[v])} lights, view 0 has {n_lights}: the light list must "
                       f"be the same for every view")
    lights = views["lights"]
    differ = (lights.view(np.uint32) != lights[0:1].view(np.uint32)).reshape(n_views, -1).any(axis=1)
    if differ.any():
        v = int(np.argmax(differ))
        raise cur.fail(f"the light list of view {v} differs from that of view 0 ({int(differ.sum())} views "
                       f"differ): a product sampling needs the same lights for every view")
    hdr.view_theta = views["theta"].astype(np.float64)
    hdr.view_phi = views["phi"].astype(np.float64)
    hdr.light_theta = lights[0, :, 0].astype(np.float64)
    hdr.light_phi = lights[0, :, 1].astype(np.float64)
    _check_angles(cur, hdr.view_theta, hdr.view_phi, "view")
    _check_angles(cur, hdr.light_theta, hdr.light_phi, "light")
    hdr.view_theta = np.clip(hdr.view_theta, 0.0, np.pi / 2)
    hdr.light_theta = np.clip(hdr.light_theta, 0.0, np.pi / 2)


def read_size(cur: Cursor, hdr: BonnHeader) -> None:
    hdr.width = cur.u32("texture width")
    hdr.height = cur.u32("texture height")
    if hdr.width < 1 or hdr.height < 1:
        raise cur.fail(f"texture size {hdr.width} x {hdr.height} is empty")


def read_rotations(cur: Cursor, hdr: BonnHeader) -> None:
    n_rot = cur.u32("rotation count")
    if n_rot * 36 > cur.remaining:
        raise cur.fail(f"rotation count {n_rot} needs {n_rot * 36} bytes at offset {cur.pos}, "
                       f"only {cur.remaining} remain")
    hdr.rotations = cur.array("<f4", n_rot * 9, "rotation matrices").reshape(n_rot, 3, 3).astype(np.float32)


def read_header(cur: Cursor) -> BonnHeader:
    """Signature, meta block, angular sampling, width/height (rotations are left to the body reader)."""
    hdr = read_signature(cur)
    if hdr.kind == "PVF" and cur.peek_i32() == PVF_LEGACY_MAGIC:
        cur.skip(4, "legacy PVF marker")
    read_meta(cur, hdr)
    read_sampling(cur, hdr)
    read_size(cur, hdr)
    return hdr


# -- writing ------------------------------------------------------------------------------------
def _fixed(text: str, n: int) -> bytes:
    return text.encode("utf-8")[: n - 1].ljust(n, b"\0")


def pack_meta(setup: str = "", sensor: str = "", light_source: str = "", ppmm: float = 0.0,
              rgb_scale=(1.0, 1.0, 1.0), cosine_flag: bool = False, xml: str = "",
              channels=("R", "G", "B"), version: int = 4) -> bytes:
    """A meta block of ``version`` (1..4), size field included."""
    body = struct.pack("<I", version) + _fixed(setup, 80) + _fixed(sensor, 80) + _fixed(light_source, 80)
    body += struct.pack("<f3f", ppmm, *rgb_scale)
    if version > 1:
        body += struct.pack("<I", 1 if cosine_flag else 0)
    if version > 2:
        raw = xml.encode("utf-8")
        body += struct.pack("<I", len(raw)) + raw
    if version > 3:
        body += struct.pack("<I", len(channels))
        for name in channels:
            raw = name.encode("utf-8")
            body += struct.pack("<I", len(raw)) + raw
    return struct.pack("<I", len(body) + 4) + body


def pack_sampling(light_theta, light_phi, view_theta, view_phi) -> bytes:
    lights = np.stack([np.asarray(light_theta, "<f4"), np.asarray(light_phi, "<f4")], axis=1).tobytes()
    out = [struct.pack("<I", len(view_theta))]
    for tv, pv in zip(view_theta, view_phi):
        out.append(struct.pack("<ffI", tv, pv, len(light_theta)) + lights)
    return b"".join(out)
