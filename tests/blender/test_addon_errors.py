"""Operators report the project's error family (NBTFError) and OSError only; anything else is a bug and propagates
(issue 14, item 6). bpy.ops turns an operator's ERROR report into a RuntimeError with the message, and an
exception raised out of ``execute`` into a RuntimeError carrying the Python traceback."""

from __future__ import annotations

import addon_env
import pytest

bpy = pytest.importorskip("bpy")


@pytest.fixture()
def build_setup(monkeypatch):
    addon_env.register()
    obj = addon_env.fresh_scene()
    mat = bpy.data.materials.new("NBTF test")
    obj.data.materials.append(mat)
    mat.nbtf.asset_path = "/nonexistent/asset.nbtf"
    operators = addon_env.submodule("blender_addon.operators")
    return operators, mat, monkeypatch


def test_the_family():
    errors = addon_env.submodule("trainer.core.errors")
    for module, name in (("material_common", "MaterialError"), ("bpy_env", "OSLCompileError"),
                         ("scene_analysis", "AnalysisError"), ("paths", "PathError"), ("library", "LibraryError")):
        assert issubclass(getattr(addon_env.submodule(f"blender_addon.{module}"), name), errors.NBTFError), name
    assert set(addon_env.submodule("blender_addon.workflow").USER_ERRORS) == {errors.NBTFError, OSError}


def test_a_material_error_is_reported(build_setup):
    operators, mat, monkeypatch = build_setup
    material_common = addon_env.submodule("blender_addon.material_common")

    def refuse(*_args, **_kwargs):
        raise material_common.MaterialError("the asset does not fit")

    monkeypatch.setattr(operators, "build_for", refuse)
    with pytest.raises(RuntimeError, match="Cannot build the material: the asset does not fit") as info:
        bpy.ops.nbtf.build_material()
    assert "Traceback" not in str(info.value)
    assert "the asset does not fit" in mat.nbtf.status


@pytest.mark.parametrize("bug", [ValueError, TypeError, RuntimeError, KeyError])
def test_a_programming_error_propagates(build_setup, bug):
    operators, mat, monkeypatch = build_setup

    def broken(*_args, **_kwargs):
        raise bug("a bug in the add-on")

    monkeypatch.setattr(operators, "build_for", broken)
    with pytest.raises(RuntimeError) as info:
        bpy.ops.nbtf.build_material()
    assert "Traceback" in str(info.value) and bug.__name__ in str(info.value)
    assert "a bug in the add-on" not in mat.nbtf.status   # not shown as a user error
