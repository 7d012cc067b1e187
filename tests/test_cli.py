"""The data-layer CLI: synth, info, convert; errors are one line and exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from trainer.cli import run
from trainer.formats import open_btf

SAMPLING = "ubo2014:every=10"  # 16 x 16 directions: small and fast


@pytest.fixture(scope="module")
def synth_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "fabric"
    assert run(["synth", str(out), "--material", "fabric", "--size", "6", "--sampling", SAMPLING]) == 0
    return out


def test_synth_writes_a_readable_image_folder_with_truthful_cosine(synth_folder):
    meta = json.loads((synth_folder / "btf.json").read_text())
    assert meta["cosine_included"] is True
    ds = open_btf(synth_folder)
    assert (ds.height, ds.width, ds.n_configs) == (6, 6, 256)
    assert ds.sampling.is_product and ds.sampling.n_lights == 16
    # the recipe beside it rebuilds the closed-form ground truth
    from trainer.ground_truth import load_ground_truth
    truth = load_ground_truth(synth_folder, ds.sampling)
    np.testing.assert_allclose(ds.block(0, 0, 6, 6, [0, 100]), truth.block(0, 0, 6, 6, [0, 100]), rtol=1e-6,
                               atol=1e-7)


def test_info_json(synth_folder, capsys):
    assert run(["info", str(synth_folder), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["configurations"] == 256 and doc["texels"] == 36
    assert doc["statistics"]["nan"] == 0 and doc["statistics"]["max"] > doc["statistics"]["min"] >= 0
    assert doc["expanded_bytes"] == 36 * 256 * 3 * 4


@pytest.mark.parametrize("fmt,rtol", [("dfmf", 2e-4), ("bdi", 2e-3), ("images", 1e-6)])
def test_convert_round_trip_with_crop(synth_folder, tmp_path, fmt, rtol):
    out = tmp_path / ("c.btf" if fmt != "images" else "c")
    assert run(["convert", str(synth_folder), str(out), "--format", fmt, "--crop", "1,2,4,3"]) == 0
    src = open_btf(synth_folder).crop(1, 2, 4, 3).to_array()
    got = open_btf(out)
    assert (got.height, got.width, got.n_configs) == (3, 4, 256)
    values = got.to_array()
    if not got.cosine_included:
        # a Bonn file stores f * cos with its cosine flag set; its reader divides the cosine out again
        values = values * np.cos(got.sampling.light_theta)[None, None, :, None]
    np.testing.assert_allclose(values, src, rtol=rtol, atol=rtol * float(src.max()))


def test_errors_are_one_line_without_traceback(tmp_path):
    bad = tmp_path / "broken.btf"
    bad.write_bytes(b"!DFMF08FCR" + b"\x01\x02")
    r = subprocess.run([sys.executable, "-m", "trainer", "info", str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "broken.btf" in r.stderr and r.stderr.startswith("error: ")
    (tmp_path / "empty.btf").write_bytes(b"")
    assert run(["info", str(tmp_path / "empty.btf")]) == 2
    assert run(["info", str(tmp_path / "missing")]) == 2


def test_bad_options_are_user_errors(synth_folder, tmp_path):
    assert run(["convert", str(synth_folder), str(tmp_path / "x"), "--crop", "0,0,99,1"]) == 2
    assert run(["convert", str(synth_folder), str(tmp_path / "x"), "--crop", "a,b"]) == 2
    assert run(["synth", str(tmp_path / "y"), "--material", "velvet", "--size", "4"]) == 2
    assert run(["synth", str(tmp_path / "y"), "--sampling", "dome9", "--size", "4"]) == 2
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
