"""Scene analysis (blender_addon/scene_analysis.py, nbtf.analyze_scene): the requirements of a known camera,
plane and light agree with the geometry, the crop and level are right, and bad input is refused cleanly.

The plane of ``bpy_scene.reset_scene``: 2 x 2 m at the origin, UV 0..1 (u along +x, v along +y), here with
a 64 x 64 texel grid, so 32 texels per metre at Mapping scale 1; texel row 0 is at v = 1 (+y).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import addon_env  # noqa: E402
import bpy_scene as bs  # noqa: E402

GRID = (64, 64)


@pytest.fixture(scope="module")
def sa():
    return bs.load("blender_addon.scene_analysis")


@pytest.fixture(scope="module")
def focus():
    return bs.load("trainer.core.focus")


def _scene(resolution=32, scale=(1.0, 1.0), rotation=0.0):
    """reset_scene with a material on the plane whose tree holds the add-on's UV Map -> NBTF Mapping."""
    scene, plane, cam = bs.reset_scene(resolution)
    return scene, plane, cam, bs.mapped_material(plane, scale, rotation)


def _thetas(dirs):
    return np.degrees(np.arccos(np.clip(dirs[..., 2], -1, 1)))


# -- the geometry ------------------------------------------------------------------------------
def test_tilted_ortho_camera_and_sun_give_their_angles_in_the_tangent_frame(sa):
    scene, plane, cam, mat = _scene(16)
    bs.tilt_camera(cam, 40.0, 0.0)             # from +x: wo = (sin 40, 0, cos 40) in the frame (x = +u)
    bs.add_sun(scene, bs.direction(30.0, 90.0))  # from +y: wi = (0, sin 30, cos 30)
    req = sa.analyze_scene(scene, mat, grid=GRID, rays=16)
    assert req.hits > 100
    assert np.allclose(req.view_dirs, bs.direction(40.0, 0.0), atol=1e-5)
    assert np.allclose(req.light_dirs[:, 0], bs.direction(30.0, 90.0), atol=1e-5)
    assert np.allclose(_thetas(req.view_dirs), 40.0, atol=1e-3)
    assert req.views["theta_deg_min"] == pytest.approx(40.0, abs=1e-3)
    assert req.lights[0]["name"] == "Sun" and req.lights[0]["theta_deg_max"] == pytest.approx(30.0, abs=1e-3)
    assert np.all(req.light_weights > 0)
    assert "views 40 degrees" in req.summary()


def test_mapping_rotation_turns_the_frame_like_the_shader(sa):
    """A Mapping rotation r turns the texture; the shaders' frame turns with it (t' = cos r t - sin r b)."""
    scene, plane, cam, mat = _scene(16, rotation=math.radians(90.0))
    bs.tilt_camera(cam, 40.0, 0.0)
    req = sa.analyze_scene(scene, mat, grid=GRID, rays=8)
    assert np.allclose(req.view_dirs, bs.direction(40.0, 90.0), atol=1e-5)


def test_texels_seen_and_crop(sa):
    """An ortho camera over x, y in [0, 1]: u, v in [0.5, 1]: columns 32..63, rows 0..31 (row 0 at v = 1)."""
    scene, plane, cam, mat = _scene(32)
    cam.data.ortho_scale = 1.0
    cam.location = (0.5, 0.5, 5.0)
    req = sa.analyze_scene(scene, mat, grid=GRID, rays=32)
    expected = np.zeros(GRID, bool)
    expected[0:32, 32:64] = True
    assert np.array_equal(req.used, expected)
    assert req.coverage == pytest.approx(0.25)
    # margin 2, across the seam (the texture repeats): columns 30..65 = 30..63, 0, 1; rows 62..33
    assert req.crop == (30, 62, 36, 36) and req.wraps == (True, True)
    assert req.crop_nowrap == (30, 0, 34, 34)
    assert req.level == 0                  # 32 texels over 32 pixels
    assert np.allclose(req.view_dirs, [0.0, 0.0, 1.0], atol=1e-6)


