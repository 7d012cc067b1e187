"""An artist's first render: the factory cube after Build Material renders in EEVEE, Cycles without OSL and
Cycles with OSL, none black (benchmarks/check_factory_cube.py, in a subprocess: EEVEE needs its own GPU
context, here a software one)."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
pytest.importorskip("bpy")


def test_factory_cube_is_not_black_in_any_engine_setting(tmp_path):
    import bpy_scene as bs
    from lobe_assets import with_lobes

    asset = with_lobes(bs.random_asset(8, latent_dim=6, hidden=(16, 16), seed=3, name="first render"),
                       bs.load("trainer.core.lobes"), seed=3, ramps=1)
    path = bs.load("trainer.core.asset").write_asset(asset, tmp_path / "first.nbtf")
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "check_factory_cube.py"), str(path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    print(r.stdout[-1500:])
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    for label in ("EEVEE:", "Cycles, OSL off:", "Cycles, OSL on:"):
        assert f"{label}" in r.stdout and "BLACK" not in r.stdout
    assert "engine BLENDER_EEVEE" in r.stdout   # the factory file opens in EEVEE: the case that was black
