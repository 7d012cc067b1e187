"""The lobe decoder of closure mode: layout, head ranges, numpy == torch, fit, asset round trip, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from lobe_assets import random_lobe_decoder

from trainer.core import lobes
from trainer.core.asset import Asset, read_asset, write_asset
from trainer.core.errors import AssetError
from trainer.core.preprocess import Whitening
from trainer.core.sampling import directions_from_angles, parse_spec

torch = pytest.importorskip("torch")
lt = pytest.importorskip("trainer.training.lobes_torch")


def _dirs(rng, n, max_theta=89.0):
    theta = np.radians(rng.uniform(0.0, max_theta, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    return directions_from_angles(theta, phi)


def test_layout_slices_cover_the_output_once():
    for ramps in range(0, 4):
        for spec in (True, False):
            if ramps == 0 and not spec:
                with pytest.raises(ValueError):
                    lobes.LobeLayout(ramps, spec)
                continue
            lay = lobes.LobeLayout(ramps, spec)
            used = np.zeros(lay.n_outputs, int)
            for s in lay.slices().values():
                used[s] += 1
            assert np.all(used == 1)
            assert lobes.LobeLayout.from_json(lay.to_json()) == lay
    with pytest.raises(ValueError):
        lobes.LobeLayout.from_json({"ramps": 99, "specular": True})
    with pytest.raises(ValueError):
        lobes.LobeLayout.from_json({"ramps": True, "specular": True})


def test_head_keeps_every_parameter_in_range_at_extremes():
    lay = lobes.LobeLayout(3, True)
    raw = np.array([[np.nan] * lay.n_outputs, [1e30] * lay.n_outputs, [-1e30] * lay.n_outputs,
                    [np.inf] * lay.n_outputs, [0.0] * lay.n_outputs])
    mean = np.array([[np.nan] * 3, [1e9] * 3, [-1e9] * 3, [0.0] * 3, [-2.0] * 3])
    p = lobes.lobe_params(lay, raw, mean)
    for key in ("ramp_colors", "ggx_tint"):
        assert np.all(np.isfinite(p[key])) and np.all(p[key] >= 0.0), key
    assert np.all((p["ggx_alpha"] >= lobes.ALPHA_MIN) & (p["ggx_alpha"] <= lobes.ALPHA_MAX))
    for key in ("ramp_axes", "ggx_normal", "ggx_tangent"):
        assert np.allclose(np.linalg.norm(p[key], axis=-1), 1.0), key
    cos_max_tilt = np.cos(np.radians(lobes.TILT_MAX_DEG))
    assert np.all(p["ramp_axes"][..., 2] >= cos_max_tilt - 1e-9)
    assert np.all(p["ggx_normal"][..., 2] >= cos_max_tilt - 1e-9)
    assert np.allclose(np.sum(p["ggx_normal"] * p["ggx_tangent"], -1), 0.0, atol=1e-12)
    f = lobes.reflectance(p, _dirs(np.random.default_rng(0), 5), _dirs(np.random.default_rng(1), 5))
    assert np.all(np.isfinite(f)) and np.all(f >= 0.0)


def test_ramp_zero_with_linear_knots_is_lambert():
    """Ramp 0 on the normal with knots a * i / 7 is exactly a Lambertian of albedo a (Cycles' ramp)."""
    rng = np.random.default_rng(2)
    n = 64
    a = np.array([0.8, 0.5, 0.2])
    params = {"ramp_axes": np.broadcast_to([0.0, 0.0, 1.0], (n, 1, 3)).copy(),
              "ramp_colors": np.broadcast_to(a * (np.arange(8) / 7.0)[:, None], (n, 1, 8, 3)).copy()}
    wi, wo = _dirs(rng, n), _dirs(rng, n)
    f = lobes.reflectance(params, wi, wo)
    np.testing.assert_allclose(f, a[None] * wi[:, 2:3] / np.pi, rtol=1e-9, atol=1e-12)


def test_ramps_fall_to_zero_at_grazing_light_whatever_the_decoder():
    """Knot i carries i / 7: no ramp can glow where captures have no light (beyond 75 degrees in UBO2014)."""
    rng = np.random.default_rng(9)
    dec = random_lobe_decoder(lobes, latent_dim=4, seed=4, ramps=3, specular=False, scale=3.0)
    z = rng.normal(size=(64, 4))
    mean = rng.normal(-1.0, 0.5, size=(64, 3))
    params = lobes.lobe_params(dec.layout, lobes.evaluate_raw(dec, z, [0.0, 0.0, 1.0]), mean)
    assert np.all(params["ramp_colors"][:, :, 0] == 0.0)
    theta, phi = np.meshgrid(np.radians(np.arange(0.0, 80.0, 10.0)), np.radians(np.arange(0.0, 360.0, 30.0)))
    lights = directions_from_angles(theta.ravel(), phi.ravel())
    peak = np.max([lobes.reflectance(params, wi, [0, 0, 1.0]) for wi in lights], axis=0)     # (64, 3)
    for az in np.radians(np.arange(0.0, 360.0, 30.0)):   # tilted ramps: Cycles' bump term damps them at Ng
        wi = directions_from_angles(np.radians([89.9]), np.array([az]))[0]
        assert np.all(lobes.reflectance(params, wi, [0, 0, 1.0]) <= 0.02 * peak + 1e-12)
    # equal raw knots on ramp 0 are a Lambertian: f_cos proportional to cos(theta_i)
    raw = np.zeros((1, lobes.LobeLayout(1, False).n_outputs))
    p1 = lobes.lobe_params(lobes.LobeLayout(1, False), raw, np.zeros((1, 3)))
    cos = np.array([0.2, 0.5, 0.9])
    f = np.stack([lobes.reflectance(p1, [np.sqrt(1 - c * c), 0.0, c], [0, 0, 1.0])[0] for c in cos])
    np.testing.assert_allclose(f[:, 0] / cos, f[0, 0] / cos[0], rtol=1e-9)


def test_below_horizon_is_zero():
    dec = random_lobe_decoder(lobes, latent_dim=4, seed=1)
    rng = np.random.default_rng(3)
    z = rng.normal(size=(4, 4))
    mean = np.zeros((4, 3))
    wi = np.array([[0, 0, 1.0], [0.6, 0, -0.8], [0, 0, 1.0], [1.0, 0, 0]])
    wo = np.array([[0.6, 0, -0.8], [0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0]])
    f = lobes.evaluate(dec, z, mean, wi, wo)
    assert np.all(f[[0, 1, 3]] == 0.0)
    assert np.all(f[2] > 0.0)


@pytest.mark.parametrize("layout", [(3, True), (0, True), (2, False)])
def test_torch_twin_equals_numpy(layout):
    rng = np.random.default_rng(4)
    dec = random_lobe_decoder(lobes, latent_dim=5, hidden=(12, 10), ramps=layout[0], specular=layout[1], seed=7)
    n = 400
    z = rng.normal(size=(n, 5))
    mean = rng.normal(-1.5, 1.0, size=(n, 3))
    wi, wo = _dirs(rng, n), _dirs(rng, n)
    ref = lobes.evaluate(dec, z, mean, wi, wo)
    mod = lt.LobeDecoder.from_weights(dec).double()
    zt, mt = torch.as_tensor(z), torch.as_tensor(mean)
    with torch.no_grad():
        raw = mod.raw(zt, torch.as_tensor(wo))
        np.testing.assert_allclose(raw.numpy(), lobes.evaluate_raw(dec, z, wo), rtol=1e-9, atol=1e-9)
        got = lt.reflectance(lt.lobe_params(dec.layout, raw, mt), torch.as_tensor(wi), torch.as_tensor(wo))
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-7, atol=1e-10)
    back = mod.float().to_weights()
    for a, b in zip(back.weights, dec.weights):
        np.testing.assert_array_equal(a, b)


