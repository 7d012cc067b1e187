"""render_cmp's reference image (blender_addon/comparison/reference.py) lights each pixel through osl.lights:
a point light has its own direction and 1 / d^2 falloff at every pixel, not one direction and one irradiance
as a sun would (bpy-free: the AOV pass is given as arrays)."""

from __future__ import annotations

import types

import bpy_scene as bs
import numpy as np
import pytest

reference = bs.load("blender_addon.comparison.reference")


class RecordingTruth:
    """A BTF of value 1 everywhere (cosine included) that records the light directions it is asked for."""

    def __init__(self):
        self.wi = []

    def evaluate_uv(self, u, v, wi, wo):
        self.wi.append(np.array(wi))
        return np.ones((len(u), 3))


def flat_aov(xs) -> dict[str, np.ndarray]:
    """One row of pixels on the plane z = 0 at x = xs, normal +Z, tangent +X, seen from straight above; each
    AOV is accumulated with alpha 1 (colour / alpha is the value)."""
    w = len(xs)

    def rgba(v):
        a = np.ones((1, w, 4), np.float32)
        a[0, :, :3] = v
        return a

    pos = np.zeros((w, 3))
    pos[:, 0] = xs
    return {"uv": rgba([0.25, 0.25, 0.0]), "normal": rgba([0.0, 0.0, 1.0]), "tangent": rgba([1.0, 0.0, 0.0]),
            "incoming": rgba([0.0, 0.0, 1.0]), "position": rgba(pos)}


DATASET = types.SimpleNamespace(width=4, height=4)   # only its texel grid is read with a closed form


def test_point_light_has_a_direction_and_a_falloff_per_pixel():
    truth = RecordingTruth()
    power = 40.0
    light = ("point", {"color": np.full(3, power), "position": np.array([0.0, 0.0, 1.0]), "radius": 0.0})
    img = reference.reference_image(flat_aov([0.0, 1.0]), [light], truth, DATASET)
    assert img.shape == (1, 2, 4) and np.all(img[..., 3] == 1.0)
    wi = truth.wi[0]
    np.testing.assert_allclose(wi[0], [0.0, 0.0, 1.0], atol=1e-9)                 # straight above texel 0
    np.testing.assert_allclose(wi[1], [-1 / np.sqrt(2), 0.0, 1 / np.sqrt(2)], atol=1e-9)   # 45 deg at texel 1
    # irradiance at normal incidence P / (4 pi d^2): d^2 = 1 and 2
    np.testing.assert_allclose(img[0, :, 0], power / (4 * np.pi) / np.array([1.0, 2.0]), rtol=1e-6)


def test_spot_cone_and_sun_through_the_same_model():
    """A spot pointing down with a 60 degree cone lights the texel below it and not the one at 45 degrees; a
    sun gives every pixel the same direction and its colour x strength."""
    spot = ("spot", {"color": np.full(3, 10.0), "position": np.array([0.0, 0.0, 1.0]),
                     "spot_direction": np.array([0.0, 0.0, -1.0]), "spot_size": np.radians(60.0), "spot_blend": 0.0})
    img = reference.reference_image(flat_aov([0.0, 1.0]), [spot], RecordingTruth(), DATASET)
    assert img[0, 0, 0] == pytest.approx(10.0 / (4 * np.pi)) and img[0, 1, 0] == 0.0
    truth = RecordingTruth()
    sun = ("sun", {"color": np.array([1.0, 2.0, 3.0]), "direction": np.array([0.0, 0.6, 0.8])})
    img = reference.reference_image(flat_aov([0.0, 5.0]), [sun], truth, DATASET)
    np.testing.assert_allclose(img[0, :, :3], [[1.0, 2.0, 3.0]] * 2)
    np.testing.assert_allclose(truth.wi[0], [[0.0, 0.6, 0.8]] * 2, atol=1e-9)


def test_environment_lights_are_suns_over_the_sphere():
    env = reference.environment_lights(0.5, 8)
    assert len(env) == 16 and {kind for kind, _ in env} == {"sun"}
    up = [p for _, p in env if p["direction"][2] > 0]
    assert 0 < len(up) < 16
