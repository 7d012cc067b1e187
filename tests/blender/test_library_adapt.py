"""Library materials are self-contained and adapt; the live real-world tile size (issue 15, items 3 and 4).

* Save to Library embeds the asset; in a fresh factory file a copy appended onto a UV sphere (as an Asset
  Browser drop with the Append import method) renders like the material built on the sphere directly, with
  the ``.nbtf`` folder moved away.
* Exact key-light materials rebind their drivers to the new scene's lights; Update Lights works without
  the folder.
* Catalogs from tags, no silent overwrite, a rendered preview.
* Tile Size changes every kind of material's mapping at once (closure, emission OSL, PCA group, both).
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import addon_env  # noqa: E402
import bpy_scene as bs  # noqa: E402
from lobe_assets import with_lobes  # noqa: E402

TEXEL_MM = 100.0     # 8 texels: a 0.8 m tile, a few repeats on a 1 m sphere at 48 px
RES = 48


@pytest.fixture(scope="module")
def asset_dir(tmp_path_factory):
    """A closure-capable neural asset folder (random decoder and lobes, 100 mm texels) and a PCA twin."""
    base = tmp_path_factory.mktemp("adapt_asset")
    asset = with_lobes(bs.random_asset(8, latent_dim=6, hidden=(16, 16), seed=5, name="tweed",
                                       texel_size_mm=TEXEL_MM), bs.load("trainer.core.lobes"), seed=5, ramps=1)
    write = bs.load("trainer.core.asset").write_asset
    pca = bs.random_pca_asset(8, k=4, seed=2)
    pca.name, pca.texel_size_mm = "tweed pca", TEXEL_MM
    return write(asset, base / "tweed.nbtf"), write(pca, base / "tweed_pca.nbtf")


def _cycles(scene, samples: int = 8) -> None:
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.use_denoising = False
    scene.cycles.seed = 0
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 2
    scene.render.resolution_x = scene.render.resolution_y = RES
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = True


def factory_sphere(library_dir):
    """Blender's factory startup file (camera, point light, grey world) with a UV sphere for the cube."""
    bpy.ops.wm.read_factory_settings(use_empty=False)
    addon_env.register()
    addon_env.enable_preferences(library_path=str(library_dir))
    bpy.data.objects.remove(bpy.data.objects["Cube"])
    bpy.ops.mesh.primitive_uv_sphere_add(radius=1.0)
    scene = bpy.context.scene
    _cycles(scene)
    scene.camera.data.lens = 100.0                         # the sphere fills more of the 48 px frame
    return scene, bpy.context.active_object


def source_plane(library_dir, asset_path, mode="CLOSURE", light="sun"):
    """bpy_scene's 2 m plane scene with a light; the asset built on the plane in ``mode``."""
    addon_env.register()
    scene, plane, _cam = bs.reset_scene(resolution=RES)
    if light == "sun":
        bs.add_sun(scene, (0.5, 0.0, 0.866), strength=2.0)
    addon_env.enable_preferences(library_path=str(library_dir))
    assert bpy.ops.nbtf.load_asset(filepath=str(asset_path)) == {"FINISHED"}
    plane.active_material.nbtf.lighting_mode = mode
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    return scene, plane, plane.active_material


def render(scene, tmp_path, name):
    ch = bs.render(scene, str(tmp_path / f"{name}.exr"))
    return bs.rgb(ch), ch["A"]


def relative_rmse(img, ref, mask) -> float:
    return float(np.sqrt(np.mean((img[mask] - ref[mask]) ** 2)) / np.sqrt(np.mean(ref[mask] ** 2)))


def append_as_drop(blend, name):
    """What the Asset Browser's drop does with the Append import method: a local copy, asset data cleared."""
    assert bpy.ops.wm.append(directory=f"{blend}/Material/", filename=name, clear_asset_data=True) == {"FINISHED"}
    return bpy.data.materials[name]