def test_gradients_are_finite_at_grazing_angles():
    dec = random_lobe_decoder(lobes, latent_dim=4, seed=3)
    mod = lt.LobeDecoder.from_weights(dec).double()
    theta = np.radians(np.array([0.0, 45.0, 85.0, 89.9, 89.999]))
    wi = torch.as_tensor(directions_from_angles(theta, np.zeros(5)))
    wo = torch.as_tensor(directions_from_angles(theta[::-1].copy(), np.full(5, 2.0)))
    z = torch.zeros(5, 4, dtype=torch.float64, requires_grad=True)
    mean = torch.full((5, 3), -1.0, dtype=torch.float64)
    f = lt.reflectance(lt.lobe_params(dec.layout, mod.raw(z, wo), mean), wi, wo)
    loss = lt.whitened_log(f, mean, torch.ones_like(mean)).sum()
    loss.backward()
    assert torch.all(torch.isfinite(z.grad))
    for p in mod.parameters():
        assert torch.all(torch.isfinite(p.grad))


def _lambert_data(h=4, w=4, spec="grid:12,12", seed=0):
    """f_cos of a Lambertian texture with a light-dependent 'shadow' factor; whitened like prepare()."""
    from trainer.core.preprocess import log_transform

    rng = np.random.default_rng(seed)
    s = parse_spec(spec)
    albedo = rng.uniform(0.1, 0.9, (h, w, 1, 3))
    cos_i = np.maximum(s.light_dirs[:, 2], 0.0)[None, None, :, None]
    f = albedo * cos_i / np.pi * (0.5 + 0.5 * cos_i)      # darker at grazing light: what ramps express
    logf = log_transform(f)
    wh = Whitening.fit(logf)
    y = ((logf - wh.mean[:, :, None]) / wh.std[:, :, None]).astype(np.float32)
    return s, f, y, wh


