"""Frame handedness in the exact key-light modes (OSL emission shader and the PCA node group): a mirrored UV
island or a negative object scale mirrors the BTF, and a back face shows it mirrored like its texels, as
closure mode does (tests/blender/test_closure_material.py); before, the frame b = n x t turned it by 180 degrees.

Scene (tests/bpy_scene.py): 8 x 8 texels on a 2 m plane, orthographic top camera, 1 sample, one sun. The
references are the numpy decoders at the mirrored light direction and texel layout.
"""

from __future__ import annotations

import functools
import math

import bpy_scene as bs
import numpy as np
import pytest

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

WI = bs.direction(55.0, 20.0)
_assert_close = functools.partial(bs.assert_close, rel=2e-3, abs_=1e-5)


def _mirror_u(plane):
    for loop in plane.data.uv_layers.active.data:
        loop.uv = (1.0 - loop.uv[0], loop.uv[1])


def _neural_ref(asset, wi):
    return bs.reference(asset, wi, bs.WO_TOP, 1.0)


def _pca_ref(asset, wi):
    pca_nodes = bs.load("blender_addon.pca_nodes")
    grid, n = pca_nodes.basis_grid(asset)
    return pca_nodes.grid_reference(asset, grid, n, wi, bs.WO_TOP)


def _setup(kind, material, case):
    asset = (bs.random_asset(8, latent_dim=6, hidden=(32, 32), seed=11) if kind == "neural"
             else bs.random_pca_asset(8, k=6, seed=11))
    scene, plane, _ = bs.reset_scene(8)
    if kind == "pca":
        scene.cycles.shading_system = False
    if case.startswith("mirrored_uv"):
        _mirror_u(plane)
        if case == "mirrored_uv_named":   # the OSL shader names the UV map's tangent attributes in its source
            plane.data.uv_layers.active.name = 'UV "mirror" \\ map'
            assert plane.data.uv_layers.active.name == 'UV "mirror" \\ map'  # Blender keeps the name as given
    elif case == "negative_scale":      # mirrored in world x: texel columns reversed, +u along world -x
        plane.scale = (-1.0, 1.0, 1.0)
    elif case == "back_face":           # turned over: the back faces the camera, +v runs along world -y
        plane.rotation_euler = (math.pi, 0.0, 0.0)
    bs.add_sun(scene, WI, strength=1.0)
    material.build_material(asset, plane, mode="key_lights", representation=kind)
    return asset, scene


@pytest.mark.parametrize("kind", ["neural", "pca"])
@pytest.mark.parametrize("case", ["mirrored_uv", "mirrored_uv_named", "negative_scale", "back_face"])
def test_mirrored_frames_mirror_the_btf(material, tmp_path, kind, case):
    asset, scene = _setup(kind, material, case)
    ref_of = _neural_ref if kind == "neural" else _pca_ref
    img = bs.render_rgb(scene, tmp_path)
    if case == "back_face":
        ref = ref_of(asset, np.array([WI[0], -WI[1], WI[2]]))[::-1]
        turned = ref_of(asset, np.array([-WI[0], -WI[1], WI[2]]))[::-1]   # what b = n x t gave
    else:
        ref = ref_of(asset, np.array([-WI[0], WI[1], WI[2]]))[:, ::-1]
        turned = ref_of(asset, np.array([-WI[0], -WI[1], WI[2]]))[:, ::-1]
    _assert_close(img, ref)
    assert np.max(np.abs(turned - ref)) > 0.02 * np.max(np.abs(ref))   # the two frames differ here
