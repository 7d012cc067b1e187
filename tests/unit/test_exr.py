from __future__ import annotations

import numpy as np
import pytest

from trainer.core import exr
from trainer.core.errors import BTFFormatError


def test_float_roundtrip_exact(tmp_path, rng):
    a = rng.normal(size=(5, 7, 3)).astype(np.float32) * 100
    p = tmp_path / "a.exr"
    exr.write_rgba(p, a)
    b = exr.read_rgba(p)
    assert b.dtype == np.float32 and b.shape == (5, 7, 3)
    np.testing.assert_array_equal(a, b)


def test_half_roundtrip_and_negative(tmp_path, rng):
    a = rng.uniform(-3, 3, size=(4, 6, 3)).astype(np.float32)
    p = tmp_path / "h.exr"
    exr.write_rgba(p, a, half=True)
    b = exr.read_rgba(p)
    np.testing.assert_array_equal(b, a.astype(np.float16).astype(np.float32))
    assert (b < 0).any()
    np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-3)


def test_alpha_above_one_and_row_order(tmp_path):
    a = np.zeros((3, 2, 4), np.float32)
    a[0, 0] = [1, 2, 3, 7.5]          # top-left
    a[2, 1] = [4, 5, 6, 0.25]         # bottom-right
    p = tmp_path / "rgba.exr"
    exr.write_rgba(p, a)
    b = exr.read_rgba(p)
    assert b.shape == (3, 2, 4)
    np.testing.assert_array_equal(a, b)
    assert exr.exr_size(p) == (3, 2)


def test_one_by_one(tmp_path):
    p = tmp_path / "one.exr"
    exr.write_rgba(p, np.array([[[0.5, -1.0, 1e6]]], np.float32))
    np.testing.assert_array_equal(exr.read_rgba(p), [[[0.5, -1.0, 1e6]]])


def test_named_channels_mixed_half(tmp_path):
    p = tmp_path / "c.exr"
    z = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4) + 1 / 3
    exr.write_exr(p, {"latent.0": z, "latent.1": -z}, half={"latent.1": True})
    d = exr.read_exr(p)
    assert set(d) == {"latent.0", "latent.1"}
    np.testing.assert_array_equal(d["latent.0"], z)
    np.testing.assert_array_equal(d["latent.1"], (-z).astype(np.float16).astype(np.float32))
    with pytest.raises(BTFFormatError, match="no R, G, B"):
        exr.read_rgba(p)


def test_layer_prefix_and_luminance(tmp_path):
    p = tmp_path / "l.exr"
    z = np.ones((2, 2), np.float32)
    exr.write_exr(p, {"diffuse.R": z, "diffuse.G": 2 * z, "diffuse.B": 3 * z})
    np.testing.assert_array_equal(exr.read_rgba(p)[0, 0], [1, 2, 3])
    exr.write_exr(p, {"Y": 4 * z})
    np.testing.assert_array_equal(exr.read_rgba(p)[1, 1], [4, 4, 4])


def test_missing_file(tmp_path):
    p = tmp_path / "nope.exr"
    with pytest.raises(BTFFormatError, match="nope.exr") as ei:
        exr.read_rgba(p)
    assert "no such" in str(ei.value)
    with pytest.raises(BTFFormatError, match="nope.exr"):
        exr.exr_size(p)


def test_corrupt_and_truncated_file(tmp_path):
    bad = tmp_path / "bad.exr"
    bad.write_bytes(b"this is not an exr file at all")
    with pytest.raises(BTFFormatError, match="bad.exr"):
        exr.read_exr(bad)
    good = tmp_path / "good.exr"
    exr.write_rgba(good, np.random.default_rng(0).random((64, 64, 3)).astype(np.float32))
    trunc = tmp_path / "trunc.exr"
    trunc.write_bytes(good.read_bytes()[:200])
    with pytest.raises(BTFFormatError, match="trunc.exr"):
        exr.read_rgba(trunc)


def test_write_errors(tmp_path):
    with pytest.raises(BTFFormatError, match="shape"):
        exr.write_rgba(tmp_path / "x.exr", np.zeros((2, 2)))
    with pytest.raises(BTFFormatError, match="differs"):
        exr.write_exr(tmp_path / "x.exr", {"R": np.zeros((2, 2)), "G": np.zeros((2, 3))})
    with pytest.raises(BTFFormatError, match="no_dir"):
        exr.write_rgba(tmp_path / "no_dir" / "x.exr", np.zeros((2, 2, 3)))


def test_half_roundtrip_ok():
    assert exr.half_roundtrip_ok(np.array([0.0, 1.0, -2.5, 1000.0]), 1e-3, 0)
    assert not exr.half_roundtrip_ok(np.array([70000.0]), 1e-3, 1e-6)
    assert not exr.half_roundtrip_ok(np.array([1.0, np.nan]), 1e-3, 1e-6)
    # 1 + 2**-12 is not representable in half: relative error ~2.4e-4
    assert not exr.half_roundtrip_ok(np.array([1.0 + 2 ** -12]), 1e-5, 0)
    assert exr.half_roundtrip_ok(np.array([1.0 + 2 ** -12]), 1e-3, 0)
    # tiny values become subnormal/zero: only abs_tol saves them
    assert not exr.half_roundtrip_ok(np.array([1e-9 * 3]), 1e-3, 0)
    assert exr.half_roundtrip_ok(np.array([1e-9 * 3]), 1e-3, 1e-7)
    assert exr.half_roundtrip_ok(np.zeros(0), 1e-3, 0)


def test_missing_exr_packages(tmp_path, monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "OpenEXR", None)      # import now raises ImportError
    monkeypatch.setitem(sys.modules, "OpenImageIO", None)
    monkeypatch.delenv("NBTF_EXR_BACKEND", raising=False)
    assert exr.backend() == "none"
    with pytest.raises(BTFFormatError, match="x.exr.*OpenEXR Python package is not installed"):
        exr.write_rgba(tmp_path / "x.exr", np.zeros((1, 1, 3)))
    monkeypatch.setenv("NBTF_EXR_BACKEND", "oiio")
    with pytest.raises(BTFFormatError, match="x.exr.*neither the OpenEXR nor the OpenImageIO"):
        exr.write_rgba(tmp_path / "x.exr", np.zeros((1, 1, 3)))
