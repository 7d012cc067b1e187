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
from trainer.core import closures, lobes
from trainer.core.asset import AssetError, read_asset, write_asset

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import bpy_scene as bs  # noqa: E402
from lobe_assets import random_lobe_decoder, with_lobes  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _asset(seed=0, ramps=1, **kw):
    a = bs.random_asset(6, latent_dim=4, hidden=(8,), seed=seed, name="tab")
    return with_lobes(a, lobes, seed=seed, hidden=(12, 12), ramps=ramps, **kw)


def test_a_lambertian_ramp_becomes_exactly_its_diffuse_colour_and_no_toon():
    knots = np.repeat((0.37 * np.arange(lobes.RAMP_KNOTS) / (lobes.RAMP_KNOTS - 1))[:, None], 3, axis=1)
    for size in (0.5, 0.85, 1.0):
        c, t = ct.ramp_to_closures(knots, size)
        np.testing.assert_allclose(c, 0.37, rtol=1e-6)
        np.testing.assert_allclose(t, 0.0, atol=1e-9)


def _ramp_values(knots, mu):
    return np.stack([np.interp(mu, np.arange(8) / 7.0, knots[:, ch]) for ch in range(knots.shape[1])], -1)


def test_ramp_fit_is_the_non_negative_least_squares_a_brute_force_search_finds():
    """(C, T) >= 0 minimizing int (ramp - C mu - T toon / 2)^2 dmu, against a grid search (random, peaked and
    falling ramps: the three sides of the quadrant all occur)."""
    rng = np.random.default_rng(0)
    mu = (np.arange(4000) + 0.5) / 4000
    cases = [rng.uniform(0, 1, (8, 3)), np.outer([0, 1.5, 1, 0.8, 0.7, 0.6, 0.6, 0.6], [1, 0.5, 0.2]),
             np.outer(np.arange(8) ** 2 / 49.0, [1, 1, 1])]
    sides = set()
    for knots in cases:
        knots[0] = 0.0
        for size in (0.6, 0.875, 1.0):
            c, t = ct.ramp_to_closures(knots, size)
            toon = ct.toon_intensity(size, mu) / 2
            ramp = _ramp_values(knots, mu)
            grid = np.linspace(0, 3, 301)
            for ch in range(3):
                def err(cc, tt, y=ramp[:, ch], toon=toon):
                    return np.mean((y - cc * mu - tt * toon) ** 2)
                best = min(err(cc, tt) for cc in grid for tt in grid[::3])
                assert err(c[ch], t[ch]) <= best + 1e-6, (knots[:, ch], size, c[ch], t[ch])
                sides.add((c[ch] > 1e-9, t[ch] > 1e-9))
    assert {(True, True), (True, False)} <= sides


def test_best_flat_size_finds_the_toon_size_that_made_the_ramps():
    mu = np.arange(8) / 7.0
    for size in (0.6, 0.75, 0.9):
        knots = 0.3 * mu[:, None] + 0.5 * ct.toon_intensity(size, mu)[:, None] * [0.4, 0.2, 0.1]
        knots[0] = 0.0
        # the knots sample the curve, so the fit is closest near (not always at) the size: within a step
        assert abs(ct.best_flat_size(knots[None]) - size) <= 0.026, size


def test_toon_twin_is_flat_at_size_one_and_a_cosine_weighted_unit_albedo():
    rng = np.random.default_rng(2)
    wi = rng.normal(size=(200000, 3))
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wi[:, 2] = np.abs(wi[:, 2])
    n = np.array([0.0, 0.0, 1.0])
    flat = closures.diffuse_toon(n, 1.0, 0.0, wi, n, n)
    np.testing.assert_allclose(flat[wi[:, 2] > 1e-6], 1 / (2 * np.pi), rtol=1e-12)
    for size, smooth in ((1.0, 0.0), (0.7, 0.3), (0.4, 0.6)):   # Size + Smooth = 1: albedo int I / (2 pi) dw
        f = closures.diffuse_toon(n, size, smooth, wi, n, n)
        albedo = 2 * np.pi * np.mean(f)
        want = np.mean(ct.toon_intensity(size, wi[:, 2]))
        assert albedo == pytest.approx(want, rel=1e-9)
    below = closures.diffuse_toon(n, 0.5, 0.5, [[0.0, 0.6, -0.8]], n, n)
    assert float(below[0]) == 0.0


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
                                                                          a.whitening.mean.reshape(-1, 3)),
                               a.closure_tables.flat_size)
        np.testing.assert_allclose(ct.lookup(a.closure_tables, d), want, atol=1e-4 * np.abs(want).max())
    low = ct.compute_tables(a.lobe_decoder, a.latents, a.whitening.mean, views=5, rank=1)
    d = ct.view_grid(5)[3]
    raw = lobes.evaluate_raw(a.lobe_decoder, a.latents.reshape(-1, k), d)
    want = ct.svm_channels(a.lobe_decoder.layout, lobes.lobe_params(a.lobe_decoder.layout, raw,
                                                                      a.whitening.mean.reshape(-1, 3)), low.flat_size)
    assert np.abs(ct.lookup(low, d) - want).max() > 1e-3 * np.abs(want).max()   # rank 1 is not (not vacuous)


