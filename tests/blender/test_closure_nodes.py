"""The closure node group (SVM: GPU Cycles, Cycles without OSL, EEVEE) equals its numpy twin, and one material
picks its back end by itself.

Scene (tests/bpy_scene.py): 8 x 8 texels on a 2 m plane, an orthographic camera, 1 sample, a sun of angle 0,
black world, no bounces. Under SVM a pixel is ``E * f_cos`` of ``trainer.core.closure_tables.reflectance`` (the
tables read bilinearly, Cycles' Diffuse and GGX Glossy closures; their numpy twins are tested against Cycles
in test_closure_parity.py). Tolerance 2e-3 relative, as for the OSL shader.
"""

from __future__ import annotations

import functools
import math

import bpy_scene as bs
import numpy as np
import pytest
from lobe_assets import with_lobes

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

REL = 2e-3
ABS = 1e-5
JUMP = 1e-3   # view continuity: a step's change between neighbouring pixels (log luminance)
_assert_close = functools.partial(bs.assert_close, rel=REL, abs_=ABS)


@pytest.fixture(scope="module")
def tables_mod():
    return bs.load("trainer.core.closure_tables")


def lobe_asset(mods, seed=3, uniform=False, **kw):
    asset = bs.random_asset(8, latent_dim=6, hidden=(16, 16), seed=seed, uniform=uniform)
    return with_lobes(asset, mods[1], seed=seed, **kw)


def node_reference(ct, asset, wi, wo, e=1.0, mirror_u=False, mirror_v=False):
    """numpy node-group radiance (H, W, 3) for world directions over the plane (mirroring as in
    test_closure_material.reference)."""
    h, w = asset.latents.shape[:2]
    idx = np.arange(h * w).reshape(h, w)
    wi, wo = np.array(wi, float), np.array(wo, float)
    if mirror_u:
        idx = idx[:, ::-1]
        wi[0], wo[0] = -wi[0], -wo[0]
    if mirror_v:
        idx = idx[::-1]
        wi[1], wo[1] = -wi[1], -wo[1]
    f = ct.reflectance(asset.closure_tables, wi, wo, texels=idx.ravel())
    return (f * e).reshape(h, w, 3)


def lobe_reference(mods, asset, wi, wo, e=1.0):
    h, w, k = asset.latents.shape
    f = mods[1].evaluate(asset.lobe_decoder, asset.latents.reshape(-1, k), asset.whitening.mean.reshape(-1, 3),
                         wi, wo)
    return (f * e).reshape(h, w, 3)


def _svm(scene):
    scene.cycles.shading_system = False
    return scene


@pytest.mark.parametrize("theta_i,phi_i", [(0.0, 0.0), (40.0, 30.0), (75.0, -120.0)])
def test_node_group_render_equals_its_numpy_twin(mods, tables_mod, tmp_path, theta_i, phi_i):
    material, _ = mods
    asset = lobe_asset(mods)
    scene, plane, _ = bs.reset_scene(8)
    mat, wi = bs.build_under_sun(material, asset, scene, plane, theta_i, phi_i, strength=2.0)
    assert mat["nbtf_mode"] == "closure"
    img = bs.render_rgb(_svm(scene), tmp_path)
    ref = node_reference(tables_mod, asset, wi, [0.0, 0.0, 1.0], 2.0)
    _assert_close(img, ref)
    assert np.max(ref) > 1e-3


@pytest.mark.parametrize("clusters,rank,interpolation", [(1, 4, "Closest"), (7, 2, "Closest"), (16, 1, "Closest"),
                                                        (16, 1, "Linear")])
