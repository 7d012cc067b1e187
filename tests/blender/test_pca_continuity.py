"""The PCA fallback node group looks its direction grid up bilinearly: no saw-tooth bands between grid points.

1. Continuity (the issue): a 64 x 4 px strip of the plane under one point light 0.5 m above it, so the
   direction to the light sweeps across several grid cells along each pixel row. The PCA asset has an
   analytic stored grid (``Asset.pca_grid``, a smooth synthetic BTF): the same for every texel and view,
   ``log f = M + A s_x + B s_x^2`` in the light's stereographic coordinate, ``cosine_included=False`` (the
   group multiplies by the exact cosine), so its row has the shape of Cycles' own Diffuse BSDF (cosine over
   ``d^2``, rendered in the same scene) times a smooth ``f``, which changes by up to 11 % from one grid
   cell to the next. Between neighbouring pixels the ratio (pixel i+1 / pixel i) of the PCA render may
   differ from the Diffuse render's by at most JUMP = 0.02. Measured (Blender 5.0.1, Cycles SVM): max
   |ratio_pca - ratio_diffuse| 0.0122 with the bilinear lookup; the nearest-grid-point lookup
   (``floor(i + 0.5)``) jumps 0.112 at the cell boundaries (its numpy twin here says the same).
2. The manual bilinear view lookup: a tilted orthographic camera (the view direction constant over the
   frame, between grid points on both axes) over uniform texels under a sun: the render equals the numpy
   twin ``pca_nodes.grid_reference`` (REL 2e-3 + ABS 1e-5), which differs from the nearest view lookup.
3. Cycles' SVM stack: 2 suns at k = 8, a group the earlier node layout could not
   fit (black, "out of SVM stack space": every read's coordinates held on the stack at once), render with the
   bilinear view lookup and equal their twin; past the measured envelope (``pca_grid.svm_stack_fits``,
   lowered here so a small group crosses it) the group falls back to the nearest view grid point and still
   renders (8 point lights at k = 1), equal to ``grid_reference(view_bilinear=False)``; a group past it even
   for that (25 light directions) is refused before anything is made.
"""

from __future__ import annotations

import math

import bpy_scene as bs
import numpy as np
import pytest

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

JUMP = 0.02
W, H = 64, 4
LIGHT = (0.03, 0.015625, 0.5)  # above pixel row 1 (y = 0.015625), between two pixel columns' centres
POWER = 40.0
A, B, M = 0.3, -0.3, math.log(0.25)


def _smooth_asset(pca_nodes, n: int = 9):
    """k = 1, uniform texels; the stored grid: log f = M + A s_x + B s_x^2 of the light grid direction."""
    dec = bs.load("trainer.core.decoder")
    asset = bs.random_pca_asset(8, k=1, seed=90, cosine_included=False, name="smooth pca")
    asset.pca_coeffs[:] = 1.0
    asset.whitening.mean[:] = M
    asset.whitening.std[:] = 1.0
    sx = dec.stereographic(pca_nodes.grid_directions(n))[:, 0]
    grid = np.zeros((2, n * n, n * n, 3), np.float32)
    grid[1] = (A * sx + B * sx * sx)[:, None, None]  # the same for every view and channel
    asset.pca_grid = grid
    asset.validate()
    return asset


def _strip_scene():
    scene, plane, _ = bs.reset_scene(W)
    scene.render.resolution_y = H  # the 2 m frame width over 64 px, 4 rows around y = 0
    scene.cycles.shading_system = False
    bs.add_point(scene, LIGHT, power=POWER)
    return scene, plane


def _row_ratios(img):
    lum = img.mean(axis=-1).astype(np.float64)  # (H, W)
    assert np.all(lum > 0.0)
    return lum[:, 1:] / lum[:, :-1]