def test_every_factorization_path_finds_the_same_truncated_svd(monkeypatch):
    """Few texels (texel Gram), few columns (column Gram) and the subspace iteration (many of both) agree."""
    rng = np.random.default_rng(1)
    n, g, c = 600, 25, 8
    a = (rng.normal(size=(n, 6)) * [5, 4, 3, 2, 1, 0.5]) @ rng.normal(size=(6, g * c))
    samples = (a + 0.05 * rng.normal(size=a.shape)).reshape(n, g, c).astype(np.float32)
    w = rng.uniform(0.1, 2.0, g)

    def error(max_eigh, rows=n):
        monkeypatch.setattr(ct, "FULL_EIGH_MAX", max_eigh)
        m, co, b = ct.factorize(samples[:rows], 4, chunk=128, weights=w)
        rec = m[:, None, :] + np.einsum("nk,kgc->ngc", co, b)
        return float(np.sum(w[None, :, None] * (rec - samples[:rows]) ** 2))

    column_gram, subspace = error(10_000), error(50)       # n > g c = 200: the column Gram, or iteration
    assert subspace == pytest.approx(column_gram, rel=1e-6)
    monkeypatch.setattr(ct, "FULL_EIGH_MAX", 10_000)
    assert error(10_000, rows=150) == pytest.approx(error(10_000, rows=150), rel=0)   # n < g c: texel Gram
    m, co, b = ct.factorize(samples[:150], 4, weights=w)
    rank3 = ct.factorize(samples[:150], 3, weights=w)
    rec4 = m[:, None, :] + np.einsum("nk,kgc->ngc", co, b)
    rec3 = rank3[0][:, None, :] + np.einsum("nk,kgc->ngc", rank3[1], rank3[2])
    assert np.sum((rec4 - samples[:150]) ** 2) < np.sum((rec3 - samples[:150]) ** 2)


def test_debiased_colours_keep_each_texels_average_after_the_clamp():
    a = _asset(seed=8)
    dec = a.lobe_decoder
    k = a.latents.shape[2]
    size = ct.fit_flat_size(dec, a.latents.reshape(-1, k), a.whitening.mean.reshape(-1, 3), 9)
    samples = ct.sample_channels(dec, a.latents.reshape(-1, k), a.whitening.mean.reshape(-1, 3), 9, size)
    layout = ct.TableLayout.for_lobes(dec.layout)
    mean, coeffs, basis = ct.factorize(samples, 2, weights=ct.view_weights(9))
    cols = layout.colour_indices()
    assert len(cols) == 9 and all(name.endswith(("_color", "_flat")) for name in
                                  (layout.to_json()["channels"][i] for i in cols))

    w = ct.view_weights(9)[None, :, None]

    def bias(m):
        rec = np.maximum(m[:, None, cols] + np.einsum("nk,kgc->ngc", coeffs, basis[:, :, cols]), 0.0)
        return float(np.abs(np.mean(rec * w, axis=1) - np.mean(samples[:, :, cols] * w, axis=1)).max())

    debiased = ct.debias_colours(samples, layout, mean, coeffs, basis, weights=ct.view_weights(9))
    before, after = bias(mean), bias(debiased)
    assert before > 1e-3 and after < 0.25 * before, (before, after)
    scalars = [i for i in range(samples.shape[2]) if i not in cols]
    np.testing.assert_array_equal(debiased[:, scalars], mean[:, scalars])


def test_view_weights_follow_what_a_camera_sees():
    w = ct.view_weights(17).reshape(17, 17)
    assert w.mean() == pytest.approx(1.0)
    assert w[8, 8] == w.max()                     # the normal view
    assert w[0, 0] == pytest.approx(w.min())      # the corners stand for the horizon
    assert w[8, 4] > w[8, 2] > w[8, 0]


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


