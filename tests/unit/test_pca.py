"""PCA of the whitened ABRDF matrix (trainer.fitting.pca) and data preparation (trainer.fitting.prepare)."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from trainer.core.dataset import DatasetInfo, DenseDataset
from trainer.core.errors import BTFFormatError, UsageError
from trainer.core.preprocess import Whitening, log_transform
from trainer.core.sampling import parse_spec
from trainer.fitting.pca import fit_pca
from trainer.fitting.prepare import prepare, split_configs


def low_rank(rng, h, w, c, rank, noise=1e-3):
    a = rng.standard_normal((h * w, rank)) @ rng.standard_normal((rank, c * 3))
    return (a + noise * rng.standard_normal(a.shape)).reshape(h, w, c, 3).astype(np.float32)


def dense(rng, h=6, w=5, spec="grid:5,4"):
    s = parse_spec(spec)
    v = np.exp(rng.normal(-2, 0.7, size=(h, w, s.n_configs, 3))).astype(np.float32)
    return DenseDataset(v, s, DatasetInfo(source="test dense"))


# -- PCA --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(6, 5, 7), (20, 30, 4)])   # T < D (Gram of rows), D < T (Gram of columns)
def test_full_rank_reconstructs_exactly(rng, shape):
    h, w, c = shape
    v = rng.standard_normal((h, w, c, 3)).astype(np.float32)
    k = min(h * w, c * 3)
    m = fit_pca(v, k, seed=0, method="exact")
    np.testing.assert_allclose(m.reconstruct(), v, atol=2e-4)
    b = m.basis.reshape(k, -1).astype(np.float64)
    np.testing.assert_allclose(b @ b.T, np.eye(k), atol=1e-5)
    assert m.coeffs.shape == (h, w, k) and m.mean.shape == (c, 3)


def test_matches_numpy_svd_and_signs_are_deterministic(rng):
    v = low_rank(rng, 10, 12, 9, rank=6, noise=0.05)
    x = v.reshape(120, 27).astype(np.float64)
    s_ref = np.linalg.svd(x - x.mean(0), compute_uv=False)
    m1 = fit_pca(v, 5, seed=0)
    m2 = fit_pca(v, 5, seed=7)
    np.testing.assert_allclose(m1.singular_values, s_ref[:5], rtol=1e-6)
    np.testing.assert_array_equal(m1.basis, m2.basis)
    b = m1.basis.reshape(5, -1)
    assert np.all(b[np.arange(5), np.argmax(np.abs(b), axis=1)] > 0)
    # sign-flipped data gives the same basis (signs fixed by the data's structure, not the solver)
    m3 = fit_pca(-v, 5, seed=0)
    np.testing.assert_allclose(np.abs(m3.basis), np.abs(m1.basis), atol=1e-5)
    assert np.all(m3.basis.reshape(5, -1)[np.arange(5), np.argmax(np.abs(b), axis=1)] > 0)


def test_randomized_agrees_with_exact(rng):
    v = low_rank(rng, 16, 16, 40, rank=8, noise=1e-3)
    ex = fit_pca(v, 8, seed=0, method="exact")
    rnd = fit_pca(v, 8, seed=0, method="randomized")
    np.testing.assert_allclose(rnd.singular_values, ex.singular_values, rtol=1e-4)
    np.testing.assert_allclose(rnd.basis, ex.basis, atol=1e-3)
    np.testing.assert_allclose(rnd.reconstruct(), ex.reconstruct(), atol=1e-3)
    again = fit_pca(v, 8, seed=0, method="randomized")
    np.testing.assert_array_equal(again.coeffs, rnd.coeffs)


def test_bad_k_is_a_usage_error(rng):
    v = rng.standard_normal((2, 2, 3, 3)).astype(np.float32)
    with pytest.raises(UsageError, match="exceeds the rank bound 4"):
        fit_pca(v, 5)
    with pytest.raises(UsageError, match="at least 1"):
        fit_pca(v, 0)
    with pytest.raises(UsageError):
        fit_pca(v, -3)


def test_degenerate_single_texel_and_single_configuration(rng):
    one = rng.standard_normal((1, 1, 7, 3)).astype(np.float32)
    m = fit_pca(one, 1)
    assert m.singular_values[0] == 0
    np.testing.assert_allclose(m.reconstruct(), one, atol=1e-6)
    with pytest.raises(UsageError):
        fit_pca(one, 2)
    single = rng.standard_normal((4, 4, 1, 3)).astype(np.float32)
    m = fit_pca(single, 3)
    np.testing.assert_allclose(m.reconstruct(), single, atol=1e-5)
    zeros = np.zeros((3, 3, 4, 3), np.float32)       # constant data: rank 0, exact via the mean
    m = fit_pca(zeros, 2)
    np.testing.assert_allclose(m.reconstruct(), zeros)
    b = m.basis.reshape(2, -1).astype(np.float64)
    np.testing.assert_allclose(b @ b.T, np.eye(2), atol=1e-6)


def test_explained_variance_and_nonfinite_rejected(rng):
    v = low_rank(rng, 8, 8, 6, rank=3, noise=1e-4)
    m = fit_pca(v, 3)
    assert 0.999 < m.explained_variance_ratio.sum() <= 1.0 + 1e-9
    v[0, 0, 0, 0] = np.nan
    with pytest.raises(UsageError):
        fit_pca(v, 2)


# -- split and prepare ---------------------------------------------------------------------------
def test_split_configs_deterministic_and_disjoint():
    tr, ho = split_configs(100, 0.2, seed=3)
    tr2, ho2 = split_configs(100, 0.2, seed=3)
    np.testing.assert_array_equal(tr, tr2)
    np.testing.assert_array_equal(ho, ho2)
    assert ho.size == 20 and tr.size == 80
    assert np.intersect1d(tr, ho).size == 0 and np.union1d(tr, ho).size == 100
    assert not np.array_equal(split_configs(100, 0.2, seed=4)[1], ho)
    tr, ho = split_configs(1, 0.5, seed=0)             # never leaves training empty
    assert tr.size == 1 and ho.size == 0
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(UsageError):
            split_configs(10, bad, 0)


def test_prepare_matches_whitening_on_the_full_array(rng):
    ds = dense(rng, 9, 4)
    cfg = np.array([0, 3, 5, 7, 11, 19])
    p = prepare(ds, cfg, rows=2)
    full = ds.to_array()[:, :, cfg]
    wh = Whitening.fit(log_transform(full))
    np.testing.assert_allclose(p.whitening.mean, wh.mean, atol=1e-6)
    np.testing.assert_allclose(p.whitening.std, wh.std, atol=1e-6)
    np.testing.assert_allclose(p.values, wh.forward(full), atol=1e-5)
    assert p.values.dtype == np.float32 and p.values.shape == (9, 4, 6, 3)
    np.testing.assert_allclose(p.light_dirs, ds.sampling.light_dirs[cfg])
    # with a given whitening (held-out configurations)
    q = prepare(ds, [1, 2], whitening=p.whitening)
    np.testing.assert_allclose(q.values, wh.forward(ds.to_array()[:, :, [1, 2]]), atol=1e-5)
    with pytest.raises(UsageError):
        prepare(ds, [1], whitening=Whitening(wh.mean[:2], wh.std[:2]))


def test_prepare_nonfinite_error_or_sanitize(rng):
    ds = dense(rng, 6, 5)
    ds.array[1, 2, 3, 0] = np.nan
    ds.array[5, 0, 0, 2] = np.inf
    with pytest.raises(BTFFormatError, match=r"test dense.*2 non-finite"):
        prepare(ds, rows=1)
    p = prepare(ds, sanitize=True, rows=1)
    assert p.n_sanitized == 2 and np.all(np.isfinite(p.values))


def test_prepare_peak_memory_below_twice_the_prepared_size(rng):
    s = parse_spec("grid:20,20")
    ds = DenseDataset(np.exp(rng.normal(-2, 1, (64, 16, s.n_configs, 3))).astype(np.float32), s)
    cfg = np.arange(0, s.n_configs, 2)
    tracemalloc.start()
    p = prepare(ds, cfg)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak <= 2 * p.values.nbytes, (peak, p.values.nbytes)