def test_point_light_rows_are_as_smooth_as_cycles_diffuse(material, pca_nodes, tmp_path):
    import bpy

    # Cycles' own Diffuse BSDF, same scene (a point light of radius 0: one sample is noise-free)
    scene, plane = _strip_scene()
    diff = bpy.data.materials.new("grey diffuse")
    nt = diff.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    nt.links.new(bsdf.outputs[0], out.inputs[0])
    plane.data.materials.append(diff)
    ratio_diffuse = _row_ratios(bs.render_rgb(scene, tmp_path, "diffuse"))

    scene, plane = _strip_scene()
    asset = _smooth_asset(pca_nodes)
    mat = material.build_material(asset, plane, representation="pca", mode="key_lights")
    assert mat.node_tree.nodes["NBTF PCA"].node_tree["nbtf_view_bilinear"]
    img = bs.render_rgb(scene, tmp_path, "pca")
    ratio_pca = _row_ratios(img)

    # the light sweeps several grid cells along the rows: the BTF itself changes substantially
    grid, n = pca_nodes.basis_grid(asset)
    xs = -1.0 + (np.arange(W) + 0.5) * 2.0 / W
    to_light = np.array(LIGHT) - np.stack([xs, np.full(W, LIGHT[1]), np.zeros(W)], axis=-1)
    lx, _ = pca_nodes.grid_coords(to_light, n)
    assert np.ptp(np.floor(lx)) >= 4
    f = np.exp(M + A * (lx * 2 / (n - 1) - 1) + B * (lx * 2 / (n - 1) - 1) ** 2)
    assert f.max() / f.min() > 1.3

    jump = np.abs(ratio_pca - ratio_diffuse)
    worst = np.unravel_index(np.argmax(jump), jump.shape)
    assert jump.max() <= JUMP, (f"row {worst[0]}, pixels {worst[1]}..{worst[1] + 1}: PCA ratio "
                                f"{ratio_pca[worst]:.4f}, Diffuse {ratio_diffuse[worst]:.4f}")


def test_tilted_view_between_grid_points_matches_numpy(material, pca_nodes, tmp_path):
    asset = bs.random_pca_asset(8, k=4, seed=91)
    for a in (asset.pca_coeffs, asset.whitening.mean, asset.whitening.std):
        a[:] = a[0, 0]  # uniform texels: every pixel shows the same value, whatever texel it hits
    scene, plane, cam = bs.reset_scene(8)
    scene.cycles.shading_system = False
    wo = bs.tilt_camera(cam, 40.0, 30.0)
    cam.data.ortho_scale = 0.5
    plane.scale = (20.0, 20.0, 1.0)
    wi = bs.direction(35.0, 200.0)
    bs.add_sun(scene, wi, strength=1.5)
    mat = material.build_material(asset, plane, representation="pca", mode="key_lights")
    assert mat.node_tree.nodes["NBTF PCA"].node_tree["nbtf_view_bilinear"]
    grid, n = pca_nodes.basis_grid(asset)
    vx, vy = pca_nodes.grid_coords(wo, n)
    assert min(abs(vx - np.round(vx)), abs(vy - np.round(vy))) > 0.2  # between grid points on both axes
    img = bs.render_rgb(scene, tmp_path)
    ref = pca_nodes.grid_reference(asset, grid, n, wi, wo) * 1.5
    bs.assert_close(img, ref, rel=2e-3, abs_=1e-5)
    nearest = pca_nodes.grid_reference(asset, grid, n, wi, wo, view_bilinear=False) * 1.5
    assert not np.allclose(ref, nearest, rtol=2e-2)


def _grid_module(pca_nodes):
    import sys

    return sys.modules[pca_nodes.svm_stack_fits.__module__]


def _eight_point_lights(material, pca_nodes, tmp_path, view_bilinear):
    """k = 1 under 8 point lights, tilted view: the render against its twin with ``view_bilinear``."""
    asset = bs.random_pca_asset(8, k=1, seed=92)
    for a in (asset.pca_coeffs, asset.whitening.mean, asset.whitening.std):
        a[:] = a[0, 0]
    scene, plane, cam = bs.reset_scene(8)
    scene.cycles.shading_system = False
    wo = bs.tilt_camera(cam, 40.0, 30.0)
    cam.data.ortho_scale = 0.5
    plane.scale = (20.0, 20.0, 1.0)
    lights = [(0.3 * math.cos(a), 0.3 * math.sin(a), 1.2) for a in np.linspace(0.0, 2 * math.pi, 8, endpoint=False)]
    for i, pos in enumerate(lights):
        bs.add_point(scene, pos, power=10.0, name=f"P{i}")
    mat = material.build_material(asset, plane, representation="pca", mode="key_lights")
    assert bool(mat.node_tree.nodes["NBTF PCA"].node_tree["nbtf_view_bilinear"]) == view_bilinear
    img = bs.render_rgb(scene, tmp_path)
    assert np.all(img > 0.0)  # not dropped by Cycles ("out of SVM stack space" renders black)
    # the pixel centres on the plane (the 0.5 m frame, tilted): the point lights' directions and distances
    import bpy

    grid, n = pca_nodes.basis_grid(asset)
    m = np.array(cam.matrix_world)
    px = (np.arange(8) + 0.5) / 8 * 0.5 - 0.25
    ux, uy = np.meshgrid(px, -px)
    origins = m[:3, 3] + ux[..., None] * m[:3, 0] + uy[..., None] * m[:3, 1]
    d = -m[:3, 2]
    p = origins - (origins[..., 2:3] / d[2]) * d  # on z = 0
    ref = 0.0
    for lo in (o for o in bpy.data.objects if o.type == "LIGHT"):
        to_light = np.array(lo.location) - p
        e = 10.0 / (4 * math.pi * np.sum(to_light ** 2, axis=-1))
        ref = ref + pca_nodes.grid_reference(asset, grid, n, to_light, wo, view_bilinear=view_bilinear) * e[..., None]
    bs.assert_close(img, ref, rel=5e-3, abs_=1e-5)


