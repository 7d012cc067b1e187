"""Paths: ``//`` against the saved .blend or refused in an unsaved file; a visible work folder (issue 15, item 7)."""

from __future__ import annotations

import os

import pytest
from bpy_scene import load


@pytest.fixture(scope="module")
def paths():
    return load("blender_addon.paths")


def test_relative_paths_resolve_against_the_blend(paths, tmp_path):
    blend = str(tmp_path / "shots" / "scene.blend")
    assert paths.resolve("//fabric.btf", blend) == str(tmp_path / "shots" / "fabric.btf")
    assert paths.resolve("//../data/f.btf", blend) == str(tmp_path / "data" / "f.btf")
    assert paths.resolve(str(tmp_path / "a.btf"), "") == str(tmp_path / "a.btf")   # absolute: as is
    assert paths.resolve("~/x.btf", "") == os.path.join(os.path.expanduser("~"), "x.btf")


def test_relative_path_in_an_unsaved_file_is_refused(paths):
    with pytest.raises(paths.PathError, match=r"BTF source //fabric.btf is relative to the .blend file, but this "
                                              r"file has not been saved: save the file first"):
        paths.resolve("//fabric.btf", "", "BTF source")
    with pytest.raises(paths.PathError, match="no BTF file chosen"):
        paths.resolve("  ", "/x/y.blend", "BTF file")


def test_work_folder_is_visible(paths, tmp_path):
    assert paths.work_folder(str(tmp_path / "mine"), "") == str(tmp_path / "mine")
    assert paths.work_folder("", str(tmp_path / "scene.blend")) == str(tmp_path / "neural_btf")
    assert paths.work_folder("", "", home=str(tmp_path)) == str(tmp_path / "Neural BTF")
    for folder in (paths.work_folder("", str(tmp_path / "s.blend")), paths.work_folder("", "", str(tmp_path))):
        assert not any(part.startswith(".") for part in folder.split(os.sep) if part)
    with pytest.raises(paths.PathError, match="work folder"):
        paths.work_folder("//rel", "")


# -- through the operators (bpy) ----------------------------------------------------------------------------------
def _scene():
    bpy = pytest.importorskip("bpy")
    import addon_env

    addon_env.register()
    obj = addon_env.fresh_scene()
    addon_env.enable_preferences()
    return bpy, obj


@pytest.mark.bpy
def test_train_refuses_a_relative_source_in_an_unsaved_file():
    bpy, obj = _scene()
    mat = bpy.data.materials.new("M")
    obj.data.materials.append(mat)
    mat.nbtf.source_path = "//fabric.btf"
    assert not bpy.data.filepath
    with pytest.raises(RuntimeError, match="relative to the .blend file"):
        bpy.ops.nbtf.train()
    assert "relative to the .blend file, but this file has not been saved" in mat.nbtf.status
    assert mat.nbtf.status_level == "ERROR" and mat.nbtf.training_state == "IDLE"


@pytest.mark.bpy
def test_saved_file_resolves_the_source_and_writes_next_to_it(tmp_path):
    bpy, obj = _scene()
    operators = load("blender_addon.operators")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    mat = bpy.data.materials.new("M")
    obj.data.materials.append(mat)
    mat.nbtf.source_path = "//sources/fabric.btf"
    (tmp_path / "sources").mkdir()
    assert operators.abspath(mat.nbtf.source_path) == str(tmp_path / "sources" / "fabric.btf")
    assert operators.training_output(mat.nbtf, bpy.context) == str(tmp_path / "sources" / "fabric_neural_balanced.nbtf")
    assert load("blender_addon.preferences").work_folder() == str(tmp_path / "neural_btf")
    bpy.ops.wm.read_factory_settings(use_empty=True)


@pytest.mark.bpy
@pytest.mark.parametrize("chosen", ["", "folder"])
def test_import_with_no_file_chosen_says_so(tmp_path, chosen):
    bpy, _obj = _scene()
    import addon_env

    before = addon_env.scene_counts()
    path = str(tmp_path) if chosen else ""
    with pytest.raises(RuntimeError, match="no BTF file chosen" if not chosen else
                       "is a folder without btf.json: choose a BTF file"):
        bpy.ops.nbtf.import_btf(filepath=path)
    assert addon_env.scene_counts() == before
