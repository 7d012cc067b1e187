from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest

from trainer.core.errors import BTFFormatError
from trainer.formats import archive, open_btf
from trainer.formats.archive import read_zip_archive
from trainer.formats.images import srgb_to_linear

LIGHTS = [(0, 0), (15, 90), (45, 300)]
VIEWS = [(30, 30), (60, 180)]
H, W = 4, 5


def _colour(l, v):
    return (40 + 60 * l, 50 + 100 * v, 120)


def _jpeg(colour, size=(W, H)):
    from PIL import Image
    buf = io.BytesIO()
    Image.new("RGB", size, colour).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def _name(l, v, ext="jpg", idx=0):
    (tl, pl), (tv, pv) = LIGHTS[l], VIEWS[v]
    return f"UBO2003/MANYFILES/tv{tv:03}_pv{pv:03}/{idx:05} tl{tl:03} pl{pl:03} tv{tv:03} pv{pv:03}.{ext}"


def _make_zip(path, members):
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members:
            zf.writestr(name, data)
    return path


def _jpeg_archive(tmp_path, skip=()):
    members = [("UBO2003/readme.txt", b"hello"), ("UBO2003/preview.jpg", _jpeg((1, 2, 3)))]
    pairs = [(l, v) for l in range(3) for v in range(2) if (l, v) not in skip]
    for k, (l, v) in enumerate(reversed(pairs)):      # listing order differs from Bonn order
        members.append((_name(l, v, idx=k), _jpeg(_colour(l, v))))
    members.append(("UBO2003/MANYFILES/", b""))
    return _make_zip(tmp_path / "ubo.zip", members)


def test_jpeg_archive_product(tmp_path):
    ds = read_zip_archive(_jpeg_archive(tmp_path))
    assert ds.shape == (H, W, 6, 3)
    s = ds.sampling
    assert s.is_product and s.n_lights == 3 and s.n_views == 2
    lt, lp = s.light_list()
    np.testing.assert_allclose(np.degrees(lt), [0, 15, 45])
    np.testing.assert_allclose(np.degrees(lp), [0, 90, -60])
    vt, vp = s.view_list()
    np.testing.assert_allclose(np.degrees(vt), [30, 60])
    np.testing.assert_allclose(np.degrees(vp), [30, 180])
    assert ds.cosine_included is True
    arr = ds.to_array()
    for v in range(2):
        for l in range(3):
            want = srgb_to_linear(np.array(_colour(l, v)) / 255.0)
            np.testing.assert_allclose(arr[:, :, v * 3 + l], np.broadcast_to(want, (H, W, 3)), atol=0.01)
    vals = ds.values([0, 19, 7], [5, 0, 3])
    np.testing.assert_allclose(vals[0], srgb_to_linear(np.array(_colour(2, 1)) / 255.0), atol=0.01)
    assert open_btf(tmp_path / "ubo.zip").n_configs == 6
    ds.close()


def test_missing_config_gives_explicit(tmp_path):
    ds = read_zip_archive(_jpeg_archive(tmp_path, skip=[(1, 1)]))
    assert ds.n_configs == 5 and not ds.sampling.is_product
    deg = ds.sampling.degrees()
    # sorted by view then light
    np.testing.assert_allclose(deg[:, 2], [30, 30, 30, 60, 60])
    np.testing.assert_allclose(deg[3:, 0], [0, 45])


def _rgbe_pixels(rng, h, w):
    px = rng.integers(0, 256, size=(h, w, 4)).astype(np.uint8)
    px[..., 3] = rng.integers(120, 140, size=(h, w))
    px[0, 0, 3] = 0                                        # black
    px[1, :6, :] = px[1, 0, :]                             # a run, for RLE
    value = (px[..., :3] + 0.5) * np.ldexp(1.0, px[..., 3:4].astype(int) - 136)
    value[px[..., 3] == 0] = 0
    return px, value


def _rle_channel(row: bytes) -> bytes:
    out, i, n = bytearray(), 0, len(row)
    while i < n:
        j = i
        while j < n and j - i < 127 and row[j] == row[i]:
            j += 1
        if j - i >= 3:
            out += bytes([128 + j - i, row[i]])
            i = j
            continue
        j = i
        while j < n and j - i < 128 and not (j + 2 < n and row[j] == row[j + 1] == row[j + 2]):
            j += 1
        j = max(j, i + 1)
        out += bytes([j - i]) + row[i:j]
        i = j
    return bytes(out)


def _hdr(px, rle, exposure=None, orient="-Y {h} +X {w}"):
    h, w = px.shape[:2]
    head = b"#?RADIANCE\n# test\nFORMAT=32-bit_rle_rgbe\n"
    if exposure:
        head += f"EXPOSURE={exposure}\n".encode()
    head += b"\n" + orient.format(h=h, w=w).encode() + b"\n"
    body = bytearray()
    for y in range(h):
        if rle:
            body += bytes([2, 2, w >> 8, w & 255])
            for c in range(4):
                body += _rle_channel(px[y, :, c].tobytes())
        else:
            body += px[y].tobytes()
    return head + bytes(body)