def test_mapping_scale_maps_the_texels_and_scales_the_footprint(sa):
    """Scale 2: x in [0, 0.5] is u in [0.5, 0.75], u' in [1, 1.5]: columns 0..31 of the next repeat; 2 texels
    per pixel -> level 1."""
    scene, plane, cam, mat = _scene(16, scale=(2.0, 2.0))
    cam.data.ortho_scale = 0.5
    cam.location = (0.25, -0.25, 5.0)       # v in [0.25, 0.5]: v' in [0.5, 1]: rows 0..31
    req = sa.analyze_scene(scene, mat, grid=GRID, rays=16)
    expected = np.zeros(GRID, bool)
    expected[0:32, 0:32] = True
    assert np.array_equal(req.used, expected)
    assert req.footprint["texels_per_pixel"] == pytest.approx(2.0, rel=1e-4)   # 64 texels / m over 32 px / m
    assert req.level == 1


@pytest.mark.parametrize("resolution, level", [(64, 0), (32, 1), (16, 2), (8, 3)])
def test_level_from_the_ortho_footprint(sa, resolution, level):
    """The whole plane (64 texels) over ``resolution`` pixels: 64 / resolution texels per pixel."""
    scene, plane, cam, mat = _scene(resolution)
    req = sa.analyze_scene(scene, mat, grid=GRID, rays=16)
    assert req.footprint["texels_per_pixel"] == pytest.approx(64 / resolution, rel=1e-4)
    assert req.level == level
    assert req.coverage == 1.0 and req.crop == (0, 0, 64, 64)


def test_perspective_camera_further_away_needs_a_coarser_level(sa):
    """A 50 mm lens on a 36 mm sensor, looking straight down from d: a pixel of 32 is d * 36 / 50 / 32 m, i.e.
    0.72 d texels; the plane is perpendicular to the axis, so the footprint is the same everywhere."""
    scene, plane, cam, mat = _scene(32)
    cam.data.type = "PERSP"
    cam.data.lens = 50.0
    cam.data.sensor_width = 36.0
    cam.data.sensor_fit = "HORIZONTAL"
    levels = {}
    for d in (2.9, 5.83):
        cam.location = (0.0, 0.0, d)
        req = sa.analyze_scene(scene, mat, grid=GRID, rays=16)
        assert req.footprint["median"] == pytest.approx(0.72 * d, rel=1e-3)
        tex = req.texel_coords.astype(np.float64)       # the hits again, from their texels
        hits = np.stack([tex[:, 0] / 32.0 - 1.0, 1.0 - tex[:, 1] / 32.0, np.zeros(req.hits)], axis=1)
        to_cam = np.array([0.0, 0.0, d]) - hits
        assert np.allclose(req.view_dirs, to_cam / np.linalg.norm(to_cam, axis=1)[:, None], atol=1e-5)
        levels[d] = req.level
    assert levels == {2.9: 1, 5.83: 2}


def test_point_light_directions_and_shadow(sa):
    scene, plane, cam, mat = _scene(16)
    bs.add_point(scene, (0.0, 0.0, 1.0), power=100.0)
    req = sa.analyze_scene(scene, mat, grid=GRID, rays=16)
    # wi towards the light from each hit, the hit found again from its texel coordinates (32 texels per metre)
    tex = req.texel_coords.astype(np.float64)
    hits = np.stack([tex[:, 0] / 32.0 - 1.0, 1.0 - tex[:, 1] / 32.0, np.zeros(req.hits)], axis=1)
    expected = (np.array([0.0, 0.0, 1.0]) - hits) / np.linalg.norm(np.array([0.0, 0.0, 1.0]) - hits, axis=1)[:, None]
    assert np.allclose(req.light_dirs[:, 0], expected, atol=1e-5)
    assert _thetas(req.light_dirs[:, 0]).max() == pytest.approx(math.degrees(math.atan(15 / 16 * math.sqrt(2))),
                                                                abs=1e-3)
    w_open = req.light_weights[:, 0].copy()
    # a blocker between light and plane shadows the middle
    bpy.ops.mesh.primitive_plane_add(size=0.5, location=(0.0, 0.0, 0.5))
    req2 = sa.analyze_scene(scene, mat, grid=GRID, rays=16, objects=[plane])
    hidden = req2.light_weights[:, 0] == 0
    assert hidden.any() and not (w_open == 0).any()
    # ... and hides part of the plane from the camera: fewer hits
    assert req2.hits < req.hits


