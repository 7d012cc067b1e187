"""The synthetic BTF generator: horizon, finiteness, reciprocity, energy, shadows, determinism, tiling."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trainer.core.errors import UsageError
from trainer.core.sampling import AngularSampling, directions_from_angles, parse_spec
from trainer.synth import DEFAULTS, MATERIALS, SyntheticBTF, make_synthetic
from trainer.synth.heightfield import bilinear_periodic, horizon_map, periodic_noise

SMALL = parse_spec("ubo2014:every=10")   # 16 x 16 = 256 configurations


@pytest.fixture(scope="module")
def btfs() -> dict[str, SyntheticBTF]:
    return {m: make_synthetic(m, 24, SMALL, seed=3) for m in MATERIALS}


@pytest.fixture(scope="module")
def flat_btfs() -> dict[str, SyntheticBTF]:
    return {m: make_synthetic(m, 24, SMALL, seed=3, meso=False) for m in MATERIALS}


def _random_dirs(rng, n, z_min=0.0):
    v = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = np.abs(v[:, 2]) * (1 - z_min) + z_min if z_min > 0 else np.abs(v[:, 2])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _texels(d, n, rng):
    return rng.integers(0, d.height, n), rng.integers(0, d.width, n)


# -- API and errors ------------------------------------------------------------------------------
def test_materials_listed():
    assert set(("fabric", "leather", "satin", "lambert")) <= set(MATERIALS)
    assert set(DEFAULTS) == set(MATERIALS)


def test_unknown_material_raises_usage_error_listing_known():
    with pytest.raises(UsageError) as exc:
        make_synthetic("velvet", 8, SMALL)
    for m in MATERIALS:
        assert m in str(exc.value)


@pytest.mark.parametrize("size", [0, -3, (4, 0), (0, 4)])
def test_bad_size_raises(size):
    with pytest.raises(UsageError):
        make_synthetic("fabric", size, SMALL)


@pytest.mark.parametrize("kwargs", [{"params": {"no_such_thing": 1.0}}, {"params": {"specular": "shiny"}},
                                    {"params": {"warp_color": [0.1, 0.2]}}, {"seed": -1},
                                    {"texel_size_mm": 0.0}])
def test_bad_options_raise(kwargs):
    with pytest.raises(UsageError):
        make_synthetic("fabric", 8, SMALL, **kwargs)


def test_parameter_override_gives_constant_lambert():
    d = make_synthetic("lambert", 8, SMALL, params={"color_variation": 0.0, "color": [0.3, 0.3, 0.3]})
    np.testing.assert_allclose(d.maps["kd"], 0.3)
    assert d.info.extra["params"]["color_variation"] == 0.0


def test_info_and_shape(btfs):
    d = btfs["fabric"]
    assert d.shape == (24, 24, SMALL.n_configs, 3)
    assert d.info.cosine_included is True
    assert d.info.texel_size_mm == pytest.approx(0.1)
    assert d.info.source == "synthetic fabric 24x24 seed 3"
    extra = json.loads(json.dumps(d.info.extra))
    assert extra["material"] == "fabric" and extra["seed"] == 3 and extra["size"] == [24, 24]
    assert extra["params"]["thread_texels"] == DEFAULTS["fabric"]["thread_texels"]
    r = make_synthetic("leather", (6, 10), "ubo2014:every=30")
    assert r.shape[:2] == (6, 10) and r.info.extra["size"] == [6, 10]


def test_tiny_sizes_work():
    for m in MATERIALS:
        v = make_synthetic(m, 1, SMALL).to_array()
        assert v.shape == (1, 1, SMALL.n_configs, 3) and np.all(np.isfinite(v)) and v.min() >= 0


# -- horizon, finiteness, range ------------------------------------------------------------------
@pytest.mark.parametrize("meso", [True, False])
def test_zero_at_and_below_horizon(btfs, flat_btfs, meso):
    rng = np.random.default_rng(0)
    n = 400
    for d in (btfs if meso else flat_btfs).values():
        ty, tx = _texels(d, n, rng)
        up = _random_dirs(rng, n, z_min=0.05)
        for z in (0.0, -1e-6, -0.3, -1.0):
            low = _random_dirs(rng, n)
            low[:, 2] = 0.0
            low /= np.linalg.norm(low, axis=1, keepdims=True)
            low[:, :2] *= np.sqrt(max(1 - z * z, 0.0))
            low[:, 2] = z
            if z == -1.0:
                low = np.tile([0.0, 0.0, -1.0], (n, 1))
            assert np.all(d.evaluate(ty, tx, low, up) == 0.0), d.source
            assert np.all(d.evaluate(ty, tx, up, low) == 0.0), d.source
            assert np.all(d.evaluate(ty, tx, low, low) == 0.0), d.source


def test_finite_nonnegative_at_grazing_and_random(btfs, flat_btfs):
    rng = np.random.default_rng(1)
    n = 3000
    theta = np.radians(89.99)
    for d in list(btfs.values()) + list(flat_btfs.values()):
        ty, tx = _texels(d, n, rng)
        graze_i = directions_from_angles(np.full(n, theta), rng.uniform(-np.pi, np.pi, n))
        graze_o = directions_from_angles(np.full(n, theta), rng.uniform(-np.pi, np.pi, n))
        mirror = graze_i * [-1, -1, 1]
        anywhere = rng.standard_normal((n, 3))
        for wi, wo in ((graze_i, graze_o), (graze_i, mirror), (mirror, graze_i),
                       (_random_dirs(rng, n), graze_o), (anywhere, rng.standard_normal((n, 3))),
                       (_random_dirs(rng, n), _random_dirs(rng, n))):
            v = d.evaluate(ty, tx, wi, wo)
            assert v.shape == (n, 3) and v.dtype == np.float32
            assert np.all(np.isfinite(v)) and v.min() >= 0.0, d.source
            assert v.max() < 200.0, d.source


def test_plausible_range_and_spatial_structure(btfs):
    for m, d in btfs.items():
        kd = d.maps["kd"]
        assert 0.02 <= kd.min() and kd.max() <= 0.8, m
        v = d.to_array()
        assert np.all(np.isfinite(v)) and v.min() >= 0.0
        assert 0.005 < v.mean() < 0.5, m
        assert v.max() < 60.0, m
        # visible spatial structure: the configuration image varies across texels
        img = d.configuration(0).mean(axis=-1)
        assert img.std() / img.mean() > 0.05, m
    # highlights: the satin's sharp lobe and glints are well above its diffuse level
    assert btfs["satin"].to_array().max() > 2.0


def test_fields_are_spatially_coherent(btfs):
    """Per-texel variation is smooth-ish, not i.i.d. noise: neighbours are closer than random pairs."""
    rng = np.random.default_rng(2)
    # (the fabric's albedo is a weave of 4-texel cells: structured, checked in the weave test)
    for m, keys in (("fabric", ("height",)), ("leather", ("height", "kd")), ("lambert", ("kd",))):
        maps = btfs[m].maps
        for key in keys:
            f = np.asarray(maps[key], dtype=np.float64)
            if f.ndim == 3:
                f = f.mean(axis=-1)
            if f.std() == 0:
                continue
            neighbour = np.mean(np.abs(f - np.roll(f, 1, axis=1)))
            perm = rng.permutation(f.size)
            shuffled = np.mean(np.abs(f.ravel() - f.ravel()[perm]))
            assert neighbour < 0.8 * shuffled, (m, key)


def test_fabric_weave_is_periodic_and_visible():
    d = make_synthetic("fabric", 32, SMALL, seed=0)
    cell = 32 // (32 // 4)        # 4-texel threads, 8 cells, plain weave repeat = 2 cells
    h = d.maps["height"]
    assert np.allclose(h, np.roll(h, 2 * cell, axis=0)) and np.allclose(h, np.roll(h, 2 * cell, axis=1))
    img = d.configuration(0).mean(axis=-1)
    # warp (dark) and weft (light) alternate in a checker of cells
    warp_top = np.abs(d.maps["tangent"][..., 1]) > np.abs(d.maps["tangent"][..., 0])
    assert 0.3 < warp_top.mean() < 0.7
    assert img[warp_top].mean() < 0.7 * img[~warp_top].mean()


# -- physics -------------------------------------------------------------------------------------
@pytest.mark.parametrize("material", MATERIALS)
def test_reciprocity_without_meso(flat_btfs, material):
    d = flat_btfs[material]
    assert d.info.extra["reciprocal"] is True
    rng = np.random.default_rng(4)
    n = 2000
    ty, tx = _texels(d, n, rng)
    wi = _random_dirs(rng, n, z_min=0.02)
    wo = _random_dirs(rng, n, z_min=0.02)
    # include near-mirror pairs, where the lobes are largest
    wo[: n // 4] = wi[: n // 4] * [-1, -1, 1] + 0.02 * rng.standard_normal((n // 4, 3))
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    wo[:, 2] = np.abs(wo[:, 2]) + 0.01
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    a = d.evaluate(ty, tx, wi, wo) / wi[:, 2:3].astype(np.float32)
    b = d.evaluate(ty, tx, wo, wi) / wo[:, 2:3].astype(np.float32)
    np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6)


def _swapped(d, seed: int, n: int, z_min: float):
    """``d`` at n random texels and direction pairs (z >= z_min), then with wi and wo swapped, each divided by
    its light's cosine: (a, b, ty, tx); reciprocity is a == b."""
    rng = np.random.default_rng(seed)
    ty, tx = _texels(d, n, rng)
    wi, wo = _random_dirs(rng, n, z_min), _random_dirs(rng, n, z_min)
    return d.evaluate(ty, tx, wi, wo) / wi[:, 2:3], d.evaluate(ty, tx, wo, wi) / wo[:, 2:3], ty, tx


