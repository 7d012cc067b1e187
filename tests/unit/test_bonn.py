"""Bonn .btf reader and writers: round trips, hand-built files checked by hand, orientation, laziness."""

from __future__ import annotations

import bz2
import math
import struct
import tracemalloc

import numpy as np
import pytest

from trainer.core.dataset import DatasetInfo, DenseDataset
from trainer.core.errors import BTFFormatError
from trainer.core.sampling import AngularSampling
from trainer.formats import open_btf, write_btf
from trainer.formats.bonn import ORIENTATIONS, FactorizedBonnDataset, read_bonn, write_bdi, write_dfmf

EPS = 1e-5
YUV = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])


# -- hand-written byte layouts (independent of the module's own packers) -------------------------
def meta(version=4, cosine_flag=0, ppmm=10.0, xml=b"<m/>", channels=(b"R", b"G", b"B")) -> bytes:
    body = struct.pack("<I", version) + b"setup".ljust(80, b"\0") + b"sensor".ljust(80, b"\0")
    body += b"lamp".ljust(80, b"\0") + struct.pack("<4f", ppmm, 1.0, 1.0, 1.0)
    if version > 1:
        body += struct.pack("<I", cosine_flag)
    if version > 2:
        body += struct.pack("<I", len(xml)) + xml
    if version > 3:
        body += struct.pack("<I", len(channels)) + b"".join(struct.pack("<I", len(c)) + c for c in channels)
    return struct.pack("<I", 4 + len(body)) + body


def sampling_bytes(lights, views) -> bytes:
    out = struct.pack("<I", len(views))
    for tv, pv in views:
        out += struct.pack("<ffI", tv, pv, len(lights)) + b"".join(struct.pack("<ff", t, p) for t, p in lights)
    return out


def factor_bytes(u: np.ndarray, sxv: np.ndarray, ss: int = 4) -> bytes:
    dt = {2: "<f2", 4: "<f4", 8: "<f8"}[ss]
    k = u.shape[1]
    return (struct.pack("<BIII", ss, k, u.shape[0], sxv.shape[0]) + np.ones(k, dt).tobytes()
            + np.asarray(u, dt).tobytes() + np.asarray(sxv, dt).tobytes())


def dfmf_bytes(h, w, lights, views, factors, model=0, cosine_flag=0, version=4, ss=4, n_rot=0) -> bytes:
    out = b"!DFMF08FCR" + meta(version, cosine_flag) + sampling_bytes(lights, views) + struct.pack("<II", w, h)
    out += struct.pack("<I", n_rot) + np.tile(np.eye(3, dtype="<f4").ravel(), n_rot).tobytes()
    ncomp = max(u.shape[1] for u, _ in factors)
    out += struct.pack("<Ii3f9f", ncomp, model, 0, 0, 0, *np.eye(3).ravel())
    return out + b"".join(factor_bytes(u, s, ss) for u, s in factors)


def small_dataset(rng, h=5, w=7, nl=6, nv=4, low=0.1, high=1.0, **info):
    s = AngularSampling.product(rng.uniform(0, 1.3, nl), rng.uniform(-3, 3, nl),
                                rng.uniform(0, 1.3, nv), rng.uniform(-3, 3, nv))
    vals = rng.uniform(low, high, (h, w, s.n_configs, 3)).astype(np.float32)
    return DenseDataset(vals, s, DatasetInfo(**info))


def assert_close(got, want, rel):
    want = np.asarray(want, np.float64)
    np.testing.assert_allclose(got, want, rtol=rel, atol=rel * float(np.abs(want).max()))


# -- round trips ----------------------------------------------------------------------------------
@pytest.mark.parametrize("model", [0, 11, 12])
def test_dfmf_round_trip_f32(tmp_path, rng, model):
    ds = small_dataset(rng)
    path = write_dfmf(ds, tmp_path / f"m{model}.btf", color_model=model)
    back = read_bonn(path)
    assert isinstance(back, FactorizedBonnDataset)
    assert (back.height, back.width, back.n_configs) == (5, 7, 24)
    assert back.sampling == ds.sampling and back.sampling.is_product
    assert back.info.extra["color_model"] == model and back.info.extra["ncomp"] == [24, 24, 24]
    assert_close(back.to_array(), ds.array, 1e-5)
    t = rng.integers(0, 35, 200)
    c = rng.integers(0, 24, 200)
    assert_close(back.values(t, c), ds.array.reshape(35, 24, 3)[t, c], 1e-5)
    assert_close(back.block(1, 2, 3, 4, [5, 0, 7]), ds.array[1:4, 2:6][:, :, [5, 0, 7]], 1e-5)


