from __future__ import annotations

import math

import numpy as np
import pytest

from trainer.core.errors import BTFFormatError
from trainer.core.sampling import AngularSampling, directions_from_angles
from trainer.formats import merl, open_btf
from trainer.formats.merl import read_merl


def _raw_table():
    """raw[c, ith, itd, ipd] = c*1e7 + ith*1e5 + itd*1e3 + ipd (exact in f64); green at bin 0 unmeasured."""
    ith, itd, ipd = np.meshgrid(np.arange(90), np.arange(90), np.arange(180), indexing="ij")
    base = (ith * 1e5 + itd * 1e3 + ipd).reshape(-1)
    raw = np.stack([base + c * 1e7 for c in range(3)])
    raw[1, 0] = -1.0
    return raw


@pytest.fixture(scope="session")
def merl_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("merl") / "synthetic.binary"
    with open(p, "wb") as f:
        f.write(np.array([90, 90, 180], dtype="<i4").tobytes())
        f.write(_raw_table().astype("<f8").tobytes())
    assert p.stat().st_size == 34_992_012
    return p


def _decode(value_rgb):
    """Indices (ith, itd, ipd) back from a looked-up red value."""
    raw = int(round(float(value_rgb[0]) * 1500))
    return raw // 100000, (raw // 1000) % 100, raw % 1000


def _dirs(theta_deg, phi_deg):
    return directions_from_angles(np.radians(theta_deg), np.radians(phi_deg))


def _ds(merl_file, rows, **kw):
    return read_merl(merl_file, sampling=AngularSampling.explicit_degrees(rows), **kw)


def test_hand_computed_lookups(merl_file):
    rows = [
        (0, 0, 0, 0),            # normal incidence: all indices 0
        (40.5, 0, 40.5, 180),    # mirror pair: h = n, theta_d = 40.5 -> (0, 40, *)
        (30.5, 0, 30.5, 0),      # retro: theta_h = 30.5 -> floor(sqrt(30.5/90)*90) = 52, d = n
        (51, 0, 10, 0),          # in plane: theta_h = 30.5, theta_d = 20.5, phi_d = 0 -> (52, 20, 0)
        (10, 0, 51, 0),          # swapped: phi_d = pi -> clamped to 179
        (89, 0, 89, 0),          # theta_h = 89 -> floor(sqrt(89/90)*90) = 89
    ]
    ds = _ds(merl_file, rows)
    got = [_decode(v) for v in ds.abrdf(0, 0)]
    assert got[0] == (0, 0, 0)
    assert got[1][:2] == (0, 40)       # phi_h (hence phi_d) is degenerate when h = n
    assert got[2] == (52, 0, 0)
    assert got[3] == (52, 20, 0)
    assert got[4] == (52, 20, 179)
    assert got[5] == (89, 0, 0)
    a = ds.abrdf(0, 0)
    # channel scales: G = (1e7 + raw) * 1.15 / 1500, B = (2e7 + raw) * 1.66 / 1500
    raw3 = 52 * 1e5 + 20 * 1e3
    np.testing.assert_allclose(a[3], [raw3 / 1500, (1e7 + raw3) * 1.15 / 1500, (2e7 + raw3) * 1.66 / 1500],
                               rtol=1e-6)
    # the unmeasured green entry at bin 0 reads as 0
    assert a[0, 1] == 0.0 and a[0, 2] == pytest.approx(2e7 * 1.66 / 1500, rel=1e-6)
    assert ds.info.extra["unmeasured"] == 1
    assert ds.cosine_included is False


