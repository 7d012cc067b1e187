"""The closure node group's tables (trainer.core.closure_tables): conversion, factorization, storage, bad input."""

from __future__ import annotations

import json
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

from trainer.core import closure_tables as ct
from trainer.core import lobes
from trainer.core.asset import AssetError, read_asset, write_asset

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import bpy_scene as bs  # noqa: E402
from lobe_assets import random_lobe_decoder, with_lobes  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _asset(seed=0, ramps=1, **kw):
    a = bs.random_asset(6, latent_dim=4, hidden=(8,), seed=seed, name="tab")
    return with_lobes(a, lobes, seed=seed, hidden=(12, 12), ramps=ramps, **kw)


def test_a_lambertian_ramp_becomes_exactly_its_diffuse_colour():
    knots = 0.37 * np.arange(lobes.RAMP_KNOTS) / (lobes.RAMP_KNOTS - 1)
    assert float(knots @ ct.RAMP_TO_DIFFUSE) == pytest.approx(0.37, rel=1e-6)
    flat = np.ones(lobes.RAMP_KNOTS)   # not Lambertian: least squares of 1 ~ C mu gives C = 3/2
    assert float(flat @ ct.RAMP_TO_DIFFUSE) == pytest.approx(1.5, rel=1e-4)


def test_glossy_inputs_invert_cycles_roughness_and_anisotropy_mapping():
    rng = np.random.default_rng(0)
    alpha = rng.uniform(lobes.ALPHA_MIN, lobes.ALPHA_MAX, size=(2000, 2))
    rough, aniso = ct.glossy_inputs(alpha)
    assert np.all(np.abs(aniso) < ct.ANISO_MAX)
    # exact but where |a| <= 1e-4, which Cycles renders isotropic (alpha_x = alpha_y = r: 1e-4 off)
    np.testing.assert_allclose(ct.glossy_alphas(rough, aniso), alpha, rtol=1.5e-4)
    # Cycles' own forward mapping, a >= 0: (r (1 - a), r / (1 - a)) with r = roughness^2
    np.testing.assert_allclose(ct.glossy_alphas(np.array([0.5]), np.array([0.5])), [[0.125, 0.5]])
    np.testing.assert_allclose(ct.glossy_alphas(np.array([0.5]), np.array([0.0])), [[0.25, 0.25]])


def test_tables_of_enough_rank_reproduce_the_decoder_exactly_at_the_grid_views():
    """3 x 3 texels: the residual has rank <= 9 <= 16, so the factorization is exact at the grid views."""
    a = with_lobes(bs.random_asset(3, latent_dim=4, hidden=(8,), seed=1), lobes, seed=1, hidden=(12, 12),
                   views=5, rank=16)
    k = a.latents.shape[2]
    g = np.linspace(-1.0, 1.0, 5)
    inside = (g[None, :] ** 2 + g[:, None] ** 2).ravel() <= 1.0 + 1e-9   # corner points sit on the horizon
    for d in ct.view_grid(5)[inside]:
        raw = lobes.evaluate_raw(a.lobe_decoder, a.latents.reshape(-1, k), d)
        want = ct.svm_channels(a.lobe_decoder.layout, lobes.lobe_params(a.lobe_decoder.layout, raw,
                                                                          a.whitening.mean.reshape(-1, 3)))
        np.testing.assert_allclose(ct.lookup(a.closure_tables, d), want, atol=1e-4 * np.abs(want).max())
    low = ct.compute_tables(a.lobe_decoder, a.latents, a.whitening.mean, views=5, rank=1)
    d = ct.view_grid(5)[3]
    raw = lobes.evaluate_raw(a.lobe_decoder, a.latents.reshape(-1, k), d)
    want = ct.svm_channels(a.lobe_decoder.layout, lobes.lobe_params(a.lobe_decoder.layout, raw,
                                                                      a.whitening.mean.reshape(-1, 3)))
    assert np.abs(ct.lookup(low, d) - want).max() > 1e-3 * np.abs(want).max()   # rank 1 is not (not vacuous)