def test_lambert_is_reciprocal_with_meso(btfs):
    d = btfs["lambert"]
    assert d.info.extra["reciprocal"] is True
    a, b, ty, tx = _swapped(d, seed=5, n=1000, z_min=0.01)
    np.testing.assert_allclose(a, b, rtol=1e-5)
    # and it is exactly albedo / pi
    np.testing.assert_allclose(a, d.maps["kd"][ty, tx] / np.pi, rtol=1e-5)


def test_meso_breaks_reciprocity_for_bumpy_materials(btfs):
    """Documented: parallax, normal tilts and shadows make the meso-scale models non-reciprocal."""
    d = btfs["leather"]
    assert d.info.extra["reciprocal"] is False
    a, b, _, _ = _swapped(d, seed=6, n=500, z_min=0.2)
    assert not np.allclose(a, b, rtol=1e-3)


def _hemisphere_quadrature(n_theta=90, n_phi=180):
    theta = (np.arange(n_theta) + 0.5) * (np.pi / 2) / n_theta
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi - np.pi
    tt, pp = np.meshgrid(theta, phi, indexing="ij")
    weights = np.sin(tt) * (np.pi / 2 / n_theta) * (2 * np.pi / n_phi)
    return directions_from_angles(tt.ravel(), pp.ravel()), weights.ravel()


