"""Hostile and broken Bonn .btf files: every problem is a BTFFormatError naming the file, fast, small."""

from __future__ import annotations

import struct
import time
import tracemalloc

import numpy as np
import pytest

from trainer.core.dataset import DenseDataset
from trainer.core.errors import BTFFormatError
from trainer.core.sampling import AngularSampling
from trainer.formats.bonn import read_bonn, write_bdi, write_dfmf

U32_MAX = 0xFFFFFFFF


def _dataset(h=3, w=4, nl=3, nv=2, seed=0):
    rng = np.random.default_rng(seed)
    s = AngularSampling.product(rng.uniform(0, 1.2, nl), rng.uniform(-3, 3, nl),
                                rng.uniform(0, 1.2, nv), rng.uniform(-3, 3, nv))
    return DenseDataset(rng.uniform(0.1, 1, (h, w, nl * nv, 3)).astype(np.float32), s)


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("valid")
    ds = _dataset()
    return {"dfmf": write_dfmf(ds, d / "valid_dfmf.btf", ncomp=3).read_bytes(),
            "dfmf11": write_dfmf(ds, d / "valid_dfmf11.btf", ncomp=2, color_model=11, scalar_size=2).read_bytes(),
            "bdi": write_bdi(ds, d / "valid_bdi.btf", lines_per_chunk=2).read_bytes()}


class Layout:
    """Offsets of the fields of a file written by write_dfmf / write_bdi (meta version 4, no XML)."""

    def __init__(self, data: bytes):
        self.meta = 10
        self.meta_size = struct.unpack_from("<I", data, 10)[0]
        self.channel_count = self.meta + 272
        self.channel_name0 = self.meta + 276
        self.n_views = self.meta + self.meta_size
        self.n_lights0 = self.n_views + 12
        nv, = struct.unpack_from("<I", data, self.n_views)
        nl, = struct.unpack_from("<I", data, self.n_lights0)
        self.nl, self.nv = nl, nv
        self.view1 = self.n_views + 4 + (12 + 8 * nl)
        self.width = self.n_views + 4 + nv * (12 + 8 * nl)
        self.height = self.width + 4
        self.w, self.h = struct.unpack_from("<II", data, self.width)
        # DFMF
        self.n_rot = self.height + 4
        self.model = self.n_rot + 8
        self.channel0 = self.n_rot + 4 + 4 + 4 + 12 + 36
        self.ncomp0 = self.channel0 + 1
        self.rows0 = self.channel0 + 5
        self.cols0 = self.channel0 + 9
        self.factors0 = self.channel0 + 13
        # BDI
        self.lines = self.height + 4
        self.compression = self.lines + 4
        self.bdi_rot = self.compression + 1 + self.w * self.h
        self.chunk0 = self.bdi_rot + 4


def patch(data: bytes, offset: int, fmt: str, *values) -> bytes:
    out = bytearray(data)
    struct.pack_into("<" + fmt, out, offset, *values)
    return bytes(out)


def expect_error(tmp_path, data: bytes, match: str | None = None, name: str = "bad_file.btf") -> BTFFormatError:
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(BTFFormatError) as info:
        read_bonn(path)
    assert name in str(info.value), str(info.value)
    if match is not None:
        assert match in str(info.value), str(info.value)
    return info.value


def test_valid_files_read(tmp_path, valid_files):
    for key, data in valid_files.items():
        p = tmp_path / f"{key}.btf"
        p.write_bytes(data)
        assert read_bonn(p).shape == (3, 4, 6, 3)


def test_empty_and_wrong_signature(tmp_path):
    expect_error(tmp_path, b"", "empty")
    expect_error(tmp_path, b"!DFMF07FCR" + b"\0" * 400, "signature")
    expect_error(tmp_path, b"GIF89a", "signature")
    expect_error(tmp_path, b"!DFMF08FCR", "meta block size")


def test_missing_file(tmp_path):
    with pytest.raises(BTFFormatError, match="nothere.btf"):
        read_bonn(tmp_path / "nothere.btf")


