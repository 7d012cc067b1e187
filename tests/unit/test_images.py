from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest

from trainer.core import exr
from trainer.core.dataset import DatasetInfo, DenseDataset
from trainer.core.errors import BTFFormatError
from trainer.core.sampling import AngularSampling
from trainer.formats import images
from trainer.formats.images import read_image_folder, write_image_folder


def _product_dataset(rng, h=3, w=4, cos=True):
    s = AngularSampling.product(np.radians([0, 30, 60]), np.radians([0, 90, -170]),
                                np.radians([10, 45]), np.radians([180, 20]))
    v = rng.uniform(-0.1, 3.0, size=(h, w, s.n_configs, 3)).astype(np.float32)
    return DenseDataset(v, s, DatasetInfo(cosine_included=cos, texel_size_mm=0.25, source="test"))


def _write_folder(folder, samples, **kw):
    folder.mkdir(exist_ok=True)
    doc = {"format": "btf-images", "version": 1, "color_space": "linear", "cosine_included": False,
           "samples": samples}
    doc.update(kw)
    (folder / "btf.json").write_text(json.dumps(doc))
    return folder


def _exr_folder(tmp_path, n=2, h=2, w=3, value=0.5):
    folder = tmp_path / "f"
    folder.mkdir()
    samples = []
    for i in range(n):
        exr.write_rgba(folder / f"{i}.exr", np.full((h, w, 3), value + i, np.float32))
        samples.append({"file": f"{i}.exr", "theta_l": 10.0 * i, "phi_l": 0.0, "theta_v": 0.0, "phi_v": 0.0})
    return _write_folder(folder, samples), samples


def test_roundtrip_float_product(tmp_path, rng):
    ds = _product_dataset(rng)
    out = write_image_folder(ds, tmp_path / "out")
    assert out == tmp_path / "out" and (out / "btf.json").is_file()
    assert not list(tmp_path.glob("*.tmp-*"))
    back = read_image_folder(out)
    assert back.shape == ds.shape
    assert back.sampling.is_product and back.sampling.n_lights == 3 and back.sampling.n_views == 2
    assert back.sampling == ds.sampling
    assert back.cosine_included is True and back.texel_size_mm == 0.25
    np.testing.assert_array_equal(back.to_array(), ds.array)
    # via btf.json path and via gather
    back2 = read_image_folder(out / "btf.json")
    t, c = np.array([0, 5, 11, 3]), np.array([5, 0, 2, 5])
    np.testing.assert_array_equal(back2.values(t, c), ds.values(t, c))
    doc = json.loads((out / "btf.json").read_text())
    assert doc["cosine_included"] is True and doc["samples"][1]["theta_l"] == pytest.approx(30)


def test_roundtrip_half_and_cosine_false(tmp_path, rng):
    ds = _product_dataset(rng, cos=False)
    back = read_image_folder(write_image_folder(ds, tmp_path / "h", half=True))
    assert back.cosine_included is False
    np.testing.assert_array_equal(back.to_array(), ds.array.astype(np.float16).astype(np.float32))
    big = DenseDataset(np.full((1, 1, 6, 3), 1e6, np.float32), ds.sampling)
    with pytest.raises(BTFFormatError, match="half"):
        write_image_folder(big, tmp_path / "big", half=True)
    assert not (tmp_path / "big").exists()
    assert not list(tmp_path.glob(".big.tmp-*")) and not list(tmp_path.glob(".big.old-*"))


def test_explicit_sampling_and_phi_wrap(tmp_path):
    folder, samples = _exr_folder(tmp_path, n=3)
    for smp in samples:
        smp["phi_v"] = 540.0
    samples[1]["phi_l"] = -180.0
    _write_folder(folder, samples)
    ds = read_image_folder(folder)
    deg = ds.sampling.degrees()
    assert deg[2, 3] == pytest.approx(180.0) and deg[1, 1] == pytest.approx(180.0)
    # single view, 3 lights: a product 3 x 1
    assert ds.sampling.is_product and ds.sampling.n_lights == 3
    samples[2]["theta_v"] = 5.0
    _write_folder(folder, samples)
    assert not read_image_folder(folder).sampling.is_product