@pytest.mark.parametrize("meso", [True, False])
def test_energy_conservation(btfs, flat_btfs, meso):
    """Directional albedo: integral over wi of (f cos theta_l) <= 1, for several views and texels."""
    dirs, w = _hemisphere_quadrature()
    rng = np.random.default_rng(7)
    views = directions_from_angles(np.radians([0.0, 40.0, 70.0, 85.0]), np.radians([0.0, 30.0, -100.0, 160.0]))
    for m, d in (btfs if meso else flat_btfs).items():
        texels = list(zip(*_texels(d, 3, rng)))
        glints = np.argwhere(d.maps["kg"][..., 0] > 0)
        texels += [tuple(t) for t in glints[:2]]
        for ty, tx in texels:
            for wo in views:
                v = d.evaluate(np.full(len(w), ty), np.full(len(w), tx), dirs, wo)
                albedo = (v.astype(np.float64) * w[:, None]).sum(axis=0)
                assert np.all(albedo <= 1.0), (m, ty, tx, wo, albedo)
                assert np.all(albedo >= 0.0)
    # the quadrature is accurate: a flat Lambert texel integrates to its albedo
    d = flat_btfs["lambert"]
    v = d.evaluate(np.zeros(len(w), int), np.zeros(len(w), int), dirs, [0, 0, 1])
    np.testing.assert_allclose((v * w[:, None]).sum(axis=0), d.maps["kd"][0, 0], rtol=1e-3)


