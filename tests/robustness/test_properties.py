"""Property-based tests (hypothesis): preprocessing round trip, stereographic mapping, sampling JSON.

Documented precision of the preprocessing round trip (trainer/core/preprocess.py):
the whitened values are stored as float32, so ``Whitening.inverse(forward(x))``
reproduces ``x`` to ``ROUNDTRIP_REL * (x + LOG_EPS)`` for ``0 <= x <= MAX_EXACT``
(1e6 is where ``LOG_MAX`` clips: exp(LOG_MAX) - LOG_EPS). Non-positive,
NaN and -Inf values map to 0 (to ``ZERO_ABS``: the float32 rounding of the
whitened value can leave a residue of a few ulps of LOG_EPS).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from trainer.core.decoder import horizon_mask, normalize, stereographic
from trainer.core.preprocess import LOG_EPS, LOG_MAX, Whitening, inverse_log, log_transform
from trainer.core.sampling import AngularSampling

ROUNDTRIP_REL = 2e-5      # measured worst case ~4e-6 (float32 whitened values, |log| up to ~14)
ZERO_ABS = 1e-8           # 1e-5 of LOG_EPS
MAX_EXACT = 0.99e6        # below the LOG_MAX clip
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")   # overflow inside norm of 1e308 vectors
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

positive = st.floats(min_value=0.0, max_value=MAX_EXACT, allow_nan=False, allow_infinity=False, allow_subnormal=True)
nonpositive = st.one_of(st.floats(max_value=0.0, allow_nan=False), st.just(float("nan")), st.just(-math.inf),
                        st.just(-0.0))


@st.composite
def texel_arrays(draw, elements):
    t = draw(st.integers(1, 4))
    c = draw(st.integers(1, 12))
    return draw(hnp.arrays(np.float64, (t, c, 3), elements=elements))


# -- preprocessing -----------------------------------------------------------------------------------
@SETTINGS
@given(texel_arrays(positive))
def test_whitening_round_trip_within_documented_precision(x):
    wh = Whitening.fit(log_transform(x))
    y = wh.forward(x)
    assert y.dtype == np.float32 and np.all(np.isfinite(y))
    back = wh.inverse(y).astype(np.float64)
    assert np.all(np.isfinite(back)) and np.all(back >= 0.0)
    err = np.abs(back - x)
    bound = ROUNDTRIP_REL * (x + LOG_EPS)
    assert np.all(err <= bound), float(np.max(err / (x + LOG_EPS)))


@SETTINGS
@given(texel_arrays(nonpositive), texel_arrays(positive))
def test_non_positive_values_map_to_zero(bad, good):
    # whitening fitted on other (positive) data, then applied to non-positive values
    wh = Whitening.fit(log_transform(good))
    t = min(bad.shape[0], good.shape[0])
    bad, wh = bad[:t], Whitening(wh.mean[:t], wh.std[:t])
    back = wh.inverse(wh.forward(bad))
    assert np.all(np.isfinite(back)) and np.all(back >= 0.0) and np.all(back <= ZERO_ABS)
    assert np.all(inverse_log(log_transform(bad)) <= 1e-15)


@SETTINGS
@given(hnp.arrays(np.float64, st.integers(1, 50), elements=st.floats(allow_nan=True, allow_infinity=True)))
def test_inverse_log_is_finite_non_negative_and_bounded_for_any_input(z):
    x = inverse_log(z)
    assert np.all(np.isfinite(x)) and np.all(x >= 0.0) and np.all(x <= math.exp(LOG_MAX))
    assert np.all(np.isfinite(log_transform(z)))


@SETTINGS
@given(texel_arrays(positive), hnp.arrays(np.float32, (1, 7, 3), elements=st.floats(width=32)))
def test_inverse_of_arbitrary_whitened_values_is_finite(x, y):
    wh = Whitening.fit(log_transform(x))
    wh = Whitening(wh.mean[:1], wh.std[:1])
    out = wh.inverse(y)
    assert np.all(np.isfinite(out)) and np.all(out >= 0.0)


# -- stereographic mapping ---------------------------------------------------------------------------
any_float = st.floats(allow_nan=True, allow_infinity=True)
unit_upper = st.tuples(st.floats(0.0, math.pi / 2 * (1 - 1e-9)), st.floats(-math.pi, math.pi))


@SETTINGS
@given(hnp.arrays(np.float64, (st.integers(1, 20).map(lambda n: (n, 3))), elements=any_float))
def test_stereographic_finite_on_the_closed_disc_for_any_input(d):
    s = stereographic(d)
    assert s.shape == (d.shape[0], 2)
    assert np.all(np.isfinite(s))
    assert np.all(np.hypot(s[:, 0], s[:, 1]) <= 1.0 + 1e-12)


@SETTINGS
@given(st.lists(unit_upper, min_size=1, max_size=20), st.floats(1e-6, 1e6))
def test_stereographic_inverse_on_the_upper_hemisphere(angles, scale):
    a = np.asarray(angles)
    theta, phi = a[:, 0], a[:, 1]
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    s = stereographic(d * scale)  # any positive length: the mapping normalizes first
    r2 = np.sum(s ** 2, axis=1, keepdims=True)
    back = np.concatenate([2 * s, 1 - r2], axis=1) / (1 + r2)
    np.testing.assert_allclose(back, normalize(d), atol=1e-9)
    assert np.all(r2 < 1.0 + 1e-12)


@SETTINGS
@given(hnp.arrays(np.float64, (st.integers(1, 20).map(lambda n: (n, 3))),
                  elements=st.floats(-1e30, 1e30, allow_subnormal=True)))
def test_torch_stereographic_matches_numpy(d):
    torch = pytest.importorskip("torch")
    from trainer.training.models import stereographic as t_stereo
    got = t_stereo(torch.as_tensor(d)).numpy()
    np.testing.assert_allclose(got, stereographic(d), atol=1e-12)


@SETTINGS
@given(hnp.arrays(np.float64, (st.integers(1, 20).map(lambda n: (n, 3))), elements=st.floats(-10, 10)))
def test_below_horizon_directions_map_into_the_disc_and_are_masked(d):
    # z is clamped to 0 after normalizing: (x, y) / |d|, inside the closed disc (on the circle only for z = 0;
    # the decoder docstring's "(on the circle)" is loose). The horizon mask zeroes them anyway.
    below = d[:, 2] <= 0
    s = stereographic(d)
    n = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
    np.testing.assert_allclose(s[below], d[below, :2] / n[below, None], atol=1e-12)
    up = np.array([0.0, 0.0, 1.0])
    assert np.all(horizon_mask(d, np.broadcast_to(up, d.shape))[below] == 0.0)
    assert np.all(horizon_mask(np.broadcast_to(up, d.shape), d)[below] == 0.0)


# -- sampling JSON -----------------------------------------------------------------------------------
theta_s = st.floats(0.0, math.radians(89.999))
phi_s = st.floats(-math.pi, math.pi)


@SETTINGS
@given(st.lists(st.tuples(theta_s, phi_s), min_size=1, max_size=6),
       st.lists(st.tuples(theta_s, phi_s), min_size=1, max_size=6), st.text(max_size=20))
def test_product_sampling_json_round_trip(lights, views, name):
    lt, lp = np.asarray(lights).T
    vt, vp = np.asarray(views).T
    s = AngularSampling.product(lt, lp, vt, vp, name=name)
    doc = json.loads(json.dumps(s.to_json(), allow_nan=False))
    back = AngularSampling.from_json(doc)
    assert back == s and back.is_product and back.name == name
    assert (back.n_lights, back.n_views) == (len(lights), len(views))


@SETTINGS
@given(st.lists(st.tuples(theta_s, phi_s, theta_s, phi_s), min_size=1, max_size=30))
def test_explicit_sampling_json_round_trip(rows):
    a = np.degrees(np.asarray(rows))
    s = AngularSampling.explicit_degrees(a)
    back = AngularSampling.from_json(json.loads(json.dumps(s.to_json(), allow_nan=False)))
    assert back == s and back.n_configs == len(rows)
