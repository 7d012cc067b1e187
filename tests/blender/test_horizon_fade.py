"""The exact key-light modes fade the response smoothly to 0 at the horizon beyond the sampled range.

Captures stop short of the horizon (UBO2014 at 75 degrees), so a decoder or a PCA basis evaluated at 89.9
degrees extrapolates (f_cos 0.0065 at the top view and 0.94 at an 85-degree view measured before, where the
truth is about 2e-7 and 0). ``trainer.core.decoder.horizon_fade`` multiplies f_cos by a smoothstep in the light's
and the view's cosine from the most grazing sampled direction down to 0; the OSL emission shader and the
PCA group apply it (their parity tests compare with references that include it).
"""

from __future__ import annotations

import math

import bpy_scene as bs
import numpy as np
import pytest

from trainer.core import decoder as dec_mod

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]


def test_smooth_fade_is_one_in_range_and_smoothly_zero_at_the_horizon():
    lim = math.cos(math.radians(75.0))
    c = np.linspace(-0.1, 1.0, 2201)
    f = dec_mod.smooth_fade(c, lim)
    assert np.all(f[c >= lim] == 1.0) and np.all(f[c <= 0.0] == 0.0)
    assert np.all(np.diff(f) >= 0.0) and np.max(np.abs(np.diff(f))) < 3.0 * (c[1] - c[0]) / lim
    assert dec_mod.smooth_fade(math.cos(math.radians(89.9)), lim) < 2e-4


def _ubo_like(asset_kind: str, uniform: bool = False):
    """A neural asset whose sampling stops at 75 degrees (light and view), or a PCA one (80 and 60)."""
    if asset_kind == "neural":
        asset = bs.random_asset(8, latent_dim=6, hidden=(32, 32), seed=21, uniform=uniform)
        asset.sampling = bs.load("trainer.core.sampling").AngularSampling.explicit_degrees(
            [(0.0, 0.0, 0.0, 0.0), (75.0, 0.0, 75.0, 90.0)])
        return asset
    return bs.random_pca_asset(8, k=4, seed=21)    # lights up to 80 degrees, views up to 60


@pytest.mark.parametrize("kind", ["neural", "pca"])
def test_grazing_light_fades_to_zero_in_the_key_light_modes(tmp_path, kind):
    material = bs.load("blender_addon.material")
    asset = _ubo_like(kind)
    renders = {}
    for theta in (60.0, 89.9):
        scene, plane, _ = bs.reset_scene(8)
        scene.cycles.shading_system = kind == "neural"
        bs.add_sun(scene, bs.direction(theta, 30.0), strength=1.0)
        material.build_material(asset, plane, mode="key_lights", representation=kind)
        renders[theta] = bs.render_rgb(scene, tmp_path, f"{kind}{theta}").astype(np.float64)
    assert np.all(renders[60.0] > 0.0)
    limit = dec_mod.fade_limits(asset.sampling)[0]
    fade = dec_mod.smooth_fade(math.cos(math.radians(89.9)), limit)
    assert fade < 1e-3
    # at 89.9 degrees the pixels are the decoder's value times the fade: nothing glows at the horizon
    assert np.max(renders[89.9]) < 1e-3 * np.max(renders[60.0])


def test_grazing_view_and_light_give_nothing(tmp_path):
    """An 85-degree view past the 75-degree sampling and a light at 89.9 degrees: about 0, not 0.94."""
    material = bs.load("blender_addon.material")
    asset = _ubo_like("neural", uniform=True)
    scene, plane, wo = bs.tilted_view_scene(85.0, 200.0)
    bs.add_sun(scene, bs.direction(89.9, 30.0), strength=1.0)
    material.build_material(asset, plane, mode="key_lights", uv_scale=1.0)
    img = bs.render_rgb(scene, tmp_path)
    ref = bs.reference(asset, bs.direction(89.9, 30.0), wo, 1.0)
    bs.assert_close(img, ref, rel=2e-3, abs_=1e-6)
    assert np.max(img) < 1e-5
