"""The PCA fallback node group renders in EEVEE as in Cycles (the point of a fallback without OSL)."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]

pytest.importorskip("bpy")


def test_pca_fallback_renders_the_same_in_eevee():
    # a subprocess: EEVEE makes its own GPU (here software) context, kept out of the test process
    # 3e-2: the group's light lookup is the atlas' Linear filter, which EEVEE (this machine's software GL)
    # does not interpolate exactly (measured 2.0e-2 of the brightest pixel; nearest lookups agreed to 6e-4)
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "check_eevee_pca.py"), "--tolerance", "3e-2"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "EEVEE finite: True" in r.stdout
