from __future__ import annotations

import numpy as np
import pytest

from trainer.core.dataset import DatasetInfo, DenseDataset
from trainer.core.errors import UsageError
from trainer.core.sampling import parse_spec


@pytest.fixture
def dense(rng):
    s = parse_spec("grid:4,3")
    return DenseDataset(rng.random((6, 5, s.n_configs, 3), dtype=np.float32), s,
                        DatasetInfo(cosine_included=True, texel_size_mm=0.2, source="random"))


def test_access_paths_agree(dense):
    a = dense.array
    np.testing.assert_array_equal(dense.to_array(), a)
    np.testing.assert_array_equal(dense.configuration(7), a[:, :, 7])
    np.testing.assert_array_equal(dense.abrdf(2, 3), a[2, 3])
    np.testing.assert_array_equal(dense.block(1, 2, 3, 2, [0, 5]), a[1:4, 2:4][:, :, [0, 5]])
    t = np.array([0, 7, 29])
    c = np.array([11, 0, 3])
    np.testing.assert_array_equal(dense.values(t, c), a[t // 5, t % 5, c])


def test_crop_and_downsample_views(dense):
    a = dense.array
    c = dense.crop(1, 2, 3, 4)
    assert (c.height, c.width) == (4, 3)
    np.testing.assert_array_equal(c.to_array(), a[2:6, 1:4])
    np.testing.assert_array_equal(c.values([0, 11], [1, 2]), a[[2, 5], [1, 3], [1, 2]])
    d = dense.downsample(2)
    assert (d.height, d.width) == (3, 2)
    expect = a[:6, :4].reshape(3, 2, 2, 2, -1, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(d.to_array(), expect, rtol=1e-6)
    np.testing.assert_allclose(d.values([3], [4]), expect[1, 1, 4][None], rtol=1e-6)
    assert d.texel_size_mm == pytest.approx(0.4)
    np.testing.assert_allclose(dense.crop(0, 0, 4, 4).downsample(2).to_array(), expect[:2], rtol=1e-6)


def test_config_subset_view(dense):
    sub = dense.with_sampling_subset([9, 2])
    assert sub.n_configs == 2
    np.testing.assert_array_equal(sub.to_array(), dense.array[:, :, [9, 2]])
    assert sub.sampling.light_theta[0] == dense.sampling.light_theta[9]


def test_sampler_is_uniform_and_reproducible(dense):
    t1, c1, v1 = dense.sample(20000, np.random.default_rng(5))
    t2, c2, v2 = dense.sample(20000, np.random.default_rng(5))
    np.testing.assert_array_equal(t1, t2)
    np.testing.assert_array_equal(v1, dense.array[t1 // 5, t1 % 5, c1])
    # chi-square-like check: every texel and configuration drawn about equally often
    counts_t = np.bincount(t1, minlength=dense.n_texels)
    counts_c = np.bincount(c1, minlength=dense.n_configs)
    assert counts_t.min() > 0.6 * counts_t.mean() and counts_t.max() < 1.4 * counts_t.mean()
    assert counts_c.min() > 0.8 * counts_c.mean() and counts_c.max() < 1.2 * counts_c.mean()
    _, c3, _ = dense.sample(1000, np.random.default_rng(1), configs=[3, 4])
    assert set(np.unique(c3)) == {3, 4}


def test_bad_requests_raise_usage_error(dense):
    with pytest.raises(UsageError, match="outside"):
        dense.crop(3, 0, 3, 2)
    with pytest.raises(UsageError):
        dense.values([30], [0])
    with pytest.raises(UsageError):
        dense.values([0], [12])
    with pytest.raises(UsageError):
        dense.downsample(0)
    with pytest.raises(UsageError):
        DenseDataset(np.zeros((2, 2, 5, 3)), dense.sampling)


def test_nbytes_expanded(dense):
    assert dense.nbytes_expanded == 6 * 5 * 12 * 3 * 4
