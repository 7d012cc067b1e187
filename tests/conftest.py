from __future__ import annotations

import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

# Keep torch from oversubscribing the 2 CI cores when several tests train.
os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture
def rng():
    import numpy as np
    return np.random.default_rng(1234)


@pytest.fixture(scope="module")
def mods():
    """(blender_addon.material, trainer.lobes) of the extension package, for the closure-mode bpy tests."""
    import bpy_scene as bs

    return bs.load("blender_addon.material"), bs.load("trainer.lobes")


@pytest.fixture
def material():
    """``blender_addon.material`` of the extension package (bpy tests)."""
    import bpy_scene as bs

    return bs.load("blender_addon.material")


@pytest.fixture
def pca_nodes():
    """``blender_addon.pca_nodes`` of the extension package (bpy tests)."""
    import bpy_scene as bs

    return bs.load("blender_addon.pca_nodes")