def test_groups_the_earlier_layout_could_not_fit_render_with_the_bilinear_view(material, pca_nodes, tmp_path):
    # the measured envelope (pca_grid): the largest groups measured to render, and one past each bound
    assert pca_nodes.view_bilinear_fits(16, 8) and pca_nodes.view_bilinear_fits(32, 2)
    assert pca_nodes.view_bilinear_fits(1, 24) and pca_nodes.view_bilinear_fits(20, 1)
    assert not pca_nodes.view_bilinear_fits(16, 9) and not pca_nodes.view_bilinear_fits(1, 25)
    # 2 suns at k = 8: 76 image reads, black before the reads were chained
    asset = bs.random_pca_asset(8, k=8, seed=5)
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False
    wis = [bs.direction(30.0, 10.0), bs.direction(50.0, 130.0)]
    for i, wi in enumerate(wis):
        bs.add_sun(scene, wi, strength=1.0, name=f"S{i}")
    mat = material.build_material(asset, plane, representation="pca", mode="key_lights")
    assert mat.node_tree.nodes["NBTF PCA"].node_tree["nbtf_view_bilinear"]
    grid, n = pca_nodes.basis_grid(asset)
    ref = sum(pca_nodes.grid_reference(asset, grid, n, wi, bs.WO_TOP) for wi in wis)
    bs.assert_close(bs.render_rgb(scene, tmp_path, "two_suns"), ref, rel=2e-3, abs_=1e-5)


def test_past_the_measured_envelope_the_view_lookup_is_nearest(material, pca_nodes, tmp_path, monkeypatch):
    monkeypatch.setattr(_grid_module(pca_nodes), "MEASURED_TEXTURES", 40)   # bilinear 67 reads, nearest 19
    assert not pca_nodes.view_bilinear_fits(1, 8) and pca_nodes.svm_stack_fits(1, 8, False)
    _eight_point_lights(material, pca_nodes, tmp_path, view_bilinear=False)


def test_a_group_too_big_even_for_the_nearest_lookup_is_refused_before_anything_changes(material, pca_nodes,
                                                                                          tmp_path):
    """24 world directions and a sun (25 light directions) lie past the envelope measured to fit SVM's stack
    (24 light directions), whatever k: the builder refuses the group, naming the numbers, and leaves the
    scene as it was; 4 world directions and the sun build and render."""
    import bpy

    assert pca_nodes.svm_stack_fits(8, 24, False) and not pca_nodes.svm_stack_fits(1, 25, False)
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False
    scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.0
    bs.add_sun(scene, bs.direction(30.0, 10.0), strength=1.0)
    before = (set(bpy.data.materials.keys()), set(bpy.data.node_groups.keys()), set(bpy.data.images.keys()))
    big = bs.random_pca_asset(8, k=8, seed=8, name="big pca")
    with pytest.raises(material.MaterialError, match="k = 8 for 25 light directions.*larger than any measured"):
        material.build_material(big, plane, representation="pca", mode="key_lights", world_directions=24)
    assert (set(bpy.data.materials.keys()), set(bpy.data.node_groups.keys()), set(bpy.data.images.keys())) == before
    assert len(plane.data.materials) == 0
    small = bs.random_pca_asset(8, k=1, seed=1, name="small pca")
    material.build_material(small, plane, representation="pca", mode="key_lights", world_directions=4)
    assert bs.render_rgb(scene, tmp_path).max() > 0.0