# -- acceptance: a library material on a UV sphere in a fresh factory file ------------------------------
def test_library_material_renders_like_a_direct_build_on_a_sphere(asset_dir, library_dir, tmp_path):
    neural, _pca = asset_dir
    source_plane(library_dir, neural)
    assert bpy.ops.nbtf.save_to_library(tags="Tweed") == {"FINISHED"}
    blend = library_dir / "NBTF_tweed.blend"
    lib = addon_env.submodule("blender_addon.library")
    assert lib.ensure_asset_library(str(library_dir)).import_method == "APPEND"   # a drop is editable

    scene, sphere = factory_sphere(library_dir)            # built directly on the sphere
    assert bpy.ops.nbtf.load_asset(filepath=str(neural)) == {"FINISHED"}
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    direct_scale = addon_env.submodule("blender_addon.material").mapping_scales(sphere.active_material)
    ref, alpha = render(scene, tmp_path, "direct")

    scene, sphere = factory_sphere(library_dir)            # dropped from the library, the folder moved away
    moved = tmp_path / "moved.nbtf"
    shutil.move(str(neural), str(moved))
    try:
        mat = append_as_drop(blend, "NBTF tweed")
        assert mat.library is None                         # local, editable
        sphere.data.materials.append(mat)
        bpy.context.view_layer.update()                    # the depsgraph handler adapts the drop
        assert lib.PENDING_PROP not in mat and mat.asset_data is None and not mat.use_fake_user
        scales = addon_env.submodule("blender_addon.material").mapping_scales(mat)
        np.testing.assert_allclose(scales, direct_scale, rtol=1e-5)   # rescaled to the sphere, not the plane
        img, _a = render(scene, tmp_path, "dropped")
    finally:
        shutil.move(str(moved), str(neural))
    mask = alpha > 0.5
    assert mask.sum() > 200 and ref[mask].max() > 0
    err = relative_rmse(img, ref, mask)
    print(f"relative RMSE dropped vs direct: {err:.4f} over {int(mask.sum())} px")
    assert err <= 0.05


def test_key_light_material_rebinds_its_drivers_to_the_new_scene(asset_dir, library_dir, tmp_path):
    neural, _pca = asset_dir
    source_plane(library_dir, neural, mode="KEY_LIGHTS")
    assert bpy.ops.nbtf.save_to_library() == {"FINISHED"}
    blend = library_dir / "NBTF_tweed.blend"

    scene, sphere = factory_sphere(library_dir)            # its light is the factory point light "Light"
    moved = tmp_path / "moved.nbtf"
    shutil.move(str(neural), str(moved))
    try:
        assert bpy.ops.nbtf.apply_from_library(filepath=str(blend), material_name="NBTF tweed") == {"FINISHED"}
        mat = sphere.active_material
        assert mat.name == "NBTF tweed" and mat["nbtf_mode"] == "key_lights"
        assert list(mat["nbtf_lights"]) == ["Light"]
        drivers = mat.node_tree.animation_data.drivers
        targets = {t.id for d in drivers for v in d.driver.variables for t in v.targets if t.id is not None}
        assert bpy.data.objects["Light"] in targets or bpy.data.lights["Light"] in targets
        assert all(t.name == "Light" for t in targets if t != mat)   # no reference to the source scene's sun
        light = bpy.data.objects["Light"]
        assert sphere.name in light.light_linking.receiver_collection.objects   # excluded: the shader lights it
        lit, alpha = render(scene, tmp_path, "key")
        assert lit[alpha > 0.5].max() > 0
        light.location = (-4.0, -1.0, 5.9)                 # the drivers follow this scene's light
        bpy.context.view_layer.update()
        moved_light, _a = render(scene, tmp_path, "key_moved")
        assert np.abs(moved_light - lit).max() > 1e-3
        assert bpy.ops.nbtf.update_lights() == {"FINISHED"}   # the embedded asset: no .nbtf folder needed
        assert "Lights updated" in mat.nbtf.status
    finally:
        shutil.move(str(moved), str(neural))