def test_dfmf_round_trip_f16_f64_and_dispatch(tmp_path, rng):
    ds = small_dataset(rng)
    back16 = read_bonn(write_dfmf(ds, tmp_path / "h.btf", scalar_size=2))
    assert back16.info.extra["scalar_size"] == [2, 2, 2]
    assert_close(back16.to_array(), ds.array, 1e-3)
    path64 = write_btf(ds, tmp_path / "d.btf", "dfmf", scalar_size=8)
    back64 = open_btf(path64)
    assert back64.factors[0][0].dtype == np.float64
    assert_close(back64.to_array(), ds.array, 1e-6)


def test_dfmf_truncated_rank_exact_on_low_rank_data(tmp_path, rng):
    s = AngularSampling.product([0.1, 0.5, 0.9], [0, 1, 2], [0.2, 0.4], [0.5, -0.5])
    a = rng.uniform(0.5, 1, (4 * 6, 2, 3))
    b = rng.uniform(0.5, 1, (2, 6, 3))
    vals = np.einsum("tkc,knc->tnc", a, b).reshape(4, 6, 6, 3).astype(np.float32)
    back = read_bonn(write_dfmf(DenseDataset(vals, s), tmp_path / "r2.btf", ncomp=2))
    assert back.info.extra["ncomp"] == [2, 2, 2]
    assert_close(back.to_array(), vals, 1e-5)
    # a rank-1 truncation is not exact, and is the best rank-1 fit (sanity, not precision)
    back1 = read_bonn(write_dfmf(DenseDataset(vals, s), tmp_path / "r1.btf", ncomp=1))
    err = np.abs(back1.to_array() - vals).max()
    assert 0 < err < 0.5 * vals.max()


def test_bdi_round_trip(tmp_path, rng):
    ds = small_dataset(rng, texel_size_mm=0.25)
    path = write_bdi(ds, tmp_path / "b.btf", lines_per_chunk=2)
    back = read_bonn(path)
    assert back.info.extra["compression"] == 0 and back.info.extra["lines_per_chunk"] == 2
    assert back.texel_size_mm == pytest.approx(0.25)
    assert back.sampling == ds.sampling
    assert_close(back.to_array(), ds.array, 1e-3)
    t = rng.integers(0, 35, 100)
    c = rng.integers(0, 24, 100)
    assert_close(back.values(t, c), ds.array.reshape(35, 24, 3)[t, c], 1e-3)
    assert_close(back.block(3, 1, 2, 5, [23, 2]), ds.array[3:5, 1:6][:, :, [23, 2]], 1e-3)
    assert not (tmp_path / "b.btf.tmp").exists() and not list(tmp_path.glob(".b.btf.tmp-*"))


def test_cosine_flag_round_trip(tmp_path, rng):
    ds = small_dataset(rng, cosine_included=True)
    cos_l = np.cos(ds.sampling.light_theta)
    expected = ds.array / cos_l[None, None, :, None]
    for name, writer in (("d.btf", write_dfmf), ("b.btf", write_bdi)):
        back = read_bonn(writer(ds, tmp_path / name))
        assert back.info.extra["cosine_flag"] is True and back.cosine_included is False
        assert_close(back.to_array(), expected, 1e-3)
    # forcing the flag off stores cosine-free values; forcing it on (dataset without cosine) multiplies
    back = read_bonn(write_dfmf(ds, tmp_path / "off.btf", cosine_flag=False))
    assert back.info.extra["cosine_flag"] is False
    assert_close(back.to_array(), expected, 1e-5)
    plain = small_dataset(rng)
    back = read_bonn(write_dfmf(plain, tmp_path / "on.btf", cosine_flag=True))
    assert back.info.extra["cosine_flag"] is True
    assert_close(back.to_array(), plain.array, 1e-5)


def test_writers_need_product_sampling(tmp_path, rng):
    s = AngularSampling.sparse_irregular(10, seed=1)
    ds = DenseDataset(np.ones((2, 2, 10, 3), np.float32), s)
    for writer in (write_dfmf, write_bdi):
        with pytest.raises(BTFFormatError, match="product"):
            writer(ds, tmp_path / "x.btf")
    assert not list(tmp_path.iterdir())


