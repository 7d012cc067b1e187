"""Spot lights in the PCA fallback node group (SVM, no OSL): a point light times Cycles' spot cone.

Same scene and tolerances as tests/blender/test_cycles_parity.py (8 x 8 texels on a 2 m plane, orthographic
camera, 1 sample, 0.01 px filter): the render equals the numpy twin of the node group
(``pca_nodes.grid_reference`` at the light and view directions) times the point irradiance
``P / (4 pi d^2)`` times the spot factor of the light model (``osl.lights.spot_attenuation``, the shader's
``nbtf_spot_attenuation``: full cone
angle ``spot_size``, smoothstep blend), within REL 5e-3 (the 0.01 px jitter of the shading
position, as the PCA point-light test) and ABS 1e-4 (the blend ramp).
"""

from __future__ import annotations

import functools
import math

import bpy_scene as bs
import numpy as np
import pytest

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

REL = 5e-3
ABS = 1e-4


_render = bs.render_rgb


_assert_close = functools.partial(bs.assert_close, rel=REL, abs_=ABS)


def _add_spot(scene, location, rotation=(0.0, 0.0, 0.0), power=60.0, size_deg=50.0, blend=0.5,
              color=(1.0, 1.0, 1.0), name="Spot"):
    import bpy

    obj = bs.add_light(scene, "SPOT", name, location, rotation, energy=power, color=color, shadow_soft_size=0.0,
                       spot_size=math.radians(size_deg), spot_blend=blend)
    bpy.context.view_layer.update()
    return obj


def _spot_expectation(pca_nodes, asset, spot, texels):
    """(reference (H, W, 3), spot factor (H, W)) of the node group under ``spot``."""
    grid, n = pca_nodes.basis_grid(asset)
    m = np.array(spot.matrix_world)
    pos, axis = m[:3, 3], -m[:3, 2]  # a spot shines along its local -Z
    to_light = pos - texels
    d2 = np.sum(to_light ** 2, axis=-1)
    atten = bs.load("osl.lights").spot_attenuation(-to_light, axis, spot.data.spot_size, spot.data.spot_blend)
    e = spot.data.energy * np.array(tuple(spot.data.color)) * (atten / (4 * math.pi * d2))[..., None]
    return pca_nodes.grid_reference(asset, grid, n, to_light, bs.WO_TOP) * e, atten


def test_spot_is_accepted_by_the_fallback(material, pca_nodes):
    asset = bs.random_pca_asset(8, k=4, seed=70)
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False
    spot = _add_spot(scene, (0.0, 0.0, 1.0))
    pca_nodes.check_lights([spot])  # no longer raises
    mat = material.build_material(asset, plane, representation="pca", mode="key_lights")
    node = mat.node_tree.nodes["NBTF PCA"]
    for sock in ("Light0Position", "Light0Color", "Light0SpotDirection", "Light0SpotSize", "Light0SpotBlend"):
        assert sock in node.inputs
    assert not any(nd.bl_idname == "ShaderNodeScript" for nd in mat.node_tree.nodes)
    assert mat["nbtf_lights"] == [spot.name]
    coll = spot.light_linking.receiver_collection  # Cycles does not add the spot a second time
    assert coll is not None and plane.name in coll.objects