def test_reflectance_of_a_lambertian_lobe_set_equals_the_lobe_model():
    """Ramp knots a i / 7 and no GGX: the node group's Diffuse closure is the closure model exactly."""
    dec = random_lobe_decoder(lobes, latent_dim=4, hidden=(8,), ramps=1, specular=False, seed=3)
    dec.weights[-1][:] = 0.0
    dec.biases[-1][:] = 0.4                      # every knot softplus(0.4): a Lambertian ramp
    a = bs.random_asset(4, latent_dim=4, hidden=(8,), seed=3)
    a.lobe_decoder = dec
    t = ct.compute_tables(dec, a.latents, a.whitening.mean, views=5, rank=2)
    rng = np.random.default_rng(1)
    wi = rng.normal(size=(16, 3))
    wi[:, 2] = np.abs(wi[:, 2])
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo = np.array([0.3, -0.2, 0.93])
    wo /= np.linalg.norm(wo)
    k = a.latents.shape[2]
    for d in wi:
        ref = lobes.evaluate(dec, a.latents.reshape(-1, k), a.whitening.mean.reshape(-1, 3), d, wo)
        np.testing.assert_allclose(ct.reflectance(t, d, wo), ref, rtol=5e-3, atol=1e-7)


def test_lookup_is_bilinear_and_continuous_between_grid_points():
    t = _asset(seed=2).closure_tables
    phi = np.radians(35.0)
    thetas = np.radians(np.linspace(0.0, 80.0, 801))
    wo = np.stack([np.sin(thetas) * np.cos(phi), np.sin(thetas) * np.sin(phi), np.cos(thetas)], axis=1)
    vals = np.stack([ct.lookup(t, d, texels=np.array([5]))[0] for d in wo])
    steps = np.abs(np.diff(vals, axis=0)).max(axis=0)
    spread = vals.max(axis=0) - vals.min(axis=0)
    assert np.all(steps <= 0.02 * spread + 1e-9)   # a nearest-point lookup jumps by a grid step's change


def test_tables_round_trip_through_the_asset_and_bad_files_are_named(tmp_path):
    a = _asset(seed=4, ramps=2)
    path = write_asset(a, tmp_path / "t.nbtf")
    back = read_asset(path)
    for name in ("mean", "coeffs", "basis"):
        np.testing.assert_array_equal(getattr(back.closure_tables, name), getattr(a.closure_tables, name))
    assert back.closure_tables.layout == ct.TableLayout(2, True)
    man = json.loads((path / "manifest.json").read_text())
    assert man["files"]["closure_tables"]["rank"] == ct.DEFAULT_RANK

    arrays = dict(np.load(path / "closure_tables.npz"))
    arrays["basis"][0, 0, 0, 0] = np.nan
    np.savez(path / "closure_tables.npz", **arrays)
    with pytest.raises(AssetError, match=r"closure_tables\.npz.*NaN"):
        read_asset(path)
    arrays["basis"] = arrays["basis"][:, :, :3]
    np.savez(path / "closure_tables.npz", **arrays)
    with pytest.raises(AssetError, match=r"closure_tables\.npz.*basis has shape"):
        read_asset(path)
    (path / "closure_tables.npz").unlink()
    with pytest.raises(AssetError, match="closure_tables"):
        read_asset(path)


def test_tables_command_adds_tables_to_an_old_asset(tmp_path):
    a = _asset(seed=5, tables=False)
    path = write_asset(a, tmp_path / "old.nbtf")
    assert read_asset(path).closure_tables is None
    r = subprocess.run([sys.executable, "-m", "trainer", "tables", str(path), "--views", "7", "--rank", "3"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert re.search(r"closure node group: 7 x 7 views, rank 3", r.stdout + r.stderr)
    t = read_asset(path).closure_tables
    assert (t.views, t.rank) == (7, 3)
    bad = subprocess.run([sys.executable, "-m", "trainer", "tables", str(path), "--rank", "99"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "rank must be 1..16" in bad.stderr
    assert read_asset(path).closure_tables.rank == 3   # nothing lost


def test_closure_shader_uses_only_what_osl_on_optix_has():
    """No trace() (OptiX OSL lacks it) and only closures of Cycles' GPU closure template."""
    from osl import closure_shader

    src = closure_shader.generate_closure_shader(_asset(seed=6, ramps=3).lobe_decoder)
    assert "trace(" not in src
    template = (ROOT / ".venv/lib/python3.11/site-packages/bpy/5.0/scripts/addons_core/cycles/source/kernel/osl/"
                "closures_template.h")
    used = set(re.findall(r"\b(diffuse_ramp|phong_ramp|microfacet|sheen|diffuse|oren_nayar)\s*\(", src))
    assert used == {"diffuse_ramp", "microfacet"}
    if template.exists():
        text = template.read_text()
        for name in used:
            assert re.search(rf"OSL_CLOSURE_STRUCT_BEGIN\(\w+, {name}\)", text), name