def test_writer_refuses_non_finite_and_leaves_no_file(tmp_path, rng):
    ds = small_dataset(rng)
    ds.array[0, 0, 0, 0] = np.nan
    with pytest.raises(BTFFormatError, match="non-finite"):
        write_dfmf(ds, tmp_path / "x.btf")
    assert not list(tmp_path.iterdir())


# -- hand-built files -----------------------------------------------------------------------------
def test_dfmf_hand_built_model11_cosine(tmp_path):
    """2 x 3 texels, 2 lights x 1 view, rank 1, colour model 11, cosine flag set."""
    h, w = 2, 3
    theta1 = math.pi / 3
    lights = [(0.0, 0.0), (theta1, 0.5)]
    views = [(0.25, -1.0)]
    u = [np.array([[1.0], [0.5]]), np.array([[0.25], [-0.5]]), np.array([[0.125], [1.0]])]
    sxv = [np.array([[-1.0], [-0.5], [0.0], [0.25], [0.5], [1.0]]),
           np.array([[0.5], [0.25], [-0.25], [0.0], [1.0], [-1.0]]),
           np.array([[0.0], [1.0], [0.5], [-0.5], [0.25], [0.75]])]
    path = tmp_path / "hand11.btf"
    path.write_bytes(dfmf_bytes(h, w, lights, views, list(zip(u, sxv)), model=11, cosine_flag=1, n_rot=2))
    ds = read_bonn(path)
    assert ds.info.extra["cosine_flag"] is True and ds.cosine_included is False
    assert ds.info.extra["n_rotations"] == 2 and ds.rotations.shape == (2, 3, 3)
    assert ds.texel_size_mm == pytest.approx(0.1)
    assert ds.info.extra["measurement_setup"] == "setup" and ds.info.extra["xml"] == "<m/>"
    assert "DFMF, colour model 11" in ds.source and str(path) in ds.source
    got = ds.to_array()
    cos1 = math.cos(float(np.float32(theta1)))
    for y in range(h):
        for x in range(w):
            r = x * h + y                                   # btflib texel row
            for l, cos_l in ((0, 1.0), (1, cos1)):
                c0, c1, c2 = (u[c][l, 0] * sxv[c][r, 0] for c in range(3))
                lum = math.exp(c0) - EPS
                uu, vv = c1 * (lum + EPS), c2 * (lum + EPS)
                rgb = (lum + 1.13983 * vv, lum - 0.39465 * uu - 0.5806 * vv, lum + 2.03211 * uu)
                np.testing.assert_allclose(got[y, x, l], np.array(rgb) / cos_l, rtol=1e-6, atol=1e-7)
                np.testing.assert_allclose(ds.values([y * w + x], [l])[0], got[y, x, l], rtol=1e-6)


def test_dfmf_hand_built_model12_and_pca_meta_v1(tmp_path):
    lights, views = [(0.0, 0.0)], [(0.0, 0.0)]
    f = [(np.array([[1.0]]), np.array([[0.5], [-2.0]])), (np.array([[2.0]]), np.array([[0.0], [1.0]])),
         (np.array([[-1.0]]), np.array([[0.25], [0.75]]))]
    p12 = tmp_path / "m12.btf"
    p12.write_bytes(dfmf_bytes(1, 2, lights, views, f, model=12, version=1))
    got = read_bonn(p12).to_array()[0, :, 0]
    want = np.exp(np.array([[0.5, 0.0, -0.25], [-2.0, 2.0, -0.75]])) - EPS
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # model 3: x @ M + mean, with the mean and transform from the header
    raw = bytearray(dfmf_bytes(1, 2, lights, views, f, model=3, version=2))
    m = np.array([[1, 2, 0], [0, 1, 0], [0, 0, 3]], np.float64)
    off = raw.index(struct.pack("<i", 3), len(raw) - 200)
    raw[off + 4:off + 52] = struct.pack("<3f9f", 0.5, 0.0, -1.0, *m.ravel())
    p3 = tmp_path / "m3.btf"
    p3.write_bytes(bytes(raw))
    x = np.array([[0.5, 0.0, -0.25], [-2.0, 2.0, -0.75]])
    np.testing.assert_allclose(read_bonn(p3).to_array()[0, :, 0], x @ m + [0.5, 0.0, -1.0], rtol=1e-6)