@pytest.mark.parametrize("blend,mode", [(0.5, "key_lights"), (0.0, "key_lights"), (0.3, "key_closure")])
def test_pca_spot_matches_numpy(material, pca_nodes, tmp_path, blend, mode):
    recon = bs.load("trainer.core.reconstruct")
    asset = bs.random_pca_asset(8, k=4, seed=71)
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False  # SVM: the fallback must not need OSL
    # built under a spot pointing straight down; then moved, tilted and resized: the drivers follow
    spot = _add_spot(scene, (0.0, 0.0, 1.0), power=10.0, size_deg=90.0, blend=0.1)
    mat = material.build_material(asset, plane, mode=mode, representation="pca")
    spot.location = (0.3, -0.2, 1.4)
    spot.rotation_euler = (math.radians(12.0), math.radians(-8.0), math.radians(30.0))
    spot.data.spot_size = math.radians(55.0)
    spot.data.spot_blend = blend
    spot.data.energy = 60.0
    spot.data.color = (1.0, 0.8, 0.6)
    import bpy

    bpy.context.view_layer.update()
    node = mat.node_tree.nodes["NBTF PCA"]
    m = np.array(spot.matrix_world)
    np.testing.assert_allclose(tuple(node.inputs["Light0Position"].default_value), m[:3, 3], atol=1e-6)
    np.testing.assert_allclose(tuple(node.inputs["Light0SpotDirection"].default_value), -m[:3, 2], atol=1e-6)
    assert node.inputs["Light0SpotSize"].default_value == pytest.approx(math.radians(55.0), abs=1e-6)
    assert node.inputs["Light0SpotBlend"].default_value == pytest.approx(blend, abs=1e-6)
    np.testing.assert_allclose(tuple(node.inputs["Light0Color"].default_value)[:3], (60.0, 48.0, 36.0), rtol=1e-6)

    img = _render(scene, tmp_path)
    texels = bs.texel_centres(8, 8)
    if mode == "key_closure":
        # Cycles lights the diffuse closure with its own spot: only check it renders finite and is cut by the cone
        _, atten = _spot_expectation(pca_nodes, asset, spot, texels)
        assert np.all(np.isfinite(img)) and np.all(img >= 0.0)
        assert np.all(img[atten == 0.0] == 0.0) and np.any(img[atten > 0.0] > 0.0)
        return
    ref, atten = _spot_expectation(pca_nodes, asset, spot, texels)
    # the cone edge crosses the plane: pixels inside, (with blend) in the ramp, and outside
    assert 0 < np.count_nonzero(atten) < 64 and np.count_nonzero(atten == 1.0) > 0
    if blend > 0:
        assert np.any((atten > 0) & (atten < 1))
    assert np.any(ref[atten > 0] > 0)
    _assert_close(img, ref)
    # the node group is the numpy PCA reconstruction (in whitened log space, trainer.core.reconstruct.whitened)
    # at the four grid light directions around the direction to the light, blended bilinearly, then inverted
    # (bs.WO_TOP is a grid direction: the view lookup is exact)
    _, n = pca_nodes.basis_grid(asset)
    to_light = m[:3, 3] - texels
    ty, tx = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    y = 0.0
    for li, w in pca_nodes.bilinear_corners(to_light, n):
        wi_grid = pca_nodes.grid_directions(n)[li]
        y = y + w.reshape(-1, 1) * recon.whitened(asset, ty.ravel(), tx.ravel(), wi_grid.reshape(-1, 3),
                                                  bs.WO_TOP[None])
    numpy_pca = asset.whitening.inverse(y.reshape(8, 8, 1, 3))[:, :, 0].astype(np.float64)
    d2 = np.sum(to_light ** 2, axis=-1)
    e = 60.0 * np.array([1.0, 0.8, 0.6]) * (atten / (4 * math.pi * d2))[..., None]
    assert asset.cosine_included  # f_cos is the table itself: no cosine at the true direction to undo
    _assert_close(img, numpy_pca * e)


def test_spot_and_point_and_sun_together(material, pca_nodes, tmp_path):
    asset = bs.random_pca_asset(8, k=5, seed=72)
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False
    wi = bs.inverse_stereographic(0.25, -0.5)
    bs.add_sun(scene, wi, strength=1.5)
    bs.add_point(scene, (-0.4, 0.3, 1.3), power=25.0)
    spot = _add_spot(scene, (0.2, 0.1, 1.2), rotation=(math.radians(-15.0), 0.0, 0.0), power=40.0,
                     size_deg=45.0, blend=0.4)
    material.build_material(asset, plane, representation="pca", mode="key_lights")
    img = _render(scene, tmp_path)
    grid, n = pca_nodes.basis_grid(asset)
    texels = bs.texel_centres(8, 8)
    to_point = np.array([-0.4, 0.3, 1.3]) - texels
    e_point = 25.0 / (4 * math.pi * np.sum(to_point ** 2, axis=-1))
    ref_spot, atten = _spot_expectation(pca_nodes, asset, spot, texels)
    assert 0 < np.count_nonzero(atten) < 64
    ref = (pca_nodes.grid_reference(asset, grid, n, wi, bs.WO_TOP) * 1.5
           + pca_nodes.grid_reference(asset, grid, n, to_point, bs.WO_TOP) * e_point[..., None] + ref_spot)
    _assert_close(img, ref)


def test_both_representations_under_a_spot(material, pca_nodes, tmp_path):
    """Neural OSL + PCA fallback (one switch) now build under a spot, and both follow the same cone."""
    neural = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=73, name="spot neural")
    pca = bs.random_pca_asset(8, k=4, seed=73, name="spot pca")
    scene, plane, _ = bs.reset_scene(8)
    spot = _add_spot(scene, (-0.2, 0.25, 1.3), rotation=(0.0, math.radians(10.0), 0.0), power=50.0,
                     size_deg=60.0, blend=0.35)
    mat = material.build_material(neural, plane, fallback_asset=pca, mode="key_lights")
    assert mat["nbtf_representation"] == "both"
    texels = bs.texel_centres(8, 8)
    ref_pca, atten = _spot_expectation(pca_nodes, pca, spot, texels)
    assert 0 < np.count_nonzero(atten) < 64 and np.any((atten > 0) & (atten < 1))
    to_light = np.array(spot.matrix_world)[:3, 3] - texels
    e = 50.0 * atten / (4 * math.pi * np.sum(to_light ** 2, axis=-1))
    _assert_close(_render(scene, tmp_path, "neural"), bs.reference(neural, to_light, bs.WO_TOP, e[..., None]))
    material.set_representation(mat, 1.0)
    img = _render(scene, tmp_path, "pca")
    _assert_close(img, ref_pca)
    assert np.all(img[atten == 0.0] == 0.0)  # the same cone cuts both representations
