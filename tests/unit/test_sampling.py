from __future__ import annotations

import os

import numpy as np
import pytest

from trainer.core.errors import UsageError
from trainer.core.sampling import AngularSampling, directions_from_angles, parse_spec, ubo2014_angles, wrap_phi

# a copy of the published UBO2014 direction list (shared/data), kept with the tests
SHARED_TABLE = os.path.join(os.path.dirname(os.path.dirname(__file__)), "data", "ubo2014_dome1_151_directions.csv")


def test_ubo2014_ring_table_matches_the_published_direction_list():
    t, p = ubo2014_angles()
    assert t.size == 151
    rows = np.loadtxt(SHARED_TABLE, delimiter=",", skiprows=1)
    np.testing.assert_allclose(np.degrees(t), rows[:, 1], atol=1e-9)
    np.testing.assert_allclose(np.degrees(p), rows[:, 2], atol=1e-9)
    np.testing.assert_allclose(directions_from_angles(t, p), rows[:, 3:6], atol=1e-6)


def test_ubo2014_product_order_is_view_major():
    s = AngularSampling.ubo2014()
    assert s.n_configs == 22801 and s.n_lights == 151 and s.n_views == 151
    t, p = ubo2014_angles()
    v, l = 17, 42
    i = v * 151 + l
    assert s.light_theta[i] == t[l] and s.light_phi[i] == p[l]
    assert s.view_theta[i] == t[v] and s.view_phi[i] == p[v]
    lt, lp = s.light_list()
    vt, vp = s.view_list()
    np.testing.assert_array_equal(lt, t)
    np.testing.assert_array_equal(vp, p)


def test_directions_are_unit_and_upper_hemisphere():
    s = AngularSampling.ubo2014()
    for d in (s.light_dirs, s.view_dirs):
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
        assert (d[:, 2] > 0).all()


def test_subset_keeps_order_and_rejects_out_of_range():
    s = AngularSampling.ubo2014()
    sub = s.subset([5, 3, 22800])
    assert sub.n_configs == 3 and not sub.is_product
    assert sub.view_theta[2] == s.view_theta[22800]
    with pytest.raises(UsageError):
        s.subset([22801])


def test_sparse_irregular_is_deterministic_and_about_1500():
    a = AngularSampling.sparse_irregular()
    b = AngularSampling.sparse_irregular()
    assert a.n_configs == 1508 and a == b
    assert a != AngularSampling.sparse_irregular(seed=1)
    assert np.degrees(a.light_theta).max() <= 80.0


def test_explicit_and_json_round_trip():
    rows = [[0, 0, 11, 15], [45, 90, 30, -165], [75, 190, 0, 0]]
    s = AngularSampling.explicit_degrees(rows)
    assert AngularSampling.from_json(s.to_json()) == s
    p = parse_spec("grid:5,3")
    assert p.is_product and p.n_configs == 15
    assert AngularSampling.from_json(p.to_json()) == p


def test_parse_spec_variants_and_errors(tmp_path):
    assert parse_spec("ubo2014").n_configs == 22801
    assert parse_spec("ubo2014:every=4").n_lights == 38
    assert parse_spec("sparse:100:3").n_configs == 100
    f = tmp_path / "cfg.csv"
    f.write_text("# theta_l,phi_l,theta_v,phi_v\n0,0,10,20\n30,40,50,60\n")
    assert parse_spec(f"list:{f}").n_configs == 2
    with pytest.raises(UsageError, match="unknown sampling spec"):
        parse_spec("dome2")
    with pytest.raises(UsageError, match="cfg.csv"):
        (tmp_path / "cfg.csv").write_text("1,2,3\n")
        parse_spec(f"list:{f}")


def test_wrap_phi():
    np.testing.assert_allclose(wrap_phi(np.radians([190, -190, 180, -180, 540])),
                               np.radians([-170, 170, 180, 180, 180]))