@pytest.mark.parametrize("rank", [1, 4, 7])
def test_mix_chains_sum_the_tables_exactly_with_bounded_factors(rank):
    """The node group's Mix-node chains (closure_tables.MixChain) give the factorization's own sum, every
    chain factor |t| <= 1/2 (so no 1 - t comes near 0), and the tables it scales stay finite."""
    a = _asset(seed=5)
    t0 = a.closure_tables
    rng = np.random.default_rng(rank)
    h, w, c = t0.mean.shape
    m = 3
    tables = ct.ClosureTables(t0.layout, t0.mean, rng.normal(0.0, 3.0, (h, w, rank)).astype(np.float32),
                              rng.normal(0.0, 1.0, (m, rank) + t0.basis.shape[2:]).astype(np.float32), t0.flat_size,
                              rng.integers(0, m, (h, w)).astype(np.int32))
    chain = ct.MixChain.of(tables)
    assert np.abs(chain.mix).max() <= 0.5 + 1e-12
    assert np.isclose(np.abs(chain.mix[..., -1]).max(), 0.5)   # the last factor's scale is set by its largest c
    wo = rng.normal(size=(h * w, 3)) * [1.0, 1.0, 0.0] + [0.0, 0.0, 0.6]
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    texels = np.arange(h * w)
    got = chain.assemble(ct.basis_at(tables, wo, texels), texels)
    want = ct.lookup(tables, wo, texels)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


