"""Barycentric interpolation over measured directions (trainer.core.interpolate)."""

from __future__ import annotations

import numpy as np
import pytest

from trainer.core.decoder import stereographic
from trainer.core.interpolate import Interpolator, PlanarInterpolator
from trainer.core.sampling import AngularSampling, directions_from_angles, parse_spec


def random_dirs(rng, n, max_theta_deg=90.0):
    ct = rng.uniform(np.cos(np.radians(max_theta_deg)), 1.0, n)
    ph = rng.uniform(-np.pi, np.pi, n)
    return directions_from_angles(np.arccos(ct), ph)


def linear_values(sampling, a=0.3, b=(1.5, -0.7), c=(-0.4, 2.0)):
    pl = stereographic(sampling.light_dirs)
    pv = stereographic(sampling.view_dirs)
    return a + pl @ np.asarray(b) + pv @ np.asarray(c)


def linear_at(wi, wo, a=0.3, b=(1.5, -0.7), c=(-0.4, 2.0)):
    return a + stereographic(wi) @ np.asarray(b) + stereographic(wo) @ np.asarray(c)


def check_weights(idx, w, n_configs):
    assert np.all(np.isfinite(w))
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert idx.min() >= 0 and idx.max() < n_configs


@pytest.mark.parametrize("spec", ["grid:14,11", "ubo2014:every=4"])
def test_product_exact_at_measured_configs(spec):
    s = parse_spec(spec)
    it = Interpolator(s)
    assert it.kind == "product" and it.m == 9
    idx, w = it.weights(s.light_dirs, s.view_dirs)
    check_weights(idx, w, s.n_configs)
    best = idx[np.arange(s.n_configs), np.argmax(w, axis=1)]
    np.testing.assert_array_equal(best, np.arange(s.n_configs))
    np.testing.assert_allclose(w.max(axis=1), 1.0, atol=1e-9)


def test_product_reproduces_linear_functions_inside_hull(rng):
    s = parse_spec("grid:20,16")
    it = Interpolator(s)
    vals = linear_values(s)
    wi, wo = random_dirs(rng, 3000, 75), random_dirs(rng, 3000, 75)
    inside = (it.light.tri.find_simplex(stereographic(wi)) >= 0) & (it.view.tri.find_simplex(stereographic(wo)) >= 0)
    assert inside.sum() > 1000
    got = it.interpolate(vals, wi[inside], wo[inside])
    np.testing.assert_allclose(got, linear_at(wi[inside], wo[inside]), atol=1e-10)


def test_weights_valid_everywhere_including_grazing_and_below_horizon(rng):
    s = parse_spec("ubo2014:every=3")
    it = Interpolator(s)
    wi = np.concatenate([random_dirs(rng, 500), -random_dirs(rng, 50), [[1.0, 0.0, 0.0], [0, 0, 1.0]]])
    wo = np.concatenate([random_dirs(rng, 500), random_dirs(rng, 50), [[0.0, 1.0, 0.0], [1.0, 0, 0]]])
    idx, w = it.weights(wi, wo)
    check_weights(idx, w, s.n_configs)


def test_outside_hull_uses_nearest_two_inverse_distance():
    lt, lp = np.radians([0, 30, 30, 30, 30]), np.radians([0, 0, 90, 180, -90])
    pi = PlanarInterpolator(directions_from_angles(lt, lp))
    q = directions_from_angles(np.radians([80.0]), np.radians([10.0]))
    idx, w = pi.weights(q)
    pts = pi.points
    qp = stereographic(q)[0]
    d = np.linalg.norm(pts - qp, axis=1)
    near = np.argsort(d)[:2]
    assert set(idx[0, :2][w[0, :2] > 0]) == set(near)
    assert w[0, 2] == 0
    expected = (1 / d[near]) / np.sum(1 / d[near])
    np.testing.assert_allclose(sorted(w[0, :2]), sorted(expected), rtol=1e-12)