def test_fmf12_hand_built_heightmap_dynamic_range(tmp_path):
    """2 x 2 texels, 1 light x 2 views, rank 1; header version 2: DRR on, 3 x 2 height map."""
    h, w, nl, nv = 2, 2, 1, 2
    u = np.arange(1, 3 * nl * nv + 1, dtype=np.float64).reshape(-1, 1) * 0.125   # row (v*nL + l)*3 + c
    sxv = np.array([[1.0], [-1.0], [0.5], [2.0]])
    heightmap = np.arange(6, dtype="<f2").reshape(2, 3)
    body = struct.pack("<BI", 2, 1) + struct.pack("<II", 3, 2) + heightmap.tobytes()
    body += struct.pack("<I", 1) + factor_bytes(u, sxv)
    data = (b"!FMF12FCER" + meta(3, cosine_flag=0, ppmm=0.0) + sampling_bytes([(0.5, 0.0)], [(0.0, 0.0), (1.0, 2.0)])
            + struct.pack("<II", w, h) + struct.pack("<I", 0) + body)
    path = tmp_path / "fmf12.btf"
    path.write_bytes(data)
    ds = read_bonn(path)
    assert ds.info.extra["header_version"] == 2 and ds.info.extra["dynamic_range_reduction"] == 1
    assert ds.texel_size_mm is None
    np.testing.assert_array_equal(ds.heightmap, heightmap.astype(np.float32))
    got = ds.to_array()
    for y in range(h):
        for x in range(w):
            for v in range(nv):
                for c in range(3):
                    want = math.exp(u[(v * nl + 0) * 3 + c, 0] * sxv[x * h + y, 0]) - EPS
                    assert got[y, x, v, c] == pytest.approx(want, rel=1e-6)
    # the old header (no version byte, no R): same factors, no DRR
    old = (b"!FMF06FC" + meta(1) + sampling_bytes([(0.5, 0.0)], [(0.0, 0.0), (1.0, 2.0)])
           + struct.pack("<II", w, h) + struct.pack("<I", 1) + factor_bytes(u, sxv))
    path_old = tmp_path / "fmf06.btf"
    path_old.write_bytes(old)
    got = read_bonn(path_old).to_array()
    assert got[1, 0, 1, 2] == pytest.approx(u[5, 0] * sxv[1, 0])


def _bdi_bytes(h, w, lines, compression, mask, chunks, nl=1, nv=1) -> bytes:
    out = (b"!BDIF06R2!" + meta(4) + sampling_bytes([(0.1 * i, 0.0) for i in range(nl)],
                                                  [(0.2 * i, 1.0) for i in range(nv)])
           + struct.pack("<II", w, h) + struct.pack("<IB", lines, compression)
           + np.asarray(mask, np.uint8).tobytes() + struct.pack("<I", 0))
    return out + b"".join(struct.pack("<I", len(c)) + c for c in chunks)


def test_bdi_sparse_hand_built(tmp_path):
    """2 x 2 texels, 1 config, one line per chunk, mask [[1, 0], [1, 1]]: texel (0, 1) is not stored."""
    mask = [[1, 0], [1, 1]]
    c0 = np.array([1.0, 2.0, 3.0], "<f2").tobytes()                       # texel (0, 0)
    c1 = np.array([4.0, 5.0, 6.0, 7.0, 8.0, 9.0], "<f2").tobytes()        # texels (1, 0), (1, 1)
    path = tmp_path / "sparse.btf"
    path.write_bytes(_bdi_bytes(2, 2, 1, 2, mask, [c0, c1]))
    ds = read_bonn(path)
    assert ds.info.extra["compression"] == 2 and ds.info.extra["masked_texels"] == 1
    want = np.array([[[1, 2, 3], [0, 0, 0]], [[4, 5, 6], [7, 8, 9]]], np.float32)
    np.testing.assert_array_equal(ds.to_array()[:, :, 0], want)
    np.testing.assert_array_equal(ds.values([0, 1, 2, 3], [0, 0, 0, 0]), want.reshape(4, 3))


