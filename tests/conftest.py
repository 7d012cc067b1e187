from __future__ import annotations

import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TESTS = os.path.dirname(os.path.abspath(__file__))
# The repository root (trainer, osl, render_cmp), the shared helpers here (bpy_scene, addon_env, ...) and the
# three kinds of tests, whose modules import each other's fixtures and helpers (unit/, blender/, robustness/).
for _p in (ROOT, TESTS, *(os.path.join(TESTS, kind) for kind in ("unit", "blender", "robustness"))):
    if _p not in sys.path:
        sys.path.insert(0, _p)

# Keep torch from oversubscribing the 2 CI cores when several tests train.
os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture
def rng():
    import numpy as np
    return np.random.default_rng(1234)