def test_degenerate_direction_sets():
    one = PlanarInterpolator(directions_from_angles([0.3], [0.2]))
    idx, w = one.weights(directions_from_angles([0.1, 1.0], [0.0, 2.0]))
    np.testing.assert_array_equal(w[:, 0], 1.0)
    # collinear directions (one azimuth plane): no triangulation, linear interpolation along the line
    line = directions_from_angles(np.radians([40, 0, 40]), np.radians([180, 0, 0]))
    pi = PlanarInterpolator(line)
    assert pi.tri is None
    q = directions_from_angles(np.radians([20.0]), np.radians([0.0]))
    idx, w = pi.weights(q)
    vals = stereographic(line)[:, 0]
    np.testing.assert_allclose((w * vals[idx]).sum(axis=1), stereographic(q)[:, 0], atol=1e-12)


def test_single_configuration_sampling():
    s = AngularSampling.explicit_degrees([[10, 0, 20, 90]])
    it = Interpolator(s)
    idx, w = it.weights(directions_from_angles([0.5], [1.0]), directions_from_angles([0.2], [0.0]))
    check_weights(idx, w, 1)
    assert w[0].max() == 1.0


def test_masked_product_from_held_out_configurations(rng):
    full = parse_spec("grid:12,12")
    keep = np.sort(rng.permutation(full.n_configs)[: int(0.8 * full.n_configs)])
    s = full.subset(keep)
    it = Interpolator(s)
    assert it.kind == "masked_product"
    idx, w = it.weights(s.light_dirs, s.view_dirs)
    check_weights(idx, w, s.n_configs)
    np.testing.assert_array_equal(idx[np.arange(s.n_configs), np.argmax(w, 1)], np.arange(s.n_configs))
    # the held-out configurations get valid weights over present neighbours
    held = np.setdiff1d(np.arange(full.n_configs), keep)
    idx, w = it.weights(full.light_dirs[held], full.view_dirs[held])
    check_weights(idx, w, s.n_configs)
    # far from any missing pair the 9 weights are the product ones: linear reproduction still holds on average
    vals = linear_values(s)
    err = np.abs((w * vals[idx]).sum(1) - linear_at(full.light_dirs[held], full.view_dirs[held]))
    assert np.median(err) < 0.2


def test_explicit_sampling_4d_delaunay(rng):
    s = parse_spec("sparse:300:1")
    it = Interpolator(s)
    assert it.kind == "explicit" and it.tri4 is not None
    idx, w = it.weights(s.light_dirs, s.view_dirs)
    check_weights(idx, w, s.n_configs)
    np.testing.assert_array_equal(idx[np.arange(s.n_configs), np.argmax(w, 1)], np.arange(s.n_configs))
    vals = linear_values(s)
    wi, wo = random_dirs(rng, 500, 60), random_dirs(rng, 500, 60)
    q4 = np.concatenate([stereographic(wi), stereographic(wo)], 1)
    inside = it.tri4.find_simplex(q4) >= 0
    assert inside.sum() > 50
    np.testing.assert_allclose(it.interpolate(vals, wi[inside], wo[inside]), linear_at(wi[inside], wo[inside]),
                               atol=1e-8)
    idx, w = it.weights(wi, wo)
    check_weights(idx, w, s.n_configs)


def test_weights_property_random_queries():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    it = Interpolator(parse_spec("grid:9,7"))
    angle = st.floats(min_value=-np.pi, max_value=np.pi, allow_nan=False)

    @settings(max_examples=60, deadline=None)
    @given(angle, angle, angle, angle)
    def check(t1, p1, t2, p2):
        wi = directions_from_angles([abs(t1) / 2], [p1])
        wo = directions_from_angles([abs(t2) / 2], [p2])
        idx, w = it.weights(wi, wo)
        check_weights(idx, w, it.n_configs)

    check()