def test_bdi_bzip2_hand_built(tmp_path):
    vals = np.arange(2 * 3 * 2 * 3, dtype="<f2").reshape(2, 3, 2, 3)       # h=2, w=3, 2 lights, RGB
    chunk = bz2.compress(vals.tobytes())
    path = tmp_path / "bz.btf"
    path.write_bytes(_bdi_bytes(2, 3, 2, 1, np.ones((2, 3)), [chunk], nl=2))
    ds = read_bonn(path)
    np.testing.assert_array_equal(ds.to_array(), vals.astype(np.float32))
    np.testing.assert_array_equal(ds.values([5], [1])[0], vals[1, 2, 1])


@pytest.mark.parametrize("small_steps", [False, True])
def test_pvf_hand_built_with_legacy_marker(tmp_path, monkeypatch, small_steps):
    """2 x 1 texels, 2 lights x 2 views, rank 1 per view: value = W C^T + mean."""
    if small_steps:
        import trainer.formats.bonn_datasets as bonn_datasets
        monkeypatch.setattr(bonn_datasets, "BLOCK_VALUES", 1)
    h, w, nl, nv = 1, 2, 2, 2
    rng = np.random.default_rng(5)
    views = []
    body = struct.pack("<II", 1, nv)
    for _ in range(nv):
        ev = np.ones(1)
        mean = rng.uniform(-1, 1, 3 * nl)
        basis = rng.uniform(-1, 1, (3 * nl, 1))
        weights = rng.uniform(-1, 1, (h * w, 1))
        views.append((weights, basis, mean))
        body += struct.pack("<BIII", 8, 1, h * w, 3 * nl) + b"".join(
            np.asarray(a, "<f8").tobytes() for a in (ev, mean, basis, weights))
    data = (b"!PVF06FC" + struct.pack("<i", 301074) + meta(2) + sampling_bytes([(0.0, 0.0), (0.5, 0.5)],
                                                                             [(0.0, 0.0), (0.3, 0.1)])
            + struct.pack("<II", w, h) + body)
    path = tmp_path / "pvf.btf"
    path.write_bytes(data)
    ds = read_bonn(path)
    got = ds.to_array()
    for x in range(w):
        for v in range(nv):
            wt, basis, mean = views[v]
            for l in range(nl):
                want = wt[x * h + 0] @ basis[l * 3:(l + 1) * 3].T + mean[l * 3:(l + 1) * 3]
                np.testing.assert_allclose(got[0, x, v * nl + l], want, rtol=1e-6)
                np.testing.assert_allclose(ds.values([x], [v * nl + l])[0], want, rtol=1e-6)


# -- orientation ----------------------------------------------------------------------------------
EXPECTED_FACTOR_ORDER = {
    "btflib": [[0, 2, 4], [1, 3, 5]],
    "btfhh": [[3, 4, 5], [0, 1, 2]],
    "transpose": [[0, 1], [2, 3], [4, 5]],
    "flipud": [[1, 3, 5], [0, 2, 4]],
    "fliplr": [[4, 2, 0], [5, 3, 1]],
}
EXPECTED_SCANLINE_ORDER = {
    "btflib": [[0, 1, 2], [3, 4, 5]],
    "btfhh": [[3, 4, 5], [0, 1, 2]],
    "transpose": [[0, 3], [1, 4], [2, 5]],
    "flipud": [[3, 4, 5], [0, 1, 2]],
    "fliplr": [[2, 1, 0], [5, 4, 3]],
}


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_orientation_dfmf(tmp_path, orientation):
    """SxV row r holds the value r; the option decides which texel sees which row (h=2, w=3)."""
    sxv = np.arange(6, dtype=np.float64).reshape(6, 1)
    f = [(np.ones((1, 1)), sxv)] * 3
    path = tmp_path / "pattern.btf"
    path.write_bytes(dfmf_bytes(2, 3, [(0.0, 0.0)], [(0.0, 0.0)], f))
    ds = read_bonn(path, orientation=orientation)
    want = np.array(EXPECTED_FACTOR_ORDER[orientation], np.float32)
    assert (ds.height, ds.width) == want.shape
    np.testing.assert_array_equal(ds.configuration(0)[:, :, 0], want)
    flat = np.arange(ds.n_texels)
    np.testing.assert_array_equal(ds.values(flat, np.zeros_like(flat))[:, 1], want.ravel())


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_orientation_bdi(tmp_path, orientation):
    vals = np.repeat(np.arange(6, dtype="<f2"), 3).reshape(2, 3, 1, 3)     # texel (y, x) holds y*3 + x
    path = tmp_path / "pattern_bdi.btf"
    path.write_bytes(_bdi_bytes(2, 3, 1, 0, np.ones((2, 3)), [vals[0].tobytes(), vals[1].tobytes()]))
    ds = read_bonn(path, orientation=orientation)
    want = np.array(EXPECTED_SCANLINE_ORDER[orientation], np.float32)
    np.testing.assert_array_equal(ds.configuration(0)[:, :, 2], want)
    flat = np.arange(ds.n_texels)
    np.testing.assert_array_equal(ds.values(flat, np.zeros_like(flat))[:, 0], want.ravel())