def test_frames_are_sampled_and_the_current_frame_restored(sa):
    scene, plane, cam, mat = _scene(16)
    cam.data.ortho_scale = 1.0
    cam.location = (-0.5, 0.5, 5.0)
    cam.keyframe_insert("location", frame=1)
    cam.location = (0.5, 0.5, 5.0)
    cam.keyframe_insert("location", frame=11)
    scene.frame_start, scene.frame_end = 1, 11
    scene.frame_set(4)
    assert sa.frame_list(1, 11, 3) == [1, 6, 11]
    one = sa.analyze_scene(scene, mat, grid=GRID, rays=16, frames=[1])
    both = sa.analyze_scene(scene, mat, grid=GRID, rays=16, frames=[1, 11])
    assert one.coverage == pytest.approx(0.25) and both.coverage == pytest.approx(0.5)
    assert both.scene["frames"] == [1, 11]
    assert scene.frame_current == 4


# -- bad input --------------------------------------------------------------------------------------
def test_bad_input_is_refused_with_a_clear_message(sa):
    scene, plane, cam, mat = _scene(16)
    with pytest.raises(sa.AnalysisError, match="frame range is empty"):
        sa.analyze_scene(scene, mat, grid=GRID, frames=[])
    with pytest.raises(sa.AnalysisError, match="frame range 5-3 is empty"):
        sa.frame_list(5, 3)
    with pytest.raises(sa.AnalysisError, match="texel grid is unknown"):
        sa.analyze_scene(scene, mat)
    other = bpy.data.materials.new("unused")
    with pytest.raises(sa.AnalysisError, match="no object of scene .* uses material 'unused'"):
        sa.analyze_scene(scene, other, grid=GRID)
    cam.rotation_euler = (math.pi, 0.0, 0.0)      # looking up, away from the plane
    with pytest.raises(sa.AnalysisError, match="camera 'OrthoCam' sees none of the objects"):
        sa.analyze_scene(scene, mat, grid=GRID, rays=8)
    scene.camera = None
    with pytest.raises(sa.AnalysisError, match="has no active camera"):
        sa.analyze_scene(scene, mat, grid=GRID)


def test_a_slot_with_another_material_does_not_count(sa):
    scene, plane, cam, mat = _scene(16)
    plane.data.materials[0] = bpy.data.materials.new("other")
    plane.data.materials.append(mat)        # slot 1: no polygon uses it
    with pytest.raises(sa.AnalysisError, match="sees none"):
        sa.analyze_scene(scene, mat, grid=GRID, rays=8)


# -- the operator -----------------------------------------------------------------------------------
def _asset_manifest(tmp_path, name="fabric", size=64):
    folder = tmp_path / f"{name}.nbtf"
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps({"format": "nbtf", "name": name, "height": size,
                                                      "width": size, "texel_size_mm": None,
                                                      "source": {"shape": [size, size, 81, 3], "crop": None}}))
    return folder


def test_operator_writes_the_file_and_the_panel_line(sa, focus, tmp_path):
    addon_env.register()
    addon_env.enable_preferences(work_folder=str(tmp_path / "work"))
    scene, plane, cam, mat = _scene(16)
    bs.add_sun(scene, bs.direction(30.0, 90.0))
    bpy.context.view_layer.objects.active = plane
    mat.nbtf.asset_path = str(_asset_manifest(tmp_path))
    assert bpy.ops.nbtf.analyze_scene(rays=16) == {"FINISHED"}
    path = tmp_path / "fabric_Scene_OrthoCam.focus.json"
    assert mat.nbtf.focus_path == str(path) and path.is_file()
    req = focus.read_requirements(path)
    assert mat.nbtf.focus_summary == req.summary() == \
        "uses 100 % of the texels, views 0 degrees, level 2 suffices"
    focus.check_asset(req, {"name": "fabric", "height": 64, "width": 64})
    assert focus.check_source(req, 64, 64, 81) == (0, 0)
    with pytest.raises(focus.FocusError, match="another sample size"):
        focus.check_source(req, 128, 128, 81)


