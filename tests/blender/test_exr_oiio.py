"""Inside Blender there is no OpenEXR package: the EXR helper falls back to the bundled OpenImageIO.

Both backends must read each other's files exactly (latent maps travel between
the trainer, which writes with OpenEXR, and the add-on, which may read with OIIO).
"""

from __future__ import annotations

import glob
import os
import subprocess
import sys

import numpy as np
import pytest

from trainer.core import exr


def blender_site_packages() -> str:
    bpy = pytest.importorskip("bpy")
    found = sorted(glob.glob(os.path.join(bpy.utils.resource_path("LOCAL"), "python", "lib", "python3*",
                                          "site-packages")))
    assert found, "the bpy module ships no site-packages folder"
    return found[-1]


@pytest.fixture
def oiio_backend(monkeypatch):
    site = blender_site_packages()
    monkeypatch.syspath_prepend(site)
    pytest.importorskip("OpenImageIO")
    monkeypatch.setenv("NBTF_EXR_BACKEND", "oiio")


@pytest.mark.parametrize("half", [False, True])
def test_oiio_reads_what_openexr_wrote_and_back(tmp_path, rng, oiio_backend, monkeypatch, half):
    a = rng.normal(0, 3, size=(5, 7, 4)).astype(np.float32)
    a[0, 0, 3] = 7.5  # alpha > 1 is data
    monkeypatch.setenv("NBTF_EXR_BACKEND", "openexr")
    exr.write_rgba(tmp_path / "a.exr", a, half=half)
    monkeypatch.setenv("NBTF_EXR_BACKEND", "oiio")
    got = exr.read_rgba(tmp_path / "a.exr")
    expect = a.astype(np.float16).astype(np.float32) if half else a
    np.testing.assert_array_equal(got, expect)
    assert exr.exr_size(tmp_path / "a.exr") == (5, 7)
    exr.write_exr(tmp_path / "b.exr", {"R": a[..., 0], "G": a[..., 1], "B": a[..., 2], "A": a[..., 3]}, half=half)
    monkeypatch.setenv("NBTF_EXR_BACKEND", "openexr")
    np.testing.assert_array_equal(exr.read_rgba(tmp_path / "b.exr"), expect)


@pytest.mark.parametrize("writer", ["openexr", "oiio"])
def test_multipart_read_by_either_backend(tmp_path, rng, oiio_backend, monkeypatch, writer):
    """A multilayer EXR (one part per pass, as Blender renders it), written by either backend, reads back the
    same with both: every part, every channel."""
    uv = rng.normal(size=(4, 6, 4)).astype(np.float32)
    z = rng.normal(size=(4, 6)).astype(np.float32)
    parts = {"ViewLayer.uv": {f"ViewLayer.uv.{c}": uv[..., i] for i, c in enumerate("RGBA")},
             "ViewLayer.Depth": {"ViewLayer.Depth.Z": z}}
    monkeypatch.setenv("NBTF_EXR_BACKEND", writer)
    exr.write_parts(tmp_path / "m.exr", parts)
    for reader in ("openexr", "oiio"):
        monkeypatch.setenv("NBTF_EXR_BACKEND", reader)
        layers = exr.read_layers(tmp_path / "m.exr")
        assert set(layers) == {"ViewLayer.uv", "ViewLayer.Depth"}, (writer, reader, set(layers))
        np.testing.assert_array_equal(layers["ViewLayer.uv"], uv)
        np.testing.assert_array_equal(layers["ViewLayer.Depth"][..., 0], z)


def test_oiio_errors_name_the_file(tmp_path, oiio_backend):
    bad = tmp_path / "broken.exr"
    bad.write_bytes(b"v/1\x01" + b"\x00" * 20)
    with pytest.raises(exr.BTFFormatError, match="broken.exr"):
        exr.read_exr(bad)
    with pytest.raises(exr.BTFFormatError, match="no such"):
        exr.read_exr(tmp_path / "missing.exr")


def test_backend_choice_without_openexr_is_oiio(tmp_path):
    # a fresh interpreter where OpenEXR cannot be imported but Blender's site-packages is on the path
    site = blender_site_packages()
    code = (f"import sys; sys.modules['OpenEXR'] = None; sys.path.insert(0, {site!r}); "
            "from trainer.core import exr; print(exr.backend())")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                       env={k: v for k, v in os.environ.items() if k != "NBTF_EXR_BACKEND"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "oiio"