@pytest.mark.parametrize("material", ["fabric", "leather", "satin"])
def test_cast_shadows_at_grazing_light(material):
    d = make_synthetic(material, 32, SMALL, seed=1)
    lit = make_synthetic(material, 32, SMALL, seed=1, shadows=False)
    yy, xx = np.mgrid[0:32, 0:32]
    ty, tx = yy.ravel(), xx.ravel()
    wo = [0.0, 0.0, 1.0]
    for phi in (0.0, 2.0):
        wi = directions_from_angles(np.radians(85.0), phi)
        shadowed = d.evaluate(ty, tx, wi, wo).sum(axis=1)
        unshadowed = lit.evaluate(ty, tx, wi, wo).sum(axis=1)
        assert np.all(shadowed <= unshadowed + 1e-7)
        darker = shadowed < 0.5 * unshadowed
        assert darker.mean() > 0.05, (material, darker.mean())
        assert np.any(shadowed[unshadowed > 0] == 0.0)       # some texels are strictly in shadow
    overhead = [0.0, 0.0, 1.0]
    np.testing.assert_array_equal(d.evaluate(ty, tx, overhead, wo), lit.evaluate(ty, tx, overhead, wo))


def test_horizon_map_of_a_step():
    h = np.zeros((8, 32))
    h[:, 16:] = 2.0             # a wall 2 texels high to the right (+x) of columns 0..15
    hor = horizon_map(h, 4)
    # looking along +x from column 15 (1 texel from the wall): steep horizon; along -x: flat
    assert hor[0, 15, 0] > 0.8
    assert hor[0, 20, 0] == 0.0 or hor[0, 20, 0] < 0.3
    assert np.all(hor >= 0) and np.all(hor < 1)


# -- determinism, tiling ---------------------------------------------------------------------------
@pytest.mark.parametrize("material", MATERIALS)
def test_deterministic_by_seed(material):
    cfg = np.arange(0, SMALL.n_configs, 7)
    a = make_synthetic(material, 16, SMALL, seed=11).block(0, 0, 16, 16, cfg)
    b = make_synthetic(material, 16, SMALL, seed=11).block(0, 0, 16, 16, cfg)
    c = make_synthetic(material, 16, SMALL, seed=12).block(0, 0, 16, 16, cfg)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_periodic_noise_and_bilinear_wrap():
    rng = np.random.default_rng(0)
    f = periodic_noise((32, 48), rng, 4.0)
    assert abs(f.mean()) < 1e-9 and f.std() == pytest.approx(1.0)
    # across the wrap the field is as smooth as inside
    inner = np.mean(np.abs(np.diff(f, axis=0)))
    assert np.mean(np.abs(f[0] - f[-1])) < 2.0 * inner
    inner = np.mean(np.abs(np.diff(f, axis=1)))
    assert np.mean(np.abs(f[:, 0] - f[:, -1])) < 2.0 * inner
    # bilinear lookup wraps and hits texel values at texel centres
    assert bilinear_periodic(f, np.float64(32 + 3), np.float64(-48 + 5)) == pytest.approx(f[3, 5])
    assert bilinear_periodic(f, np.float64(-0.5), np.float64(0.0)) == pytest.approx(0.5 * (f[0, 0] + f[-1, 0]))


@pytest.mark.parametrize("material", MATERIALS)
def test_tileable(btfs, material):
    """Fields and images are periodic: the wrap seam is no rougher than the interior."""
    d = btfs[material]
    img = d.configuration(int(np.argmax(SMALL.light_theta + SMALL.view_theta))).mean(axis=-1)
    for f in (d.maps["height"], d.maps["kd"].mean(axis=-1), img):
        f = np.asarray(f, dtype=np.float64)
        for axis in (0, 1):
            inner = np.mean(np.abs(np.diff(f, axis=axis)))
            seam = np.mean(np.abs(np.take(f, 0, axis=axis) - np.take(f, -1, axis=axis)))
            assert seam <= 2.5 * inner + 1e-9, (material, axis, seam, inner)
    # evaluate wraps texel indices and uv
    rng = np.random.default_rng(8)
    ty, tx = _texels(d, 100, rng)
    wi, wo = _random_dirs(rng, 100, 0.1), _random_dirs(rng, 100, 0.1)
    np.testing.assert_array_equal(d.evaluate(ty, tx, wi, wo), d.evaluate(ty + d.height, tx - 2 * d.width, wi, wo))


