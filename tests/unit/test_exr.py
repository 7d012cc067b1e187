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


def _blender_like_parts(rng):
    """Two render passes as Blender's multilayer EXR holds them: one part each, channels named in any order."""
    uv = rng.normal(size=(3, 5, 4)).astype(np.float32)
    depth = rng.normal(size=(3, 5)).astype(np.float32)
    return uv, depth, {"ViewLayer.uv": {f"ViewLayer.uv.{c}": uv[..., "RGBA".index(c)] for c in "ABGR"},
                       "ViewLayer.Depth": {"ViewLayer.Depth.Z": depth}}


def test_multipart_roundtrip_and_layers(tmp_path, rng):
    uv, depth, parts = _blender_like_parts(rng)
    p = tmp_path / "passes.exr"
    exr.write_parts(p, parts)
    chans = exr.read_parts(p)
    assert set(chans) == {"ViewLayer.uv.R", "ViewLayer.uv.G", "ViewLayer.uv.B", "ViewLayer.uv.A", "ViewLayer.Depth.Z"}
    np.testing.assert_array_equal(chans["ViewLayer.Depth.Z"], depth)
    layers = exr.read_layers(p)
    assert set(layers) == {"ViewLayer.uv", "ViewLayer.Depth"}
    np.testing.assert_array_equal(layers["ViewLayer.uv"], uv)            # stacked R G B A, not as stored
    np.testing.assert_array_equal(layers["ViewLayer.Depth"], depth[..., None])
    rgb = exr.read_layers(p, order="RGB")                                # alpha and Z left out
    assert set(rgb) == {"ViewLayer.uv"}
    np.testing.assert_array_equal(rgb["ViewLayer.uv"], uv[..., :3])
    assert set(exr.read_exr(p)) == set(parts["ViewLayer.uv"])            # read_exr: the first part only


def test_layers_of_a_plain_image_and_part_errors(tmp_path):
    p = tmp_path / "plain.exr"
    a = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    exr.write_rgba(p, a)
    np.testing.assert_array_equal(exr.read_layers(p)[""], a)
    with pytest.raises(BTFFormatError, match="dup.exr.*'X.R' is in two parts"):
        dup = tmp_path / "dup.exr"
        exr.write_parts(dup, {"one": {"X.R": np.zeros((1, 1))}, "two": {"X.R": np.ones((1, 1))}})
        exr.read_parts(dup)
    with pytest.raises(BTFFormatError, match="no parts"):
        exr.write_parts(tmp_path / "none.exr", {})
    with pytest.raises(BTFFormatError, match="nope.exr.*no such"):
        exr.read_layers(tmp_path / "nope.exr")


def openexr_imports(tree) -> list[int]:
    import ast
    return [n.lineno for n in ast.walk(tree)
            if isinstance(n, ast.Import) and any(a.name.split(".")[0] == "OpenEXR" for a in n.names)
            or isinstance(n, ast.ImportFrom) and n.level == 0 and (n.module or "").split(".")[0] == "OpenEXR"]


def test_openexr_is_imported_by_trainer_exr_only():
    """Every EXR read and write goes through trainer/core/exr.py (its two backends, its errors naming the file)."""
    import ast
    import pathlib
    root = pathlib.Path(__file__).resolve().parents[2]
    skip = {".git", ".venv", "build", "dist", "__pycache__", "node_modules"}
    found = []
    for path in root.rglob("*.py"):
        rel = path.relative_to(root)
        if skip & set(rel.parts) or rel.as_posix() == "trainer/core/exr.py":
            continue
        found += [f"{rel}:{n}" for n in openexr_imports(ast.parse(path.read_text(encoding="utf-8"), str(path)))]
    assert found == []
    exr_source = (root / "trainer" / "core" / "exr.py").read_text(encoding="utf-8")
    assert openexr_imports(ast.parse(exr_source))   # the check sees one
    assert openexr_imports(ast.parse("def f():\n    from OpenEXR import File\n")) == [2]