def test_operator_failure_reports_and_changes_nothing(sa, tmp_path):
    addon_env.register()
    addon_env.enable_preferences(work_folder=str(tmp_path / "work"))
    scene, plane, cam, mat = _scene(16)
    bpy.context.view_layer.objects.active = plane
    mat.nbtf.asset_path = str(_asset_manifest(tmp_path))
    mat.nbtf.focus_path, mat.nbtf.focus_summary = "earlier", "earlier line"
    cam.rotation_euler = (math.pi, 0.0, 0.0)
    before = addon_env.scene_counts()
    with pytest.raises(RuntimeError, match="sees none of the objects"):
        bpy.ops.nbtf.analyze_scene(rays=8)
    scene.camera = None
    with pytest.raises(RuntimeError, match="no active camera"):
        bpy.ops.nbtf.analyze_scene(rays=8)
    assert addon_env.scene_counts() == before
    assert (mat.nbtf.focus_path, mat.nbtf.focus_summary) == ("earlier", "earlier line")
    assert not list(tmp_path.rglob("*.focus.*"))


class _Layout:
    """Records every label and operator the panel draws (any other layout call returns another recorder)."""

    def __init__(self, log):
        self.log = log

    def label(self, text="", **_k):
        self.log.append(("label", text))

    def operator(self, idname, **_k):
        self.log.append(("operator", idname))

    def __getattr__(self, _name):
        return lambda *a, **k: _Layout(self.log)


def test_panel_shows_the_button_and_the_line():
    addon_env.register()
    panels = addon_env.submodule("blender_addon.panels")
    scene, plane, cam, mat = _scene(8)
    bpy.context.view_layer.objects.active = plane
    mat.nbtf.focus_summary = "uses 38 % of the texels, views 10-60 degrees, level 1 suffices"
    log: list = []
    panels.draw_settings(_Layout(log), bpy.context)
    assert ("operator", "nbtf.analyze_scene") in log and ("operator", "nbtf.train_for_scene") in log
    assert ("label", "uses 38 % of the texels, views 10-60 degrees, level 1 suffices") in log


# -- Train for This Scene -------------------------------------------------------------------------------
def test_train_for_this_scene_fits_the_shot_and_suggests_the_preset(sa, focus, tmp_path):
    """The operator analyzes the shot, starts the real ``fit --focus`` with the preset its screen size suggests,
    and loads the focused asset; analyzing again with that asset gives the source's level-0 grid."""
    import subprocess
    import sys

    from test_addon_operators import run_timers

    src = tmp_path / "fabric"
    subprocess.run([sys.executable, "-m", "trainer", "synth", str(src), "--size", "16", "--sampling",
                    "ubo2014:every=8"], cwd=addon_env.ROOT, check=True, capture_output=True)
    addon_env.register()
    scene, plane, cam, mat = _scene(8)                 # 16 texels over 8 pixels: level 1
    # after the scene: its factory settings drop the add-on's preferences (and with them this interpreter)
    addon_env.enable_preferences(work_folder=str(tmp_path / "work"), trainer_python=sys.executable)
    bs.add_sun(scene, bs.direction(30.0, 90.0))
    bpy.context.view_layer.objects.active = plane
    s = mat.nbtf
    s.source_path, s.source_width, s.source_height = str(src), 16, 16
    s.representation, s.train_fallback = "PCA", False
    assert bpy.ops.nbtf.train_for_scene(rays=16) == {"FINISHED"}
    assert s.focus_suggestion.startswith("Fast suffices: the material covers about 64 pixels"), s.focus_suggestion
    run_timers(mat, 120)
    assert s.training_state == "DONE", (s.status, s.training_log)
    assert s.asset_path.endswith("fabric_pca_fast_Scene_OrthoCam.nbtf")
    man = json.loads((tmp_path / "fabric_pca_fast_Scene_OrthoCam.nbtf" / "manifest.json").read_text())
    assert man["training"]["focus"]["file"] == s.focus_path and man["training"]["focus"]["level"] == 1
    assert (man["height"], man["width"]) == (8, 8)
    # the focused asset analyzes on its source's level-0 tile, so the new file applies to the source again
    assert bpy.ops.nbtf.analyze_scene(rays=16) == {"FINISHED"}
    req = focus.read_requirements(s.focus_path)
    assert (req.height, req.width) == (16, 16)
    assert focus.check_source(req, 16, 16, req.asset["source_shape"][2]) == (0, 0)


