"""The Blender tests: every test here needs the bpy module (Blender 5.0 from PyPI, `pip install bpy==5.0.1`;
`make test` installs it), is marked ``bpy`` (``pytest -m "not bpy"`` runs the rest), and shares these fixtures.

Without bpy the folder is skipped with one reason instead of failing at import; CI always has it.
"""

from __future__ import annotations

import os
import pathlib

import pytest

try:
    import bpy  # noqa: F401
except ImportError:   # a checkout without the test extras: say so once, do not fail 37 imports
    collect_ignore_glob = ["test_*.py"]
    print("tests/blender: the bpy module is not installed (pip install bpy==5.0.1): skipped")

HERE = pathlib.Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    for item in items:
        if HERE in pathlib.Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.bpy)


@pytest.fixture(scope="module")
def mods():
    """(blender_addon.material, trainer.core.lobes) of the extension package, for the closure-mode bpy tests."""
    import bpy_scene as bs

    return bs.load("blender_addon.material"), bs.load("trainer.core.lobes")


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


@pytest.fixture
def library_dir(tmp_path):
    """A material library folder (not created); the asset library a test registered for it is removed after."""
    import bpy  # noqa: PLC0415

    folder = tmp_path / "library"
    yield folder
    libs = bpy.context.preferences.filepaths.asset_libraries
    for lib in list(libs):
        if os.path.normpath(bpy.path.abspath(lib.path)) == os.path.normpath(str(folder)):
            libs.remove(lib)
