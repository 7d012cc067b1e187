"""The data-layer CLI: synth, info, convert; errors are one line and exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from trainer.commands.cli import run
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
    from trainer.synth.ground_truth import load_ground_truth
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


def _one_error_line(stderr: str) -> str:
    """``stderr`` is exactly one line, ``error: ...``: returns it."""
    lines = stderr.splitlines()
    assert len(lines) == 1 and stderr.endswith("\n") and stderr.count("\n") == 1, stderr
    assert lines[0].startswith("error: ") and "Traceback" not in stderr, stderr
    return lines[0]


def test_errors_are_one_line_without_traceback(tmp_path, capsys):
    bad = tmp_path / "broken.btf"
    bad.write_bytes(b"!DFMF08FCR" + b"\x01\x02")
    r = subprocess.run([sys.executable, "-m", "trainer", "info", str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert "broken.btf" in _one_error_line(r.stderr)
    capsys.readouterr()
    (tmp_path / "empty.btf").write_bytes(b"")
    assert run(["info", str(tmp_path / "empty.btf")]) == 2
    assert "empty.btf" in _one_error_line(capsys.readouterr().err)
    assert run(["info", str(tmp_path / "missing")]) == 2
    assert "missing" in _one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("argv,needle", [
    (["fit"], "required: src, out"),
    (["fit", "a", "b", "--latent", "x"], "--latent: invalid int value"),
    (["synth", "o", "--size"], "--size: expected one argument"),
    (["synth", "o", "--format", "tiff"], "--format: invalid choice"),
    (["nosuch"], "invalid choice: 'nosuch'"),
    ([], "required: COMMAND"),
    (["info", "x", "--bogus"], "unrecognized arguments: --bogus"),
])
def test_option_errors_are_one_line_not_the_usage(argv, needle, capsys):
    """argparse's own errors (unknown option, bad value, missing argument) are one line ``error: ...`` and
    exit status 2, like every other user error, not the usage text."""
    assert run(argv) == 2
    out = capsys.readouterr()
    line = _one_error_line(out.err)
    assert needle in line and "usage:" not in out.err and out.out == ""


def test_option_error_from_the_command_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "trainer", "fit", str(tmp_path), "out.nbtf", "--max-steps", "many"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    assert "--max-steps: invalid int value: 'many'" in _one_error_line(r.stderr)


def test_bad_options_are_user_errors(synth_folder, tmp_path, capsys):
    for argv in (["convert", str(synth_folder), str(tmp_path / "x"), "--crop", "0,0,99,1"],
                 ["convert", str(synth_folder), str(tmp_path / "x"), "--crop", "a,b"],
                 ["synth", str(tmp_path / "y"), "--material", "velvet", "--size", "4"],
                 ["synth", str(tmp_path / "y"), "--sampling", "dome9", "--size", "4"]):
        capsys.readouterr()
        assert run(argv) == 2, argv
        _one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