def test_parallax_shifts_with_view():
    d = make_synthetic("leather", 32, SMALL, seed=0)
    nop = make_synthetic("leather", 32, SMALL, seed=0, parallax=False)
    yy, xx = np.mgrid[0:32, 0:32]
    wi = [0.0, 0.0, 1.0]
    head_on = d.evaluate(yy.ravel(), xx.ravel(), wi, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(head_on, nop.evaluate(yy.ravel(), xx.ravel(), wi, [0.0, 0.0, 1.0]), rtol=1e-5)
    oblique = directions_from_angles(np.radians(70.0), 0.0)
    assert not np.allclose(d.evaluate(yy.ravel(), xx.ravel(), wi, oblique),
                           nop.evaluate(yy.ravel(), xx.ravel(), wi, oblique), rtol=1e-2)


# -- Dataset consistency ---------------------------------------------------------------------------
@pytest.mark.parametrize("sampling", [SMALL, AngularSampling.sparse_irregular(60, seed=2)],
                         ids=["product", "irregular"])
@pytest.mark.parametrize("material", ["fabric", "satin"])
def test_gather_block_evaluate_agree(material, sampling):
    d = make_synthetic(material, 12, sampling, seed=5)
    full = d.to_array()
    rng = np.random.default_rng(9)
    n = 500
    ty, tx = _texels(d, n, rng)
    cfg = rng.integers(0, d.n_configs, n)
    gathered = d.values(ty * d.width + tx, cfg)
    np.testing.assert_allclose(gathered, full[ty, tx, cfg], rtol=1e-5, atol=1e-7)
    # a sub-block with a configuration subset
    sub = d.block(3, 2, 5, 7, cfg[:40])
    np.testing.assert_allclose(sub, full[3:8, 2:9][:, :, cfg[:40]], rtol=1e-5, atol=1e-7)
    # evaluate at the sampled configuration's directions is the dataset value
    ev = d.evaluate(ty, tx, sampling.light_dirs[cfg], sampling.view_dirs[cfg])
    np.testing.assert_allclose(ev, gathered, rtol=1e-5, atol=1e-7)
    # evaluate_uv at texel centres
    u = (tx + 0.5) / d.width
    v = 1.0 - (ty + 0.5) / d.height
    np.testing.assert_array_equal(d.evaluate_uv(u, v, sampling.light_dirs[cfg], sampling.view_dirs[cfg]), ev)
    np.testing.assert_array_equal(d.evaluate_uv(u + 1.0, v - 3.0, sampling.light_dirs[cfg],
                                                sampling.view_dirs[cfg]), ev)


def test_crop_and_downsample_views_work(btfs):
    d = btfs["leather"]
    np.testing.assert_allclose(d.crop(4, 2, 6, 5).to_array(), d.to_array()[2:7, 4:10], rtol=1e-6)
    ds = d.downsample(2).block(0, 0, 3, 3, [0, 5])
    ref = d.block(0, 0, 6, 6, [0, 5]).reshape(3, 2, 3, 2, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(ds, ref, rtol=1e-5)


# -- property-based ------------------------------------------------------------------------------

_PROP = {m: make_synthetic(m, 8, SMALL, seed=0) for m in MATERIALS}
_unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda v: 1e-6 < v[0] ** 2 + v[1] ** 2 + v[2] ** 2)


@settings(max_examples=60, deadline=None)
@given(material=st.sampled_from(MATERIALS), ty=st.integers(-20, 20), tx=st.integers(-20, 20), wi=_unit, wo=_unit)
def test_property_finite_nonnegative_zero_below(material, ty, tx, wi, wo):
    d = _PROP[material]
    v = d.evaluate([ty], [tx], [wi], [wo])
    assert np.all(np.isfinite(v)) and np.all(v >= 0)
    if wi[2] <= 0 or wo[2] <= 0:
        assert np.all(v == 0)