def test_unknown_orientation(tmp_path, rng):
    path = write_bdi(small_dataset(rng, h=2, w=2, nl=1, nv=1), tmp_path / "o.btf")
    with pytest.raises(BTFFormatError, match="orientation"):
        read_bonn(path, orientation="upside-down")


def test_writer_matches_btflib_order(tmp_path, rng):
    """write_dfmf puts texel (y, x) in SxV row x*h + y: reading with 'transpose' gives the transpose."""
    ds = small_dataset(rng, h=2, w=3, nl=1, nv=1)
    path = write_dfmf(ds, tmp_path / "order.btf")
    assert_close(read_bonn(path, orientation="transpose").to_array(), ds.array.transpose(1, 0, 2, 3), 1e-5)


# -- laziness -------------------------------------------------------------------------------------
def test_dfmf_is_lazy(tmp_path, rng):
    """A 64 x 64 texel, 1,600-config file (78 MB expanded) is served from its 0.3 MB of factors."""
    h = w = 64
    n = 40
    t = np.linspace(0, 1.2, n)
    k = 4
    f = [(rng.uniform(0, 1, (n * n, k)), rng.uniform(0, 1, (h * w, k))) for _ in range(3)]
    path = tmp_path / "big.btf"
    path.write_bytes(dfmf_bytes(h, w, list(zip(t, t)), list(zip(t, -t)), f))
    del f
    tracemalloc.start()
    try:
        ds = read_bonn(path)
        one = ds.block(10, 20, 1, 1, [7])
        vals = ds.values(rng.integers(0, h * w, 2000), rng.integers(0, n * n, 2000))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert ds.nbytes_expanded == h * w * n * n * 12
    assert ds.factor_nbytes < 400_000
    assert peak < 3_000_000, peak
    assert one.shape == (1, 1, 1, 3) and vals.shape == (2000, 3)
    big = [v for v in vars(ds).values() if isinstance(v, np.ndarray) and v.size >= h * w * n * n]
    assert not big


# -- colour models --------------------------------------------------------------------------------
def test_decode_color_standard_models(rng):
    from trainer.formats.bonn import decode_color
    rgb = rng.uniform(0.01, 2, (50, 3))
    r, g, b = rgb.T
    ycocg = np.stack([r / 4 + g / 2 + b / 4, r / 2 - b / 2, -r / 4 + g / 2 - b / 4], axis=1)
    np.testing.assert_allclose(decode_color(ycocg, 4), rgb, rtol=1e-12)
    yuv = rgb @ np.linalg.inv(YUV).T
    np.testing.assert_allclose(decode_color(yuv, 1), rgb, rtol=1e-12)
    np.testing.assert_allclose(decode_color(np.stack([np.log(yuv[:, 0] + EPS), yuv[:, 1], yuv[:, 2]], 1), 9),
                               rgb, rtol=1e-9)
    ch = rng.uniform(-2, 1, (50, 3))
    np.testing.assert_allclose(decode_color(ch, 10), (np.exp(ch) - EPS) @ YUV.T)
    np.testing.assert_allclose(decode_color(ch, 12), np.exp(ch) - EPS)
    np.testing.assert_array_equal(decode_color(ch, 0), ch)


def test_model11_negative_luminance_is_stored_as_zero(tmp_path, rng):
    ds = small_dataset(rng, h=2, w=2, nl=2, nv=1)
    ds.array[0, 0, 0] = -0.2
    back = read_bonn(write_dfmf(ds, tmp_path / "neg.btf", color_model=11)).to_array()
    assert np.isfinite(back).all()
    np.testing.assert_allclose(back[0, 0, 0], 0.0, atol=1e-5)
    assert_close(back[1], ds.array[1], 1e-5)