def test_train_for_this_scene_refuses_a_crop_and_a_camera_that_sees_nothing(sa, tmp_path):
    addon_env.register()
    addon_env.enable_preferences(work_folder=str(tmp_path / "work"), trainer_python="/nonexistent/python")
    scene, plane, cam, mat = _scene(8)
    bpy.context.view_layer.objects.active = plane
    s = mat.nbtf
    src = tmp_path / "src.btf"
    src.write_bytes(b"x")
    s.source_path, s.source_width, s.source_height = str(src), 16, 16
    s.use_crop = True
    with pytest.raises(RuntimeError, match="turn Crop off"):
        bpy.ops.nbtf.train_for_scene(rays=8)
    s.use_crop = False
    cam.location = (0.0, 0.0, -5.0)                    # looks away from the plane
    with pytest.raises(RuntimeError, match="sees none"):
        bpy.ops.nbtf.train_for_scene(rays=8)
    assert s.focus_path == "" and s.training_state == "IDLE"


def test_train_for_this_scene_chains_the_pca_fallback_of_the_shot(tmp_path):
    """A neural Train for This Scene with PCA Fallback on: the focused neural fit, then the PCA fit of the same
    shot (the same --focus file and preset, its own SCENE_CAMERA asset), as Train does for the uniform asset."""
    from test_addon_operators import fake_interpreter, run_timers

    asset_mod = bs.load("trainer.core.asset")
    (tmp_path / "assets").mkdir()
    neural = asset_mod.write_asset(bs.random_asset(8, latent_dim=4, hidden=(8,), seed=81, name="shot_neural"),
                                   tmp_path / "assets" / "shot_neural.nbtf")
    pca = asset_mod.write_asset(bs.random_pca_asset(8, k=4, seed=81, name="shot_pca"),
                                tmp_path / "assets" / "shot_pca.nbtf")
    log = tmp_path / "runs.txt"
    addon_env.register()
    scene, plane, cam, mat = _scene(8)
    addon_env.enable_preferences(work_folder=str(tmp_path / "work"), trainer_python=fake_interpreter(tmp_path, f"""
        import json, shutil, sys
        argv = sys.argv[1:]
        open({str(log)!r}, "a").write(json.dumps(argv) + "\\n")
        method = argv[argv.index("--method") + 1]
        shutil.copytree({str(neural)!r} if method == "neural" else {str(pca)!r}, argv[4], dirs_exist_ok=True)
        print(json.dumps({{"event": "done", "asset": argv[4]}}), file=sys.stderr, flush=True)
    """))
    bs.add_sun(scene, bs.direction(30.0, 90.0))
    bpy.context.view_layer.objects.active = plane
    s = mat.nbtf
    src = tmp_path / "src.btf"
    src.write_bytes(b"x")   # the fake trainer never reads it
    s.source_path, s.source_width, s.source_height = str(src), 16, 16
    s.representation, s.train_fallback = "NEURAL", True
    assert bpy.ops.nbtf.train_for_scene(rays=8) == {"FINISHED"}
    assert s.status.startswith("Training for this scene (Fast: "), s.status
    run_timers(mat)
    runs = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r[r.index("--method") + 1] for r in runs] == ["neural", "pca"]
    assert [r[4] for r in runs] == [str(tmp_path / "src_neural_fast_Scene_OrthoCam.nbtf"),
                                    str(tmp_path / "src_pca_fast_Scene_OrthoCam.nbtf")]
    assert all(r[r.index("--focus") + 1] == s.focus_path and r[r.index("--preset") + 1] == "fast" for r in runs)
    assert s.asset_path == runs[0][4] and s.fallback_asset_path == runs[1][4], s.status
    assert "and its PCA fallback" in s.status