@pytest.mark.parametrize("key", ["dfmf", "dfmf11", "bdi"])
def test_truncated_everywhere(tmp_path, valid_files, key):
    data = valid_files[key]
    step = max(1, len(data) // 400)
    path = tmp_path / f"trunc_{key}.btf"
    t0 = time.perf_counter()
    for n in range(0, len(data), step):
        path.write_bytes(data[:n])
        with pytest.raises(BTFFormatError) as info:
            read_bonn(path)
        assert path.name in str(info.value)
    assert time.perf_counter() - t0 < 10


def test_trailing_bytes(tmp_path, valid_files):
    expect_error(tmp_path, valid_files["dfmf"] + b"\0", "1 trailing bytes")
    expect_error(tmp_path, valid_files["bdi"] + b"\0\0", "2 trailing bytes")


HUGE_FIELDS = ["meta_size", "channel_count", "channel_name0", "n_views", "n_lights0", "width", "height",
               "n_rot", "ncomp0", "rows0", "cols0"]


@pytest.mark.parametrize("field", HUGE_FIELDS)
@pytest.mark.parametrize("value", [U32_MAX, 0x7FFFFFFF, 1 << 20])
def test_huge_size_fields_dfmf(tmp_path, valid_files, field, value):
    data = valid_files["dfmf"]
    lay = Layout(data)
    offset = lay.meta if field == "meta_size" else getattr(lay, field)
    bad = patch(data, offset, "I", value)
    tracemalloc.start()
    try:
        t0 = time.perf_counter()
        err = expect_error(tmp_path, bad)
        elapsed = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 50 << 20, (field, peak)
    assert elapsed < 2, (field, elapsed)
    assert str(value) in str(err) or field in ("height",), str(err)


@pytest.mark.parametrize("field", ["lines", "chunk0", "width", "height"])
def test_huge_size_fields_bdi(tmp_path, valid_files, field):
    data = valid_files["bdi"]
    bad = patch(data, getattr(Layout(data), field), "I", U32_MAX)
    tracemalloc.start()
    try:
        expect_error(tmp_path, bad)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 50 << 20


def test_inconsistent_rows_and_cols(tmp_path, valid_files):
    data = valid_files["dfmf"]
    lay = Layout(data)
    n_cfg, n_tex = lay.nl * lay.nv, lay.w * lay.h
    expect_error(tmp_path, patch(data, lay.rows0, "I", n_cfg + 1), f"{n_cfg + 1} rows, expected")
    expect_error(tmp_path, patch(data, lay.cols0, "I", n_tex - 1), f"{n_tex - 1} columns, expected")
    # a width that no longer matches the factors
    expect_error(tmp_path, patch(data, lay.width, "I", lay.w + 1), "columns, expected width x height")


def test_shortfall_in_last_channel(tmp_path, valid_files):
    expect_error(tmp_path, valid_files["dfmf"][:-4], "remain")


def test_nan_and_inf_in_factors(tmp_path, valid_files):
    data = valid_files["dfmf"]
    lay = Layout(data)
    ncomp = struct.unpack_from("<I", data, lay.ncomp0)[0]
    u0 = lay.factors0 + 4 * ncomp                      # after the singular values
    bad = patch(data, u0, "ff", float("nan"), float("inf"))
    expect_error(tmp_path, bad, "2 non-finite value(s)")
    # fp16 factors too
    data16 = valid_files["dfmf11"]
    lay16 = Layout(data16)
    ncomp16 = struct.unpack_from("<I", data16, lay16.ncomp0)[0]
    bad16 = bytearray(data16)
    bad16[lay16.factors0 + 2 * ncomp16: lay16.factors0 + 2 * ncomp16 + 2] = np.float16(np.nan).tobytes()
    expect_error(tmp_path, bytes(bad16), "1 non-finite")


def test_light_lists_differ_between_views(tmp_path, valid_files):
    data = valid_files["dfmf"]
    lay = Layout(data)
    theta_l0_view1 = lay.view1 + 12
    expect_error(tmp_path, patch(data, theta_l0_view1, "f", 0.7), "light list of view 1 differs")
    expect_error(tmp_path, patch(data, lay.view1 + 8, "I", lay.nl - 1), "view 1 has 2 lights")


def test_angles_out_of_range(tmp_path, valid_files):
    data = valid_files["dfmf"]
    lay = Layout(data)
    expect_error(tmp_path, patch(data, lay.n_views + 4, "f", 2.0), "theta outside [0, pi/2]")
    expect_error(tmp_path, patch(data, lay.n_views + 8, "f", float("nan")), "non-finite angles")
    # the same light in every view, out of range
    bad = data
    for v in range(lay.nv):
        bad = patch(bad, lay.n_views + 4 + v * (12 + 8 * lay.nl) + 12, "f", -0.5)
    expect_error(tmp_path, bad, "light direction(s) have theta outside")


# (file, Layout field, bytes past it, struct format, value written there, what the error says)
BAD_CODES = [("dfmf", "model", 0, "i", 7, "unknown DFMF colour model 7"),
             ("dfmf", "channel0", 0, "B", 3, "scalar size 3"),
             ("dfmf", "meta", 4, "I", 1, "meta block (version 1) declares"),
             ("dfmf", "channel_count", 0, "I", 4, "channel"),
             ("bdi", "compression", 0, "B", 5, "unknown BDI compression 5"),
             ("bdi", "chunk0", 0, "I", 10, "BDI chunk 0 holds 10 bytes"),
             ("bdi", "lines", 0, "I", 0, "scan lines per chunk is 0")]
ZERO_SIZES = [("dfmf", "n_views", 0, "I", 0, "view count is 0"),
              ("dfmf", "n_lights0", 0, "I", 0, "light count of view 0 is 0"),
              ("dfmf", "width", 0, "I", 0, "empty")]


@pytest.mark.parametrize("key,field,past,fmt,value,match", BAD_CODES + ZERO_SIZES,
                         ids=[f"{c[0]}-{c[1]}" for c in BAD_CODES + ZERO_SIZES])
def test_bad_codes_and_zero_sizes(tmp_path, valid_files, key, field, past, fmt, value, match):
    data = valid_files[key]
    expect_error(tmp_path, patch(data, getattr(Layout(data), field) + past, fmt, value), match)


def test_random_corruption_never_leaks_other_errors(tmp_path, valid_files):
    """Flip random bytes in the headers: either a valid dataset or a BTFFormatError, never another exception."""
    rng = np.random.default_rng(7)
    data = valid_files["dfmf"]
    header_end = Layout(data).factors0 + 16
    path = tmp_path / "fuzz.btf"
    for _ in range(300):
        bad = bytearray(data)
        for pos in rng.integers(0, header_end, rng.integers(1, 4)):
            bad[pos] = rng.integers(0, 256)
        path.write_bytes(bytes(bad))
        try:
            ds = read_bonn(path)
        except BTFFormatError as exc:
            assert path.name in str(exc)
            continue
        ds.block(0, 0, 1, 1)


# -- the other bodies: FMF12 (height map), PVF, BDI bzip2 / sparse ----------------------------------
def _prefix(signature: bytes, nl=2, nv=2, w=2, h=3, rotations=True) -> bytes:
    from trainer.formats.bonn_header import pack_meta, pack_sampling
    t = np.linspace(0.1, 1.0, max(nl, nv))
    out = signature + pack_meta(version=2) + pack_sampling(t[:nl], -t[:nl], t[:nv], t[:nv]) + struct.pack("<II", w, h)
    return out + (struct.pack("<I", 0) if rotations else b"")


def _fmf12(nl=2, nv=2, w=2, h=3) -> bytes:
    rng = np.random.default_rng(3)
    k, rows, cols = 2, 3 * nl * nv, w * h
    body = struct.pack("<BI", 2, 1) + struct.pack("<II", 2, 2) + np.zeros(4, "<f2").tobytes()
    body += struct.pack("<IBIII", k, 4, k, rows, cols) + np.ones(k, "<f4").tobytes()
    body += rng.uniform(-1, 1, rows * k).astype("<f4").tobytes() + rng.uniform(-1, 1, cols * k).astype("<f4").tobytes()
    return _prefix(b"!FMF12FCER", nl, nv, w, h) + body


def _pvf(nl=2, nv=2, w=2, h=3) -> bytes:
    rng = np.random.default_rng(4)
    body = struct.pack("<II", 1, nv)
    for _ in range(nv):
        body += struct.pack("<BIII", 4, 1, w * h, 3 * nl) + rng.uniform(-1, 1, 1 + 3 * nl + 3 * nl + w * h).astype(
            "<f4").tobytes()
    return _prefix(b"!PVF06FCR", nl, nv, w, h) + body


def _bdi(compression, nl=2, nv=2, w=2, h=3, mask=None, values=None) -> bytes:
    """A BDI body; ``values(n)``: each block's n texel values (default all 0.5)."""
    import bz2
    mask = np.ones((h, w), np.uint8) if mask is None else np.asarray(mask, np.uint8)
    out = _prefix(b"!BDIF06R2!", nl, nv, w, h, rotations=False) + struct.pack("<IB", 2, compression)
    out += mask.tobytes() + struct.pack("<I", 0)
    for y0 in range(0, h, 2):
        m = mask[y0:y0 + 2]
        n = int(m.sum()) if compression == 2 else m.size
        count = n * nl * nv * 3
        data = (np.full(count, 0.5) if values is None else values(count)).astype("<f2").tobytes()
        if compression == 1:
            data = bz2.compress(data)
        out += struct.pack("<I", len(data)) + data
    return out


@pytest.mark.parametrize("kind", ["fmf12", "pvf", "bdi_bz2", "bdi_sparse"])
def test_other_bodies_valid_then_truncated(tmp_path, kind):
    data = {"fmf12": _fmf12, "pvf": _pvf, "bdi_bz2": lambda: _bdi(1),
            "bdi_sparse": lambda: _bdi(2, mask=[[1, 0], [0, 0], [1, 1]])}[kind]()
    path = tmp_path / f"ok_{kind}.btf"
    path.write_bytes(data)
    ds = read_bonn(path)
    assert ds.to_array().shape == (3, 2, 4, 3)
    expect_error(tmp_path, data + b"\0", "trailing bytes")
    for n in range(0, len(data), 3):
        expect_error(tmp_path, data[:n], name=f"trunc_{kind}.btf")


def test_huge_heightmap_and_slot_mismatch(tmp_path):
    data = _fmf12()
    hm = _prefix(b"!FMF12FCER").__len__() + 5
    expect_error(tmp_path, patch(data, hm, "I", U32_MAX), "height map 4294967295 x 2")
    pvf = _pvf()
    slots = len(_prefix(b"!PVF06FCR")) + 4
    expect_error(tmp_path, patch(pvf, slots, "I", 3), "3 view slots but 2 views")


def test_corrupt_bzip2_chunk_fails_on_access(tmp_path):
    data = bytearray(_bdi(1))
    data[-8:-4] = b"\xff\xff\xff\xff"
    path = tmp_path / "badbz.btf"
    path.write_bytes(bytes(data))
    ds = read_bonn(path)                       # chunk sizes are consistent; the stream is checked lazily
    with pytest.raises(BTFFormatError, match="badbz.btf"):
        ds.to_array()


def test_non_rgb_channels_rejected(tmp_path):
    from trainer.formats.bonn_header import pack_meta, pack_sampling
    data = (b"!BDIF06R2!" + pack_meta(channels=("L",)) + pack_sampling([0.0], [0.0], [0.0], [0.0])
            + struct.pack("<II", 1, 1) + struct.pack("<IB", 1, 0) + b"\1" + struct.pack("<I", 0)
            + struct.pack("<I", 2) + b"\0\0")
    expect_error(tmp_path, data, "1 colour channels")