def test_node_group_reads_one_table_set_or_an_atlas_of_clusters(mods, tables_mod, tmp_path, clusters, rank,
                                                                interpolation):
    """One cluster of rank 4 (the tables of the previous version: one image a table, ramps = 3's last quad of
    one scalar packed into one image); 7 clusters of rank 2 (atlases of 3 x 3 tiles, two empty, that quad
    packed into one; the factors t_k in the mean maps' free lanes, each texel's tile centre in a map of its
    own: one free lane is left); 16 of rank 1, the tile centre in the mean maps' free lanes when they are read
    Closest, in a map of its own, read Closest, when they are read Linear. The render equals the twin."""
    material, _ = mods
    asset = lobe_asset(mods, seed=8, clusters=clusters, rank=rank)
    tables = asset.closure_tables
    assert (tables.n_clusters, tables.rank) == (clusters, rank)
    scene, plane, _ = bs.reset_scene(8)
    mat, wi = bs.build_under_sun(material, asset, scene, plane, 35.0, 70.0, strength=2.0,
                                 interpolation=interpolation)
    group = next(n.node_tree for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup")
    names = {n.image.name.rsplit(" ", 1)[-1] for n in group.nodes if n.bl_idname == "ShaderNodeTexImage"}
    assert ("closure_tile" in names) == (clusters > 1 and (rank > 1 or interpolation == "Linear"))
    assert any(name.startswith("closure_basis_p_") for name in names) == (rank > 1)
    _assert_close(bs.render_rgb(_svm(scene), tmp_path), node_reference(tables_mod, asset, wi, [0.0, 0.0, 1.0], 2.0))


def test_node_group_does_its_vector_arithmetic_with_mix_nodes(mods):
    """A Vector Math node costs 3-5 Mix nodes under SVM (benchmarks/bench_svm_nodes.py), so the group keeps
    only the frame's cross product, which Mix nodes cannot do, and the turned GGX tangent's Add, which Cycles
    folds away with Rotation 0 (no colour clamps: the closures clamp); the dot products are non-uniform Mixes
    read as floats (the mean of the components, Nodes.third_dot), no Separate XYZ; the view fade scales the
    colours, no Mix Shader."""
    material, _ = mods
    asset = lobe_asset(mods)
    scene, plane, _ = bs.reset_scene(8)
    mat = material.build_material(asset, plane)
    group = next(n.node_tree for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup")
    ops = {n.name: n.operation for n in group.nodes if n.bl_idname == "ShaderNodeVectorMath"}
    assert sorted(ops.values()) == ["ADD", "CROSS_PRODUCT"]
    add = next(n for n in group.nodes if n.bl_idname == "ShaderNodeVectorMath" and n.operation == "ADD")
    assert [link.to_socket.name for link in add.outputs[0].links] == ["Tangent"]
    # the view's three coordinates and the handedness test: products read straight into Math nodes
    products = [n for n in group.nodes if n.bl_idname == "ShaderNodeMix" and n.factor_mode == "NON_UNIFORM"]
    assert len(products) == 4
    assert all(link.to_node.bl_idname == "ShaderNodeMath" for n in products for link in n.outputs[1].links)
    assert not any(n.bl_idname == "ShaderNodeMixShader" for n in group.nodes)
    assert sum(n.bl_idname == "ShaderNodeMix" for n in group.nodes) > 4 * asset.closure_tables.rank


@pytest.mark.parametrize("theta_o,phi_o", [(30.0, 200.0), (52.0, 10.0), (80.0, -70.0)])
def test_node_group_follows_the_view_between_grid_points(mods, tables_mod, tmp_path, theta_o, phi_o):
    """Tilted views that fall between the 9 x 9 grid's points: the bilinear table read, in the tangent frame."""
    material, _ = mods
    asset = lobe_asset(mods, seed=6, uniform=True)
    scene, plane, wo = bs.tilted_view_scene(theta_o, phi_o)
    wi = bs.direction(40.0, 120.0)
    bs.add_sun(scene, wi, strength=1.0)
    material.build_material(asset, plane, uv_scale=1.0)
    ref = node_reference(tables_mod, asset, wi, wo)
    _assert_close(bs.render_rgb(_svm(scene), tmp_path), ref)
    assert not np.allclose(ref, node_reference(tables_mod, asset, wi, [0.0, 0.0, 1.0]), rtol=1e-2)


def test_node_group_clamps_colours_that_dip_below_zero(mods, tables_mod, tmp_path):
    """Where a factorized colour dips below 0 the closure takes it as 0, as the twin (closure_tables.
    closure_inputs) does: the group has no clamp nodes, Cycles clamps closure weights itself (bsdf_alloc). The
    red channel of every colour lowered on half the texels (green and blue keep the closures' weights
    positive), so those add no negative red light."""
    material, _ = mods
    asset = lobe_asset(mods, seed=4)
    tables = asset.closure_tables
    mean = tables.mean.copy()
    for i in tables.layout.colour_indices()[::3]:
        mean[::2, :, i] -= 2.0 * np.abs(mean[..., i]).max()
    tables.mean = mean
    scene, plane, _ = bs.reset_scene(8)
    mat, wi = bs.build_under_sun(material, asset, scene, plane, 30.0, 40.0, strength=2.0)
    unclamped = tables_mod.lookup(tables, [0.0, 0.0, 1.0])[:, tables.layout.colour_indices()]
    assert unclamped.min() < -0.1                       # the colours do dip below 0
    img = bs.render_rgb(_svm(scene), tmp_path)
    _assert_close(img, node_reference(tables_mod, asset, wi, [0.0, 0.0, 1.0], 2.0))
    assert img.min() >= 0.0


def test_node_group_mirrors_with_the_uv_map_and_on_back_faces(mods, tables_mod, tmp_path):
    material, _ = mods
    asset = lobe_asset(mods, seed=7)
    wi = bs.direction(55.0, 20.0)
    scene, plane, _ = bs.reset_scene(8)
    for loop in plane.data.uv_layers.active.data:
        loop.uv = (1.0 - loop.uv[0], loop.uv[1])
    bs.add_sun(scene, wi, strength=1.0)
    material.build_material(asset, plane)
    ref = node_reference(tables_mod, asset, wi, [0, 0, 1], mirror_u=True)
    _assert_close(bs.render_rgb(_svm(scene), tmp_path, "u"), ref)
    turned = node_reference(tables_mod, asset, [wi[0], -wi[1], wi[2]], [0, 0, 1], mirror_u=True)
    assert np.max(np.abs(turned - ref)) > 10 * REL * np.max(np.abs(ref))

    scene, plane, _ = bs.reset_scene(8)
    plane.rotation_euler = (math.pi, 0.0, 0.0)   # the back faces the camera; +v runs along world -y
    bs.add_sun(scene, wi, strength=1.0)
    material.build_material(asset, plane)
    ref = node_reference(tables_mod, asset, wi, [0, 0, 1], mirror_v=True)
    _assert_close(bs.render_rgb(_svm(scene), tmp_path, "b"), ref)

    scene, plane, _ = bs.reset_scene(8)
    plane.scale = (-1.0, 1.0, 1.0)               # mirrored in world x: texel columns reversed, +u along world -x
    bs.add_sun(scene, wi, strength=1.0)
    material.build_material(asset, plane)
    ref = node_reference(tables_mod, asset, wi, [0, 0, 1], mirror_u=True)
    _assert_close(bs.render_rgb(_svm(scene), tmp_path, "s"), ref)


def test_rotation_turns_the_node_group_like_the_shader(mods, tables_mod, tmp_path):
    """Rotation 90 degrees: the shader's frame x is t cos r - b sin r = world -y, so a light at world phi is at
    phi + 90 degrees in the frame, in both back ends (uniform texels: only the frame is compared)."""
    material, _ = mods
    asset = lobe_asset(mods, seed=8, uniform=True)
    scene, plane, _ = bs.reset_scene(8)
    wi = bs.direction(50.0, 30.0)
    bs.add_sun(scene, wi, strength=1.0)
    material.build_material(asset, plane, rotation=math.pi / 2)
    ref = node_reference(tables_mod, asset, bs.direction(50.0, 120.0), [0, 0, 1])
    _assert_close(bs.render_rgb(_svm(scene), tmp_path), ref)
    scene.cycles.shading_system = True
    _assert_close(bs.render_rgb(scene, tmp_path, "osl"), lobe_reference(mods, asset, bs.direction(50.0, 120.0),
                                                                         [0, 0, 1]))
    assert not np.allclose(ref, node_reference(tables_mod, asset, wi, [0, 0, 1]), rtol=1e-2)


def test_one_material_renders_osl_closures_under_osl_and_the_node_group_without(mods, tables_mod, tmp_path):
    """No rebuild, no click: the script's IsOSL output picks the back end; the manual switch forces the group."""
    material, _ = mods
    asset = lobe_asset(mods, seed=4)
    scene, plane, _ = bs.reset_scene(8)
    wi = bs.direction(35.0, 60.0)
    bs.add_sun(scene, wi, strength=1.5)
    mat = material.build_material(asset, plane)
    osl_ref = lobe_reference(mods, asset, wi, [0, 0, 1], 1.5)
    node_ref = node_reference(tables_mod, asset, wi, [0, 0, 1], 1.5)
    assert np.max(np.abs(osl_ref - node_ref)) > 10 * REL * np.max(osl_ref)   # the two back ends differ here
    scene.cycles.shading_system = True
    _assert_close(bs.render_rgb(scene, tmp_path, "osl"), osl_ref)
    scene.cycles.shading_system = False
    _assert_close(bs.render_rgb(scene, tmp_path, "svm"), node_ref)
    material.set_representation(mat, 1.0)   # Representation: PCA / node group, under OSL too
    scene.cycles.shading_system = True
    _assert_close(bs.render_rgb(scene, tmp_path, "forced"), node_ref)
    material.set_representation(mat, 0.0)
    _assert_close(bs.render_rgb(scene, tmp_path, "back"), osl_ref)


def test_asset_without_tables_is_refused_with_the_command_to_run(mods):
    material, _ = mods
    asset = lobe_asset(mods, seed=2, tables=False)
    scene, plane, _ = bs.reset_scene(8)
    before = (len(scene.objects), [m.name for m in plane.data.materials])
    with pytest.raises(material.MaterialError, match=r"holds no closure tables.*re-export the asset.*"
                                                     r"python -m trainer tables"):
        material.build_material(asset, plane)
    assert (len(scene.objects), [m.name for m in plane.data.materials]) == before
    # tables an older version wrote (the reader leaves them out, trainer.core.asset_files): said so, same command
    asset.manifest.setdefault("files", {})["closure_tables"] = {"file": "closure_tables.npz", "views": 9}
    with pytest.raises(material.MaterialError, match=r"closure tables of an older version.*re-export the asset"):
        material.build_material(asset, plane)
    assert (len(scene.objects), [m.name for m in plane.data.materials]) == before


def test_build_turns_osl_on_only_where_it_runs(mods, monkeypatch):
    material, _ = mods
    asset = lobe_asset(mods, seed=2)
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False
    scene.cycles.device = "GPU"
    monkeypatch.setattr(material, "osl_runs_on", lambda s: False)   # e.g. CUDA, HIP, Metal, oneAPI
    material.build_material(asset, plane)
    assert scene.cycles.shading_system is False
    monkeypatch.setattr(material, "osl_runs_on", lambda s: True)    # the CPU, or OptiX
    material.build_material(asset, plane)
    assert scene.cycles.shading_system is True
    scene.cycles.device = "CPU"
    monkeypatch.undo()
    assert material.osl_runs_on(scene) is True


def test_panel_representation_switches_the_closure_material_live(mods, tables_mod, tmp_path):
    """Through the operators: Build gives one closure material; Representation PCA shows its node group at once
    (no rebuild), and a rebuild with PCA keeps closure mode with the switch on."""
    import addon_env
    import bpy

    material, _ = mods
    asset = lobe_asset(mods, seed=9)
    path = bs.load("trainer.core.asset").write_asset(asset, tmp_path / "ops.nbtf")
    scene, plane, _ = bs.reset_scene(8)
    wi = bs.direction(30.0, 40.0)
    bs.add_sun(scene, wi, strength=1.0)
    addon_env.register()
    addon_env.enable_preferences()
    bpy.context.view_layer.objects.active = plane
    assert bpy.ops.nbtf.load_asset(filepath=str(path / "manifest.json")) == {"FINISHED"}
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    mat = plane.active_material
    assert mat["nbtf_mode"] == "closure" and mat[material.SWITCH_PROP] == 0.0
    assert "Cycles OSL" in mat.nbtf.status
    names = sorted(n.name for n in mat.node_tree.nodes)
    mat.nbtf.representation = "PCA"
    assert mat[material.SWITCH_PROP] == 1.0 and sorted(n.name for n in mat.node_tree.nodes) == names
    _assert_close(bs.render_rgb(scene, tmp_path, "pca"), node_reference(tables_mod, asset, wi, [0, 0, 1]))
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    mat = plane.active_material
    assert mat["nbtf_mode"] == "closure" and mat[material.SWITCH_PROP] == 1.0
    mat.nbtf.representation = "NEURAL"
    _assert_close(bs.render_rgb(scene, tmp_path, "osl"), lobe_reference(mods, asset, wi, [0, 0, 1]))


def test_view_lookups_are_continuous_along_a_row_seen_in_perspective(mods, tmp_path):
    """A perspective camera 0.25 m above uniform texels, a 96 px row seeing them from -60 to +60 degrees: the
    view's grid index sweeps 9 cells. The node group's row (log luminance) has no jump at a cell boundary:
    each step between neighbouring pixels is within JUMP of the mean of the steps beside it. Measured: 0.0002
    with the bilinear reads; with the tables read at the nearest grid view, 0.003 at the cell boundaries."""
    import bpy

    material, _ = mods
    asset = lobe_asset(mods, seed=6, uniform=True)
    scene, plane, cam = bs.reset_scene(96)
    scene.render.resolution_y = 4
    cam.data.type = "PERSP"
    cam.data.sensor_fit = "HORIZONTAL"
    cam.data.lens = 18.0 / math.tan(math.radians(60.0))   # 36 mm sensor: +-60 degrees across the row
    cam.location = (0.0, 0.0, 0.25)
    bs.add_sun(scene, bs.direction(30.0, 0.0), strength=2.0)   # the GGX highlight inside the row's views
    material.build_material(asset, plane)
    assert bpy.data.node_groups[f"NBTF {asset.name} Closures (nodes)"]
    lum = bs.render_rgb(_svm(scene), tmp_path).mean(axis=-1).astype(np.float64)
    assert np.all(lum > 0.0) and np.all(lum.max(axis=1) / lum.min(axis=1) > 1.1)   # the BTF changes with view
    step = np.diff(np.log(lum), axis=1)
    bend = np.abs(step[:, 1:-1] - 0.5 * (step[:, :-2] + step[:, 2:]))
    assert bend.max() <= JUMP, f"largest step change {bend.max():.4f} at {np.unravel_index(bend.argmax(), bend.shape)}"
