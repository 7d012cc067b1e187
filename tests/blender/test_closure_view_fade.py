"""Closure mode at grazing views (issue 12, item 6: "the extremes, every mode").

Captures stop short of the horizon, yet the material is seen up to 90 degrees. The closure shader and the
closure node group multiply their closures by ``trainer.core.decoder.smooth_fade(wo_z, cos of the most grazing
sampled view)``: 1 inside the sampled range, smoothly 0 at the horizon, as the exact key-light modes do.
(The light side needs no fade here: Cycles' closures carry the light cosine.) An asset whose views stop at
60 degrees, seen at 45 (inside: untouched), 75 (inside the fade) and 89.5 degrees (nearly 0), against the
numpy twins with the same fade.
"""

from __future__ import annotations

import math

import bpy_scene as bs
import numpy as np
import pytest
from lobe_assets import with_lobes

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

VIEW_LIMIT_DEG = 60.0


def grazing_asset(mods):
    AngularSampling = bs.load("trainer.core.sampling").AngularSampling
    asset = bs.random_asset(8, latent_dim=6, hidden=(16, 16), seed=6, uniform=True)
    asset.sampling = AngularSampling.explicit_degrees([(0.0, 0.0, 0.0, 0.0),
                                                       (89.0, 0.0, VIEW_LIMIT_DEG, 0.0)])
    return with_lobes(asset, mods[1], seed=6)


@pytest.mark.parametrize("theta_o", [45.0, 75.0, 89.5])
@pytest.mark.parametrize("back_end", ["osl", "nodes"])
def test_closures_fade_to_zero_at_the_view_horizon(mods, tmp_path, theta_o, back_end):
    material, lobes = mods
    ct = bs.load("trainer.core.closure_tables")
    asset = grazing_asset(mods)
    scene, plane, wo = bs.tilted_view_scene(theta_o, 30.0)
    wi = bs.direction(40.0, 120.0)
    bs.add_sun(scene, wi, strength=1.0)
    material.build_material(asset, plane, uv_scale=1.0, mode=material.CLOSURE_MODE,
                            representation="neural" if back_end == "osl" else "pca")
    if back_end == "nodes":
        scene.cycles.shading_system = False
    img = bs.render_rgb(scene, tmp_path, f"{back_end}_{theta_o}").astype(np.float64)
    limit = math.cos(math.radians(VIEW_LIMIT_DEG))
    k = asset.latents.shape[2]
    lat, mean = asset.latents.reshape(-1, k)[:1], asset.whitening.mean.reshape(-1, 3)[:1]
    if back_end == "osl":
        faded = lobes.evaluate(asset.lobe_decoder, lat, mean, wi, wo, view_fade=limit)[0]
        plain = lobes.evaluate(asset.lobe_decoder, lat, mean, wi, wo)[0]
    else:
        faded = ct.reflectance(asset.closure_tables, wi, wo, texels=np.array([0]), view_fade=limit)[0]
        plain = ct.reflectance(asset.closure_tables, wi, wo, texels=np.array([0]))[0]
    fade = bs.load("trainer.core.decoder").smooth_fade(wo[2], limit)
    got = img.reshape(-1, 3).mean(axis=0)
    print(f"\n[{back_end} {theta_o}] fade {fade:.4f}: render {got}, faded twin {faded}, unfaded {plain}")
    if theta_o < 89.0:   # at 89.5 degrees the fade is steep, and Cycles bends the normal: only "nearly 0"
        np.testing.assert_allclose(got, faded, rtol=5e-3, atol=2e-5)
    if theta_o == 45.0:
        assert fade == 1.0
    elif theta_o == 75.0:
        assert 0.2 < fade < 0.95 and np.all(np.abs(got - plain) > 0.02 * plain)   # the fade is visible
    else:
        assert fade < 2e-3 and np.all(got <= 2e-3 * plain + 1e-6)