def test_detect_product():
    lights = [(0, 0), (30, 90)]
    views = [(10, 0), (20, 45), (20, 90)]
    rows = np.array([(*l, *v) for v in views for l in lights], float)
    assert images.detect_product(rows) == (2, 3)
    assert images.detect_product(rows[:5]) is None
    bad = rows.copy()
    bad[3, 1] = 91
    assert images.detect_product(bad) is None
    bad = rows.copy()
    bad[3, 3] = 1                         # view changes inside a light run
    assert images.detect_product(bad) is None
    swapped = rows[[1, 0, 2, 3, 4, 5]]    # light order differs between views
    assert images.detect_product(swapped) is None


def test_lazy_loading_and_cache(tmp_path, rng, monkeypatch):
    ds = _product_dataset(rng)
    out = write_image_folder(ds, tmp_path / "o")
    calls = []
    real = images.read_image_file
    monkeypatch.setattr(images, "read_image_file", lambda p, cs: calls.append(p.name) or real(p, cs))
    back = read_image_folder(out, cache_images=2)
    assert calls == []                    # nothing decoded at open time
    back.to_array()
    assert len(calls) == 6 and len(set(calls)) == 6
    back.configuration(5)
    assert len(calls) == 6                # cached
    back.configuration(0)
    assert len(calls) == 7                # evicted (cache of 2)


def _encode_png16(a: np.ndarray) -> bytes:
    """Minimal 16-bit PNG encoder using all five filter types in turn."""
    h, w, c = a.shape
    ctype = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    bpp = 2 * c
    raw = bytearray()
    prev = bytes(w * bpp)
    for y in range(h):
        line = a[y].astype(">u2").tobytes()
        kind = y % 5
        f = bytearray(len(line))
        for i in range(len(line)):
            left = line[i - bpp] if i >= bpp else 0
            up = prev[i]
            ul = prev[i - bpp] if i >= bpp else 0
            if kind == 0:
                pred = 0
            elif kind == 1:
                pred = left
            elif kind == 2:
                pred = up
            elif kind == 3:
                pred = (left + up) >> 1
            else:
                p = left + up - ul
                pa, pb, pc = abs(p - left), abs(p - up), abs(p - ul)
                pred = left if pa <= pb and pa <= pc else (up if pb <= pc else ul)
            f[i] = (line[i] - pred) & 0xFF
        raw += bytes([kind]) + f
        prev = line

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, ctype, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(bytes(raw))) + chunk(b"IEND", b""))


def test_png16_reader(rng):
    a = rng.integers(0, 65536, size=(7, 5, 3)).astype(np.uint16)
    np.testing.assert_array_equal(images.read_png16("x.png", _encode_png16(a)), a)
    a4 = rng.integers(0, 65536, size=(6, 3, 4)).astype(np.uint16)
    np.testing.assert_array_equal(images.read_png16("x.png", _encode_png16(a4)), a4)