def test_fit_lobes_learns_a_light_dependent_texture():
    s, f, y, wh = _lambert_data()
    cfg = lt.LobeConfig(latent_dim=4, hidden=[32, 32], ramps=1, specular=False, max_steps=400, progress=False,
                        batch_views=256, lights_per_view=8, lr=2e-2, val_every=100)
    res = lt.fit_lobes(y, s.light_dirs, s.view_dirs, wh.mean, wh.std, cfg, val=(y, s.light_dirs, s.view_dirs))
    assert res.decoder.layout == lobes.LobeLayout(1, False)
    H, W = f.shape[:2]
    pred = np.stack([lobes.evaluate(res.decoder, res.latents.reshape(H * W, -1), wh.mean.reshape(-1, 3),
                                    s.light_dirs[c], s.view_dirs[c]) for c in range(s.n_configs)], axis=1)
    err = np.sqrt(np.mean((pred.reshape(f.shape) - f) ** 2)) / np.sqrt(np.mean(f ** 2))
    assert err < 0.05, err
    assert res.stats["steps"] == 400 and res.stats["latents_trained"]


def test_fit_lobes_with_frozen_latents_keeps_them():
    s, f, y, wh = _lambert_data(seed=1)
    lat = np.random.default_rng(0).normal(size=(4, 4, 3)).astype(np.float32)
    cfg = lt.LobeConfig(max_steps=5, progress=False, batch_views=64, ramps=1)
    res = lt.fit_lobes(y, s.light_dirs, s.view_dirs, wh.mean, wh.std, cfg, latents=lat, train_latents=False)
    np.testing.assert_array_equal(res.latents, lat)
    assert res.decoder.latent_dim == 3 and not res.stats["latents_trained"]


def _asset(rng):
    s = parse_spec("grid:6,5")
    wh = Whitening(rng.normal(-2, 1, (5, 7, 3)).astype(np.float32), rng.uniform(0.2, 1.5, (5, 7, 3)).astype(np.float32))
    from lobe_assets import random_lobe_decoder as rld
    from test_asset import random_decoder

    return Asset(name="n", method="neural", height=5, width=7, sampling=s, cosine_included=True, texel_size_mm=0.1,
                 whitening=wh, latents=rng.normal(0, 1, (5, 7, 6)).astype(np.float32),
                 decoder=random_decoder(rng, 6), lobe_decoder=rld(lobes, latent_dim=6, seed=2))


def test_asset_round_trip_with_lobe_decoder(tmp_path):
    a = _asset(np.random.default_rng(5))
    p = write_asset(a, tmp_path / "a.nbtf")
    b = read_asset(p)
    assert b.lobe_decoder is not None and b.lobe_decoder.layout == a.lobe_decoder.layout
    for x, y in zip(a.lobe_decoder.weights, b.lobe_decoder.weights):
        np.testing.assert_array_equal(x, y)
    man = json.loads((p / "manifest.json").read_text())
    assert man["files"]["lobe_decoder"]["file"] == "lobes.npz"
    assert man["coefficients"]["decoder"] == a.decoder.n_parameters + a.lobe_decoder.n_parameters


def test_asset_without_lobes_reads_none(tmp_path):
    a = _asset(np.random.default_rng(6))
    a.lobe_decoder = None
    assert read_asset(write_asset(a, tmp_path / "a.nbtf")).lobe_decoder is None


@pytest.mark.parametrize("field,value,needle", [
    ("layout", {"ramps": 40, "specular": True}, "files.lobe_decoder.layout"),
    ("layout", "three", "files.lobe_decoder.layout"),
    ("activation", "swish", "files.lobe_decoder.activation"),
    ("latent_dim", 99, "files.lobe_decoder.latent_dim"),
    ("hidden", [3], "files.lobe_decoder.hidden"),
    ("file", "../x.npz", "lobe_decoder file name"),
])
def test_bad_lobe_fields_are_refused_naming_file_and_field(tmp_path, field, value, needle):
    p = write_asset(_asset(np.random.default_rng(7)), tmp_path / "a.nbtf")
    man = json.loads((p / "manifest.json").read_text())
    man["files"]["lobe_decoder"][field] = value
    (p / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(AssetError) as exc:
        read_asset(p)
    assert needle in str(exc.value)
    assert "a.nbtf" in str(exc.value)


def test_non_finite_lobe_weights_are_refused(tmp_path):
    p = write_asset(_asset(np.random.default_rng(8)), tmp_path / "a.nbtf")
    with np.load(p / "lobes.npz") as z:
        arrays = dict(z)
    arrays["W1"][0, 0] = np.nan
    np.savez_compressed(p / "lobes.npz", **arrays)
    with pytest.raises(AssetError) as exc:
        read_asset(p)
    assert "lobes.npz" in str(exc.value) and "non-finite" in str(exc.value)