def _reference_index(wi, wo):
    """Scalar MERL reference (BRDFRead.cpp structure) with the math module."""
    h = [a + b for a, b in zip(wi, wo, strict=True)]
    n = math.sqrt(sum(x * x for x in h))
    h = [x / n for x in h]
    th, ph = math.acos(max(-1, min(1, h[2]))), math.atan2(h[1], h[0])

    def rot(v, axis, ang):
        c, s = math.cos(ang), math.sin(ang)
        d = sum(a * b for a, b in zip(v, axis, strict=True))
        cr = [axis[1] * v[2] - axis[2] * v[1], axis[2] * v[0] - axis[0] * v[2], axis[0] * v[1] - axis[1] * v[0]]
        return [v[i] * c + axis[i] * d * (1 - c) + cr[i] * s for i in range(3)]
    d = rot(rot(list(wi), [0, 0, 1], -ph), [0, 1, 0], -th)
    td, pd = math.acos(max(-1, min(1, d[2]))), math.atan2(d[1], d[0])
    ith = 0 if th <= 0 else min(89, int(math.sqrt(th / (math.pi / 2) * 90 * 90)))
    itd = min(89, max(0, int(td / (math.pi / 2) * 90)))
    if pd < 0:
        pd += math.pi
    ipd = min(179, max(0, int(pd / math.pi * 180)))
    return ith, itd, ipd


def test_matches_scalar_reference_and_symmetries(merl_file, rng):
    n = 200
    rows = np.stack([rng.uniform(0, 85, n), rng.uniform(-180, 180, n),
                     rng.uniform(0, 85, n), rng.uniform(-180, 180, n)], 1)
    ds = _ds(merl_file, rows, height=2, width=3)
    wi, wo = ds.sampling.light_dirs, ds.sampling.view_dirs
    got = ds.abrdf(1, 2)
    for k in range(n):
        assert _decode(got[k]) == _reference_index(wi[k], wo[k])
    # reciprocity and azimuthal rotation invariance (isotropic BRDF)
    swapped = ds.brdf(wo, wi)
    np.testing.assert_array_equal(swapped, got)
    rot = rows.copy()
    rot[:, 1] += 37.0
    rot[:, 3] += 37.0
    rotated = _ds(merl_file, rot).abrdf(0, 0)
    agree = np.all(rotated == got, axis=1)
    assert agree.mean() > 0.97        # bin boundaries may flip a few under rounding


def test_uniform_texels_and_below_horizon(merl_file):
    ds = read_merl(merl_file, height=3, width=4, sampling="ubo2014:every=30")
    assert ds.shape == (3, 4, ds.n_configs, 3)
    arr = ds.to_array()
    np.testing.assert_array_equal(arr, np.broadcast_to(arr[0, 0], arr.shape))
    v = ds.values([0, 11, 5], [0, 1, 2])
    np.testing.assert_array_equal(v, arr[0, 0, [0, 1, 2]])
    below = ds.brdf(_dirs([95.0], [0.0]), _dirs([10.0], [0.0]))
    assert below.tolist() == [[0, 0, 0]]


def test_default_sampling(merl_file):
    ds = read_merl(merl_file)
    assert ds.shape == (1, 1, 38 * 38, 3) and ds.sampling.is_product
    assert np.all(np.isfinite(ds.to_array()))
    assert open_btf(merl_file).n_configs == 38 * 38


def _write(p, dims, n_values):
    with open(p, "wb") as f:
        f.write(np.array(dims, dtype="<i4").tobytes())
        f.write(np.zeros(n_values, "<f8").tobytes())
    return p


def test_wrong_size(tmp_path):
    p = _write(tmp_path / "short.binary", (90, 90, 180), 1000)
    with pytest.raises(BTFFormatError, match=r"short.binary.*34992012"):
        read_merl(p)
    (tmp_path / "tiny.binary").write_bytes(b"\x01\x02")
    with pytest.raises(BTFFormatError, match="tiny.binary.*too short"):
        read_merl(tmp_path / "tiny.binary")
    with pytest.raises(BTFFormatError, match="missing.binary"):
        read_merl(tmp_path / "missing.binary")


def test_wrong_dims(tmp_path):
    p = _write(tmp_path / "dims.binary", (90, 90, 360), 10)
    with pytest.raises(BTFFormatError, match=r"dims.binary.*dims are \(90, 90, 360\)"):
        read_merl(p)


def test_nonfinite_table(tmp_path):
    p = tmp_path / "nan.binary"
    with open(p, "wb") as f:
        f.write(np.array([90, 90, 180], dtype="<i4").tobytes())
        t = np.zeros(3 * merl.N_BINS, "<f8")
        t[5] = np.nan
        f.write(t.tobytes())
    with pytest.raises(BTFFormatError, match="nan.binary.*1 non-finite"):
        read_merl(p)