def test_hdr_decoder(rng):
    px, value = _rgbe_pixels(rng, 5, 12)
    flat = archive.read_hdr_bytes("x.hdr", _hdr(px, rle=False))
    rle = archive.read_hdr_bytes("x.hdr", _hdr(px, rle=True))
    np.testing.assert_allclose(flat, value, rtol=1e-6)
    np.testing.assert_array_equal(flat, rle)
    assert flat[0, 0].tolist() == [0, 0, 0]
    exp2 = archive.read_hdr_bytes("x.hdr", _hdr(px, rle=True, exposure=2.0))
    np.testing.assert_allclose(exp2, value / 2, rtol=1e-6)
    up = archive.read_hdr_bytes("x.hdr", _hdr(px, rle=False, orient="+Y {h} +X {w}"))
    np.testing.assert_array_equal(up, flat[::-1])
    # narrow images (< 8 pixels) are always flat
    px3, v3 = _rgbe_pixels(rng, 2, 6)
    np.testing.assert_allclose(archive.read_hdr_bytes("n.hdr", _hdr(px3, rle=False)), v3, rtol=1e-6)
    with pytest.raises(BTFFormatError, match="truncated"):
        archive.read_hdr_bytes("t.hdr", _hdr(px, rle=True)[:-10])
    with pytest.raises(BTFFormatError, match="t.hdr.*Radiance"):
        archive.read_hdr_bytes("t.hdr", b"P6 not radiance")
    with pytest.raises(BTFFormatError, match="resolution"):
        archive.read_hdr_bytes("t.hdr", _hdr(px, rle=False, orient="+X {w} -Y {h}"))


def test_hdr_archive(tmp_path, rng):
    members, values = [], {}
    for v in range(2):
        for l in range(3):
            px, val = _rgbe_pixels(rng, H, 9)
            members.append((_name(l, v, "hdr"), _hdr(px, rle=(l + v) % 2 == 0)))
            values[v * 3 + l] = val
    ds = read_zip_archive(_make_zip(tmp_path / "atrium.zip", members))
    assert ds.shape == (H, 9, 6, 3) and ds.sampling.is_product
    arr = ds.to_array()
    for c, val in values.items():
        np.testing.assert_allclose(arr[:, :, c], val, rtol=1e-6)
    assert ds.info.extra["hdr"] is True


def test_no_images(tmp_path):
    p = _make_zip(tmp_path / "empty.zip", [("readme.txt", b"x"), ("a.jpg", _jpeg((0, 0, 0)))])
    with pytest.raises(BTFFormatError, match="empty.zip.*no image members"):
        read_zip_archive(p)


def test_not_a_zip_and_missing(tmp_path):
    p = tmp_path / "bad.zip"
    p.write_bytes(b"PK\x03\x04 garbage")
    with pytest.raises(BTFFormatError, match="bad.zip"):
        read_zip_archive(p)
    with pytest.raises(BTFFormatError, match="nope.zip"):
        read_zip_archive(tmp_path / "nope.zip")


def test_duplicate_angles(tmp_path):
    p = _make_zip(tmp_path / "dup.zip", [(_name(0, 0), _jpeg((1, 1, 1))),
                                         ("other/" + _name(0, 0).rsplit("/", 1)[1], _jpeg((2, 2, 2)))])
    with pytest.raises(BTFFormatError, match="dup.zip.*same angles"):
        read_zip_archive(p)


def test_zip_bomb_member(tmp_path):
    bomb = b"\xff\xd8" + bytes(3 * 2 ** 20)                # 3 MiB that compress to a few KiB
    p = _make_zip(tmp_path / "bomb.zip", [(_name(0, 0), _jpeg((9, 9, 9))), (_name(1, 0), bomb)])
    assert p.stat().st_size < 100_000
    ds = read_zip_archive(p)
    ds.configuration(0)
    with pytest.raises(BTFFormatError, match="zip bomb") as ei:
        ds.configuration(1)
    assert "tl015" in str(ei.value)


def test_differently_sized_member(tmp_path):
    p = _make_zip(tmp_path / "size.zip", [(_name(0, 0), _jpeg((9, 9, 9))),
                                          (_name(1, 0), _jpeg((9, 9, 9), size=(7, 7)))])
    ds = read_zip_archive(p)
    with pytest.raises(BTFFormatError, match=r"size.zip!.*tl015.*7 x 7"):
        ds.configuration(1)


def test_corrupt_member(tmp_path):
    p = _make_zip(tmp_path / "c.zip", [(_name(0, 0), _jpeg((9, 9, 9))), (_name(1, 0), b"\xff\xd8garbage")])
    ds = read_zip_archive(p)
    with pytest.raises(BTFFormatError, match=r"c.zip!.*tl015"):
        ds.configuration(1)


def test_theta_out_of_range(tmp_path):
    p = _make_zip(tmp_path / "t.zip", [("x tl095 pl000 tv000 pv000.jpg", _jpeg((9, 9, 9)))])
    with pytest.raises(BTFFormatError, match=r"theta outside"):
        read_zip_archive(p)