# -- catalogs, overwrite, preview -----------------------------------------------------------------------
def _catalogs(library_dir) -> dict:
    lib = addon_env.submodule("blender_addon.library")
    return lib.read_catalogs(str(library_dir))[1]


def _catalog_id(blend, name) -> str:
    with bpy.data.libraries.load(str(blend), link=True, assets_only=True) as (_from, data_to):
        data_to.materials = [name]
    mat = data_to.materials[0]
    cat = mat.asset_data.catalog_id
    tags = [t.name for t in mat.asset_data.tags]
    bpy.data.libraries.remove(mat.library)
    return cat, tags


def test_catalogs_from_tags(asset_dir, library_dir):
    neural, _pca = asset_dir
    source_plane(library_dir, neural)
    assert bpy.ops.nbtf.save_to_library(tags="Tweed, Wool", render_preview=False) == {"FINISHED"}
    cats = _catalogs(library_dir)
    assert set(cats) == {"Neural BTF", "Neural BTF/Tweed"}
    cat, tags = _catalog_id(library_dir / "NBTF_tweed.blend", "NBTF tweed")
    assert cat == cats["Neural BTF/Tweed"]
    assert tags == ["Neural BTF", "Closures", "Tweed", "Wool"]
    # no tag: the lighting mode names the catalog; the same catalog is reused, not repeated
    assert bpy.ops.nbtf.save_to_library(asset_name="Plain", render_preview=False) == {"FINISHED"}
    assert bpy.ops.nbtf.save_to_library(asset_name="Plain 2", render_preview=False) == {"FINISHED"}
    cats = _catalogs(library_dir)
    assert set(cats) == {"Neural BTF", "Neural BTF/Tweed", "Neural BTF/Closures"}
    text = (library_dir / "blender_assets.cats.txt").read_text()
    assert text.count(":Neural BTF/Closures:") == 1 and "VERSION 1" in text
    assert _catalog_id(library_dir / "Plain_2.blend", "Plain 2")[0] == cats["Neural BTF/Closures"]
    # a broken catalog file: a clear error naming it, and nothing written
    (library_dir / "blender_assets.cats.txt").write_text("VERSION 1\nnot a catalog line\n")
    with pytest.raises(RuntimeError, match=r"blender_assets\.cats\.txt: line 2 is not 'UUID:catalog/path"):
        bpy.ops.nbtf.save_to_library(asset_name="Third", render_preview=False)
    assert not (library_dir / "Third.blend").exists()


def test_saving_under_a_taken_name_asks_renames_or_replaces(asset_dir, library_dir):
    neural, _pca = asset_dir
    _scene, _plane, mat = source_plane(library_dir, neural)
    assert bpy.ops.nbtf.save_to_library(render_preview=False) == {"FINISHED"}
    blend = library_dir / "NBTF_tweed.blend"
    before = blend.read_bytes()
    with pytest.raises(RuntimeError, match="NBTF_tweed.blend: already in the library"):
        bpy.ops.nbtf.save_to_library(render_preview=False)
    assert blend.read_bytes() == before and sorted(p.name for p in library_dir.glob("*.blend")) == [blend.name]
    assert bpy.ops.nbtf.save_to_library(if_exists="RENAME", render_preview=False) == {"FINISHED"}
    assert (library_dir / "NBTF_tweed_2.blend").is_file() and blend.read_bytes() == before
    lib = addon_env.submodule("blender_addon.library")
    assert ("NBTF tweed 2" in [n for _p, n in lib.list_entries(str(library_dir))])
    mat.nbtf.tile_size = 0.4
    assert bpy.ops.nbtf.save_to_library(if_exists="REPLACE", render_preview=False) == {"FINISHED"}
    assert blend.read_bytes() != before
    assert len(list(library_dir.glob("*.blend"))) == 2 and not list(library_dir.glob("*.tmp*"))   # no temp left