def test_old_signature_with_meta_size_looking_like_R(tmp_path):
    """'!FMF06FC' followed by a meta block of 338 bytes (low byte 0x52 = 'R') is not '!FMF06FCR'."""
    xml = b"x" * (338 - len(meta(3, xml=b"")))
    m = meta(3, xml=xml)
    assert len(m) == 338 and m[:1] == b"R"
    u = np.array([[0.5]] * 3)
    sxv = np.array([[1.0], [2.0]])
    data = (b"!FMF06FC" + m + sampling_bytes([(0.0, 0.0)], [(0.0, 0.0)]) + struct.pack("<II", 1, 2)
            + struct.pack("<I", 1) + factor_bytes(u, sxv))
    path = tmp_path / "old.btf"
    path.write_bytes(data)
    ds = read_bonn(path)
    assert ds.info.extra["signature"] == "!FMF06FC" and ds.info.extra["xml"] == xml.decode()
    np.testing.assert_allclose(ds.to_array()[:, 0, 0, 0], [0.5, 1.0])


def test_small_internal_steps_give_the_same_values(tmp_path, rng, monkeypatch):
    """Blocks and gathers are computed in bounded steps; force many tiny steps and compare."""
    import trainer.formats.bonn_datasets as bonn_datasets
    ds = small_dataset(rng)
    paths = [write_dfmf(ds, tmp_path / "d.btf", color_model=11), write_bdi(ds, tmp_path / "b.btf", lines_per_chunk=2)]
    ref = [read_bonn(p).to_array() for p in paths]
    t = rng.integers(0, 35, 300)
    c = rng.integers(0, 24, 300)
    ref_vals = [read_bonn(p).values(t, c) for p in paths]
    monkeypatch.setattr(bonn_datasets, "BLOCK_VALUES", 100)
    monkeypatch.setattr(bonn_datasets, "GATHER_CHUNK", 7)
    for p, want, want_vals in zip(paths, ref, ref_vals):
        back = read_bonn(p)
        np.testing.assert_array_equal(back.to_array(), want)
        np.testing.assert_array_equal(back.block(1, 1, 3, 5, [3, 1]), want[1:4, 1:6][:, :, [3, 1]])
        np.testing.assert_array_equal(back.values(t, c), want_vals)


def test_writer_streams_when_the_dataset_is_big(tmp_path, rng, monkeypatch):
    import trainer.formats.bonn_write as bonn_write
    ds = small_dataset(rng)
    monkeypatch.setattr(bonn_write, "KEEP_ENCODED_BYTES", 0)
    calls = []
    original = ds.iter_blocks
    monkeypatch.setattr(ds, "iter_blocks", lambda rows=8: calls.append(rows) or original(rows))
    back = read_bonn(write_dfmf(ds, tmp_path / "s.btf", ncomp=5, band_rows=2))
    assert len(calls) == 4 and calls[0] == 2          # range, 2 power iterations, projection
    full = read_bonn(write_dfmf(ds, tmp_path / "f.btf", band_rows=2))
    assert_close(full.to_array(), ds.array, 1e-5)
    assert back.info.extra["ncomp"] == [5, 5, 5]


def test_orientation_reaches_fit_and_eval(tmp_path, capsys):
    """`fit`, `eval` (and `lobes`, `compare`, render_cmp) take --orientation like info and convert: a transposed
    2 x 3 file fits a 3 x 2 asset, which evaluates on the source read the same way and is refused otherwise."""
    from trainer.commands.cli import run
    from trainer.core.asset import read_asset
    from trainer.formats import write_btf
    from trainer.synth import make_synthetic
    ds = make_synthetic("lambert", (2, 3), "grid:3,3", seed=0)
    src = tmp_path / "s.btf"
    write_btf(ds, src, "dfmf")
    out = tmp_path / "t.nbtf"
    assert run(["fit", str(src), str(out), "--method", "pca", "--latent", "2", "--orientation", "transpose"]) == 0
    a = read_asset(out)
    assert (a.height, a.width) == (3, 2)
    assert run(["eval", str(out), str(src), "--orientation", "transpose", "--json"]) == 0
    capsys.readouterr()
    assert run(["eval", str(out), str(src)]) != 0
    assert "texel" in capsys.readouterr().err