def test_tables_round_trip_through_the_asset_and_bad_files_are_named(tmp_path):
    a = _asset(seed=4, ramps=2)
    exact = read_asset(write_asset(a, tmp_path / "f.nbtf", half=False))
    path = write_asset(a, tmp_path / "t.nbtf")         # half="auto": float16 where each channel allows
    back = read_asset(path)
    storage = json.loads((path / "manifest.json").read_text())["files"]["closure_tables"]["storage"]
    for name in ("mean", "coeffs", "basis"):
        want = getattr(a.closure_tables, name)
        np.testing.assert_array_equal(getattr(exact.closure_tables, name), want)
        assert storage[name]["dtype"] == "float16" and np.load(path / "closure_tables.npz")[name].dtype == np.float16
        got = getattr(back.closure_tables, name)
        assert got.dtype == np.float32 and not np.array_equal(got, want)
        for c in range(want.shape[-1]):   # within 1e-3 of each channel's own scale (at least 0.01)
            w = want[..., c].astype(np.float64)
            scale = max(float(np.ptp(w)), float(np.max(np.abs(w))), 1e-2)
            assert float(np.max(np.abs(got[..., c] - w))) <= 1e-3 * scale
        assert storage[name]["half_max_abs_error"] == pytest.approx(float(np.max(np.abs(got - want))), rel=1e-6)
    big = _asset(seed=4, ramps=2)
    big.closure_tables.basis[..., 0] *= 1e8                # past float16's 65504: that array stays float32
    kept = json.loads((write_asset(big, tmp_path / "b.nbtf") / "manifest.json").read_text())
    assert kept["files"]["closure_tables"]["storage"]["basis"]["dtype"] == "float32"
    assert kept["files"]["closure_tables"]["storage"]["mean"]["dtype"] == "float16"
    small = _asset(seed=4, ramps=2)   # a ramp colour of ~1e-6 (Accurate's unused diffuse, ~1e-5): half's
    small.closure_tables.mean[..., 0] *= 1e-6   # subnormals hold it to 1e-8, within the floor's 1e-5
    path_s = write_asset(small, tmp_path / "s.nbtf")
    kept = json.loads((path_s / "manifest.json").read_text())
    assert kept["files"]["closure_tables"]["storage"]["mean"]["dtype"] == "float16"
    got = read_asset(path_s).closure_tables.mean[..., 0]
    assert float(np.max(np.abs(got - small.closure_tables.mean[..., 0]))) <= 1e-5
    assert back.closure_tables.layout == ct.TableLayout(2, True)
    assert back.closure_tables.flat_size == a.closure_tables.flat_size
    man = json.loads((path / "manifest.json").read_text())
    assert man["files"]["closure_tables"]["rank"] == ct.DEFAULT_RANK
    for bad in (2.0, "big", None):
        doc = json.loads((path / "manifest.json").read_text())
        doc["files"]["closure_tables"]["flat_size"] = bad
        (path / "manifest.json").write_text(json.dumps(doc))
        with pytest.raises(AssetError, match=r"closure_tables\.npz.*flat_size"):
            read_asset(path)
    (path / "manifest.json").write_text(json.dumps(man))

    arrays = dict(np.load(path / "closure_tables.npz"))
    np.savez(path / "closure_tables.npz", **{**arrays, "coeffs": arrays["coeffs"].astype(np.int16)})
    with pytest.raises(AssetError, match=r"closure_tables\.npz.*coeffs must be float16 or float32, got int16"):
        read_asset(path)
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
    r = subprocess.run([sys.executable, "-m", "trainer", "tables", str(path), "--views", "7", "--rank", "3",
                        "--clusters", "5"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert re.search(r"closure node group: 7 x 7 views, [1-5] texel clusters of rank 3", r.stdout + r.stderr)
    t = read_asset(path).closure_tables
    assert (t.views, t.rank) == (7, 3) and 1 < t.n_clusters <= 5
    bad = subprocess.run([sys.executable, "-m", "trainer", "tables", str(path), "--rank", "99"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "rank must be 1..16" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "trainer", "tables", str(path), "--clusters", "0"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "clusters must be 1..1024" in bad.stderr
    assert read_asset(path).closure_tables.rank == 3   # nothing lost


def test_older_tables_are_not_read_and_the_tables_command_replaces_them(tmp_path):
    """Tables written before the Toon lobes (no flat_size) have another channel layout: the asset reads without
    them (the builder then says to re-export, tests/blender/test_closure_nodes.py), never resampled."""
    path = write_asset(_asset(seed=7), tmp_path / "older.nbtf")
    man = json.loads((path / "manifest.json").read_text())
    del man["files"]["closure_tables"]["flat_size"]
    (path / "manifest.json").write_text(json.dumps(man))
    older = read_asset(path)
    assert older.closure_tables is None and "closure_tables" in older.manifest["files"]
    r = subprocess.run([sys.executable, "-m", "trainer", "tables", str(path)], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert read_asset(path).closure_tables is not None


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


def test_clustered_tables_fit_texels_of_distinct_materials_where_one_global_set_cannot():
    """Local PCA (factorize_clustered): 4 materials, each its own rank-1 view dependence times a per-texel
    strength. 4 clusters of rank 1 reproduce them (up to float32) and group each material's texels; one
    global rank-1 set cannot, and neither can rank 3."""
    rng = np.random.default_rng(0)
    n, g, c, m = 96, 25, 8, 4
    kind = rng.permutation(np.arange(n) % m)
    pattern = rng.normal(size=(m, g, c))
    samples = (rng.normal(size=(n, 1, c)) + rng.uniform(0.5, 2.0, (n, 1, 1)) * pattern[kind]).astype(np.float32)
    mean, coeffs, basis, labels = ct.factorize_clustered(samples, 1, m)
    rec = mean[:, None] + coeffs[:, :, None, None].__mul__(basis[labels]).sum(axis=1)
    assert np.abs(rec - samples).max() < 1e-4 * np.abs(samples).max()
    assert len({(a, b) for a, b in zip(kind, labels)}) == m          # one cluster a material
    for rank in (1, 3):
        gm, gc, gb = ct.factorize(samples, rank)
        glob = gm[:, None] + np.einsum("nk,kgc->ngc", gc, gb)
        assert np.abs(glob - samples).max() > 0.1 * np.abs(samples).max()
    again = ct.factorize_clustered(samples, 1, m)                     # a fixed seed: the same tables every run
    np.testing.assert_array_equal(again[3], labels)
    assert ct.factorize_clustered(samples, 1, 1000)[2].shape[0] <= n // ct.CLUSTER_TEXELS


def test_tables_of_one_cluster_written_before_the_clusters_still_load(tmp_path):
    """Assets of the previous version: a 4-D basis (rank, V, V, C), no clusters array, no manifest field. They
    load as one cluster and look up what they did; a clusters array that names a cluster the basis lacks is
    refused, naming the file."""
    a = _asset(seed=6, clusters=1)
    path = write_asset(a, tmp_path / "one.nbtf")
    arrays = dict(np.load(path / "closure_tables.npz"))
    want = ct.lookup(read_asset(path).closure_tables, [0.3, -0.2, 0.93])
    arrays["basis"] = arrays["basis"][0]
    del arrays["clusters"]
    np.savez(path / "closure_tables.npz", **arrays)
    man = json.loads((path / "manifest.json").read_text())
    del man["files"]["closure_tables"]["clusters"]
    (path / "manifest.json").write_text(json.dumps(man))
    back = read_asset(path).closure_tables
    assert back.n_clusters == 1 and back.basis.ndim == 5
    np.testing.assert_allclose(ct.lookup(back, [0.3, -0.2, 0.93]), want, rtol=1e-6)

    arrays["basis"] = arrays["basis"][None]
    arrays["clusters"] = np.full(arrays["mean"].shape[:2], 3, np.int32)
    np.savez(path / "closure_tables.npz", **arrays)
    with pytest.raises(AssetError, match=r"closure_tables\.npz.*clusters holds 3\.\.3, the basis has 1"):
        read_asset(path)