def test_preview_is_a_rendered_shader_ball(asset_dir, library_dir):
    neural, _pca = asset_dir
    source_plane(library_dir, neural)
    assert bpy.ops.nbtf.save_to_library() == {"FINISHED"}
    bpy.ops.wm.open_mainfile(filepath=str(library_dir / "NBTF_tweed.blend"), load_ui=False)
    m = bpy.data.materials["NBTF tweed"]
    assert m.asset_data is not None and "nbtf_library_pending" in m   # rendering it left the asset an asset
    n = m.preview.image_size[0]
    assert tuple(m.preview.image_size) == (n, n) and n >= 64
    px = np.empty(n * n * 4, np.float32)
    m.preview.image_pixels_float.foreach_get(px)
    px = px.reshape(n, n, 4)[..., :3]
    corners = np.concatenate([px[:4, :4], px[:4, -4:], px[-4:, :4], px[-4:, -4:]]).reshape(-1, 3)
    centre = px[n // 2 - 8:n // 2 + 8, n // 2 - 8:n // 2 + 8].reshape(-1, 3)
    assert np.ptp(corners, axis=0).max() < 0.02           # the background around the ball: one flat colour
    assert np.abs(centre.mean(0) - corners.mean(0)).max() > 0.05   # the ball is not the background
    assert centre.std(0).max() > 0.01                     # shaded, not a flat swatch
    hue = (centre[:, 0] - centre[:, 2]) / (centre.sum(1) + 1e-3)
    assert hue.std() > 0.06                               # textured (its UVs read the maps): 0.04 untextured
    assert not bpy.data.scenes.get("NBTF Preview") and not bpy.data.objects   # nothing of the render was saved


# -- the live tile size ------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["closure", "emission", "pca", "both"])
def test_tile_size_changes_the_mapping_at_once(asset_dir, kind):
    material = addon_env.submodule("blender_addon.material")
    read = addon_env.submodule("trainer.core.asset").read_asset
    addon_env.register()
    scene, plane, _cam = bs.reset_scene(resolution=8)
    sun = bs.add_sun(scene, (0.5, 0.0, 0.866), strength=2.0)
    neural, pca = (read(p) for p in asset_dir)
    args = {"closure": dict(mode="closure"), "emission": dict(mode="key_lights", lights=[sun]),
            "pca": dict(mode="key_lights", lights=[sun], representation="pca"),
            "both": dict(mode="key_lights", lights=[sun], fallback_asset=pca)}[kind]
    mat = material.build_material(pca if kind == "pca" else neural, plane, **args)
    scales = material.mapping_scales(mat)
    assert len(scales) == {"closure": 1, "emission": 1, "pca": 1, "both": 2}[kind]
    # the 2 m plane (UV 0..1), 0.8 m tiles: 2.5 repeats
    np.testing.assert_allclose(scales, [(2.5, 2.5)] * len(scales), rtol=1e-5)
    assert mat.nbtf.tile_size == pytest.approx(0.8)
    nodes = [n.as_pointer() for n in mat.node_tree.nodes]
    mat.nbtf.tile_size = 0.25
    np.testing.assert_allclose(material.mapping_scales(mat), [(8.0, 8.0)] * len(scales), rtol=1e-5)
    assert [n.as_pointer() for n in mat.node_tree.nodes] == nodes   # no rebuild
    if kind in ("pca", "both"):   # the PCA group's own Mapping reads the group node's scale
        group = next(n for n in mat.node_tree.nodes if n.type == "GROUP" and "UV Scale" in n.inputs).node_tree
        mapping = next(n for n in group.nodes if n.type == "MAPPING")
        assert mapping.inputs["Scale"].is_linked


def test_tile_size_changes_the_render_like_a_build_at_that_size(asset_dir, tmp_path):
    material = addon_env.submodule("blender_addon.material")
    read = addon_env.submodule("trainer.core.asset").read_asset
    addon_env.register()
    scene, plane, _cam = bs.reset_scene(resolution=16)
    bs.add_sun(scene, (0.5, 0.0, 0.866), strength=2.0)
    asset = read(asset_dir[0])
    mat = material.build_material(asset, plane, mode="closure")
    before = bs.render_rgb(scene, tmp_path, "before")
    mat.nbtf.tile_size = 0.5                               # live: 4 repeats on the 2 m plane
    live = bs.render_rgb(scene, tmp_path, "live")
    assert np.abs(live - before).max() > 1e-2
    material.build_material(asset, plane, mode="closure", uv_scale=4.0)
    rebuilt = bs.render_rgb(scene, tmp_path, "rebuilt")
    np.testing.assert_allclose(live, rebuilt, rtol=1e-5, atol=1e-6)


def test_the_embedded_sample_has_a_visible_physical_size():
    operators = addon_env.submodule("blender_addon.operators")
    synth = addon_env.submodule("trainer.synth")
    assert operators.SYNTHETIC_TEXEL_MM == synth.SAMPLE_TEXEL_MM
    tile_mm = operators.SYNTHETIC_SIZE * operators.SYNTHETIC_TEXEL_MM
    assert 20.0 <= tile_mm <= 100.0                        # a few cm: tens of repeats on the default 2 m cube
    thread_mm = synth.DEFAULTS["fabric"]["thread_texels"] * operators.SYNTHETIC_TEXEL_MM
    assert thread_mm * 500 / 2000 >= 1.5                    # a thread spans pixels when the cube face is ~500 px


def test_a_bad_embedded_asset_is_a_clear_error():
    import io
    import zipfile
    lib = addon_env.submodule("blender_addon.library")
    addon_env.register()
    mat = bpy.data.materials.new("Broken")
    assert lib.embedded_asset(mat) is None                 # carries none: the caller reads the folder
    mat[lib.EMBED_PROPS[False]] = b"not a zip"
    with pytest.raises(lib.LibraryError, match="material 'Broken' .*not a readable zip"):
        lib.embedded_asset(mat)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("../manifest.json", "{}")
    del mat[lib.EMBED_PROPS[False]]   # (Blender keeps a bytes property's old length when it is reassigned)
    mat[lib.EMBED_PROPS[False]] = buf.getvalue()
    with pytest.raises(lib.LibraryError, match=r"entry '\.\./manifest\.json' is not a plain file name"):
        lib.embedded_asset(mat)
    bpy.data.materials.remove(mat)


def test_resaving_an_applied_library_material_keeps_it_self_contained(asset_dir, library_dir, tmp_path):
    neural, _pca = asset_dir
    lib = addon_env.submodule("blender_addon.library")
    source_plane(library_dir, neural)
    assert bpy.ops.nbtf.save_to_library(render_preview=False) == {"FINISHED"}
    blend = library_dir / "NBTF_tweed.blend"
    _scene, sphere = factory_sphere(library_dir)
    assert bpy.ops.nbtf.apply_from_library(filepath=str(blend), material_name="NBTF tweed") == {"FINISHED"}
    assert bpy.ops.nbtf.save_to_library(if_exists="REPLACE", render_preview=False) == {"FINISHED"}  # folder there
    moved = tmp_path / "moved.nbtf"
    shutil.move(str(neural), str(moved))
    try:   # and again with the folder gone: the copy it carries is kept
        assert bpy.ops.nbtf.save_to_library(asset_name="Tweed again", render_preview=False) == {"FINISHED"}
    finally:
        shutil.move(str(moved), str(neural))
    for path, name in ((blend, "NBTF tweed"), (library_dir / "Tweed_again.blend", "Tweed again")):
        mat = lib.append_material(str(path), name)
        asset = lib.embedded_asset(mat)
        assert asset.name == "tweed" and asset.texel_size_mm == TEXEL_MM and asset.lobe_decoder is not None