def test_png_srgb_folder(tmp_path, rng):
    from PIL import Image
    folder = tmp_path / "png"
    folder.mkdir()
    a8 = rng.integers(0, 256, size=(4, 5, 3)).astype(np.uint8)
    Image.fromarray(a8).save(folder / "a.png")
    a16 = rng.integers(0, 65536, size=(4, 5, 3)).astype(np.uint16)
    (folder / "b.png").write_bytes(_encode_png16(a16))
    g16 = rng.integers(0, 65536, size=(4, 5)).astype(np.uint16)
    Image.fromarray(g16).save(folder / "c.png")
    s = [{"file": n, "theta_l": 0, "phi_l": 0, "theta_v": 10 * i, "phi_v": 0}
         for i, n in enumerate(["a.png", "b.png", "c.png"])]
    _write_folder(folder, s, color_space="srgb")
    ds = read_image_folder(folder)

    def eotf(c):
        return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(ds.configuration(0), eotf(a8 / 255.0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(ds.configuration(1), eotf(a16 / 65535.0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(ds.configuration(2), eotf(np.repeat(g16[:, :, None], 3, 2) / 65535.0),
                               rtol=1e-6, atol=1e-7)
    assert ds.configuration(0)[0, 0, 0] == pytest.approx(eotf(a8[0, 0, 0] / 255.0), rel=1e-6)
    # linear colour space: plain scaling
    _write_folder(folder, s, color_space="linear")
    np.testing.assert_allclose(read_image_folder(folder).configuration(0), a8 / 255.0, rtol=1e-6)
    assert images.srgb_to_linear(1.0) == pytest.approx(1.0)
    assert images.srgb_to_linear(0.04045) == pytest.approx(0.04045 / 12.92)


def test_jpeg_solid(tmp_path):
    from PIL import Image
    folder = tmp_path / "jpg"
    folder.mkdir()
    Image.new("RGB", (6, 4), (200, 100, 50)).save(folder / "a.jpg", quality=100)
    _write_folder(folder, [{"file": "a.jpg", "theta_l": 0, "phi_l": 0, "theta_v": 0, "phi_v": 0}],
                  color_space="srgb")
    ds = read_image_folder(folder)
    assert ds.shape == (4, 6, 1, 3)
    np.testing.assert_allclose(ds.configuration(0)[2, 3], images.srgb_to_linear(np.array([200, 100, 50]) / 255),
                               atol=0.01)


def test_missing_image(tmp_path):
    folder, _ = _exr_folder(tmp_path)
    (folder / "1.exr").unlink()
    with pytest.raises(BTFFormatError, match=r"1\.exr.*missing"):
        read_image_folder(folder)


def test_differently_sized_image(tmp_path):
    folder, _ = _exr_folder(tmp_path, n=3)
    exr.write_rgba(folder / "2.exr", np.zeros((3, 3, 3), np.float32))
    with pytest.raises(BTFFormatError, match=r"2\.exr.*3 x 3") as ei:
        read_image_folder(folder)
    assert ei.value.path.endswith("2.exr")
    lazy = read_image_folder(folder, check_sizes=False)
    lazy.configuration(0)
    with pytest.raises(BTFFormatError, match=r"2\.exr"):
        lazy.configuration(2)


def test_nan_image(tmp_path):
    folder, _ = _exr_folder(tmp_path, n=2)
    a = np.ones((2, 3, 3), np.float32)
    a[0, 0, 0] = np.nan
    a[1, 2, 1] = np.inf
    exr.write_rgba(folder / "1.exr", a)
    ds = read_image_folder(folder)          # open succeeds, pixels not read yet
    ds.configuration(0)
    with pytest.raises(BTFFormatError, match=r"1\.exr.*2 non-finite"):
        ds.configuration(1)


def test_corrupt_image_and_json(tmp_path):
    folder, samples = _exr_folder(tmp_path, n=2)
    (folder / "1.exr").write_bytes(b"junk" * 10)
    with pytest.raises(BTFFormatError, match=r"1\.exr"):
        read_image_folder(folder)
    (folder / "btf.json").write_text("{not json")
    with pytest.raises(BTFFormatError, match="btf.json.*invalid JSON"):
        read_image_folder(folder)
    (folder / "btf.json").unlink()
    with pytest.raises(BTFFormatError, match="btf.json"):
        read_image_folder(folder)


GOOD = {"file": "0.exr", "theta_l": 0.0, "phi_l": 0.0, "theta_v": 0.0, "phi_v": 0.0}


@pytest.mark.parametrize("top,sample,msg", [
    ({"format": "btf-image"}, {}, "format"),
    ({"version": 2}, {}, "version"),
    ({"version": "1"}, {}, "version"),
    ({"color_space": "rec709"}, {}, "color_space"),
    ({"cosine_included": "yes"}, {}, "cosine_included"),
    ({"cosine_included": None}, {}, "cosine_included"),
    ({"texel_size_mm": -1}, {}, "texel_size_mm"),
    ({"samples": []}, {}, "samples"),
    ({"samples": "x"}, {}, "samples"),
    ({}, {"file": "../0.exr"}, r"\.\."),
    ({}, {"file": "/tmp/0.exr"}, "relative"),
    ({}, {"file": "C:/x.exr"}, "relative"),
    ({}, {"file": 3}, "file"),
    ({}, {"file": "0.tif"}, "unsupported image type"),
    ({}, {"theta_l": 90.0}, r"theta_l.*\[0, 90\)"),
    ({}, {"theta_v": -1.0}, "theta_v"),
    ({}, {"phi_l": "0"}, "phi_l"),
    ({}, {"phi_v": None}, "phi_v"),
    ({}, {"theta_l": True}, "theta_l"),
])
def test_bad_json_fields(tmp_path, top, sample, msg):
    folder, _ = _exr_folder(tmp_path, n=1)
    s = dict(GOOD, **sample)
    doc = {"format": "btf-images", "version": 1, "color_space": "linear", "cosine_included": False,
           "samples": [s]}
    doc.update(top)
    (folder / "btf.json").write_text(json.dumps(doc))
    with pytest.raises(BTFFormatError, match=msg):
        read_image_folder(folder)


def test_bad_json_nonfinite_and_toplevel(tmp_path):
    folder, _ = _exr_folder(tmp_path, n=1)
    (folder / "btf.json").write_text('{"format": "btf-images", "version": 1, "color_space": "linear", '
                                     '"cosine_included": false, "samples": [{"file": "0.exr", "theta_l": NaN, '
                                     '"phi_l": 0, "theta_v": 0, "phi_v": 0}]}')
    with pytest.raises(BTFFormatError, match="finite"):
        read_image_folder(folder)
    (folder / "btf.json").write_text("[1, 2]")
    with pytest.raises(BTFFormatError, match="object"):
        read_image_folder(folder)
    for key in ("color_space", "cosine_included", "format", "version", "samples"):
        doc = {"format": "btf-images", "version": 1, "color_space": "linear", "cosine_included": False,
               "samples": [GOOD]}
        del doc[key]
        (folder / "btf.json").write_text(json.dumps(doc))
        with pytest.raises(BTFFormatError, match=key):
            read_image_folder(folder)


def test_writer_refuses_and_overwrites(tmp_path, rng):
    ds = _product_dataset(rng)
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(BTFFormatError, match="not empty"):
        write_image_folder(ds, out)
    assert (out / "keep.txt").exists()
    write_image_folder(ds, out, overwrite=True)
    assert not (out / "keep.txt").exists() and (out / "btf.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]
    empty = tmp_path / "e"
    empty.mkdir()
    write_image_folder(ds, empty)
    assert (empty / "btf.json").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(BTFFormatError, match="not a folder"):
        write_image_folder(ds, tmp_path / "file")
    with pytest.raises(BTFFormatError, match="not supported"):
        write_image_folder(ds, tmp_path / "p", fmt="png")


def test_writer_rejects_nan_and_cleans_up(tmp_path, rng):
    ds = _product_dataset(rng)
    ds.array[1, 1, 4, 0] = np.nan
    with pytest.raises(BTFFormatError, match="configuration 4.*non-finite"):
        write_image_folder(ds, tmp_path / "n")
    assert list(tmp_path.iterdir()) == []


def test_open_btf_dispatch(tmp_path, rng):
    from trainer.formats import open_btf
    out = write_image_folder(_product_dataset(rng), tmp_path / "d")
    assert open_btf(out).n_configs == 6
    assert open_btf(out / "btf.json").height == 3


def test_missing_pillow(tmp_path, monkeypatch):
    import sys
    folder = tmp_path / "p"
    folder.mkdir()
    (folder / "a.png").write_bytes(_encode_png16(np.zeros((2, 2, 1), np.uint16)))   # grey: pillow path
    _write_folder(folder, [{"file": "a.png", "theta_l": 0, "phi_l": 0, "theta_v": 0, "phi_v": 0}])
    ds = read_image_folder(folder)       # the PNG header is parsed without pillow
    monkeypatch.setitem(sys.modules, "PIL", None)
    with pytest.raises(BTFFormatError, match="a.png.*pillow"):
        ds.configuration(0)
