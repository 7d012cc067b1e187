"""Numerical extremes: grazing and below-horizon directions, degenerate texels, half-float latent limits,
decoders of width 2 and 512, through every evaluation path.

Paths: the numpy reference (``trainer.core.reconstruct``: neural and PCA), the torch module (``trainer.training.models``
``Decoder.decode``, then the same de-whitening and horizon mask), the OSL decoder rendered by Cycles and
the PCA node group rendered by Cycles (SVM). Every path must return finite, non-negative values, exactly
0 when light or view is below the horizon (z < 0; theta = 90 degrees computed as cos(pi/2) = 6e-17 > 0
is *on* the horizon and only has to be finite), at most exp(LOG_MAX), and the paths must agree.

Tolerances (stated, asserted):
- torch vs numpy, whitened log output: |t - n| <= 2e-4 * (|n| + 1) (float32 against float64; with
  latents at +-65504 the outputs reach ~1e5 after float32 sums over 512-wide layers with
  cancellation: measured 5.7e-5; with unit latents ~1e-6); linear output:
  |t - n| <= 1e-4 * n + 1e-12 where unclipped, both at the clip bound otherwise.
- OSL (Cycles, float32) vs numpy: |r - n| <= 2e-3 * n + 1e-5 (grazing lights: the sun direction
  reaches the shader through a float32 rotation; cos(89.99 deg) = 1.7e-4 keeps ~3 digits).
- PCA node group vs its numpy twin (grid_reference): 2e-3 relative + 1e-5.
- Degenerate texels (black 0, constant 0.5, saturated 1e4, tiny 1e-8) after preprocess -> PCA or
  neural fit -> reconstruction: a constant texel has std = STD_FLOOR, so whatever the model predicts
  y, x = exp(mean + 1e-6 y) - LOG_EPS: exact to 1e-4 relative (black, tiny: 1e-6 absolute; tiny values
  are below LOG_EPS and not resolved, by design), also after write_asset / read_asset (half-float
  statistics are used only within 1e-3 log units: 2e-3 relative).
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from trainer.core.asset import Asset, read_asset, write_asset
from trainer.core.dataset import DatasetInfo, DenseDataset
from trainer.core.decoder import DecoderWeights, evaluate, horizon_mask
from trainer.core.preprocess import LOG_MAX, Whitening
from trainer.core.reconstruct import reconstruct
from trainer.core.sampling import parse_spec

THETAS = (0.0, 45.0, 80.0, 89.0, 89.99, 90.0, 90.01, 180.0)
HALF_MAX = 65504.0
HALF_SUBNORMAL_MIN = 2.0 ** -24       # 5.96e-8
HALF_NORMAL_MIN = 2.0 ** -14          # 6.1e-5
X_MAX = math.exp(LOG_MAX)
TORCH_Y_REL = 2e-4       # measured max 5.7e-5 (512 x 512 decoder, latents +-65504: |y| ~ 1e4..1e5)
TORCH_X_REL = 1e-4


def direction(theta_deg: float, phi_deg: float = 30.0) -> np.ndarray:
    th, ph = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])


def direction_pairs() -> tuple[np.ndarray, np.ndarray]:
    """Every (light theta, view theta) pair of THETAS, wi = wo, wi = -wo, and exact horizon vectors."""
    wi, wo = [], []
    for tl in THETAS:
        for tv in THETAS:
            wi.append(direction(tl, 30.0))
            wo.append(direction(tv, -120.0))
    for t in THETAS:
        d = direction(t, 75.0)
        wi += [d, d]
        wo += [d, -d]
    wi += [np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), np.zeros(3)]
    wo += [np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0])]
    return np.array(wi), np.array(wo)


def random_decoder(k: int, hidden, act: str = "relu", seed: int = 0, scale: float = 1.0) -> DecoderWeights:
    rng = np.random.default_rng(seed)
    dims = [k + 4, *hidden, 3]
    ws = [(scale * rng.normal(0, 1 / np.sqrt(dims[i]), (dims[i + 1], dims[i]))).astype(np.float32)
          for i in range(len(dims) - 1)]
    bs = [rng.normal(0, 0.1, dims[i + 1]).astype(np.float32) for i in range(len(dims) - 1)]
    return DecoderWeights(k, ws, bs, act)


def half_limit_latents(k: int) -> np.ndarray:
    """(4, 4, k): rows +65504, -65504, subnormal/min-normal/zero mix, alternating +-65504 with 0 and -0."""
    lat = np.zeros((4, 4, k), np.float32)
    lat[0] = HALF_MAX
    lat[1] = -HALF_MAX
    lat[2, 0] = HALF_SUBNORMAL_MIN
    lat[2, 1] = -HALF_SUBNORMAL_MIN
    lat[2, 2] = HALF_NORMAL_MIN
    lat[2, 3] = 0.0
    alt = np.array([HALF_MAX, -HALF_MAX, 0.0, -0.0] * k, np.float32)
    for c in range(4):
        lat[3, c] = np.roll(alt, c)[:k]
    return lat


def neural_asset(latents: np.ndarray, dec: DecoderWeights, cosine=True, name="extreme") -> Asset:
    h, w, _ = latents.shape
    rng = np.random.default_rng(7)
    wh = Whitening(rng.normal(-1.5, 0.5, (h, w, 3)).astype(np.float32),
                   rng.uniform(0.2, 1.0, (h, w, 3)).astype(np.float32))
    return Asset(name=name, method="neural", height=h, width=w, sampling=parse_spec("grid:3,2"),
                 cosine_included=cosine, texel_size_mm=None, whitening=wh, latents=latents, decoder=dec)


def check_values(x: np.ndarray, wi: np.ndarray, wo: np.ndarray, what: str) -> None:
    assert np.all(np.isfinite(x)), f"{what}: non-finite"
    assert np.all(x >= 0.0), f"{what}: negative"
    assert np.all(x <= X_MAX * (1 + 1e-6)), f"{what}: above exp(LOG_MAX)"
    below = (wi[:, 2] < 0) | (wo[:, 2] < 0) | (np.linalg.norm(wi, axis=1) == 0) | (wi[:, 2] == 0) | (wo[:, 2] == 0)
    assert np.all(x[below] == 0.0), f"{what}: non-zero below the horizon"


def torch_path(asset: Asset, ty, tx, wi, wo) -> tuple[np.ndarray, np.ndarray]:
    """(whitened output, linear value) from trainer.training.models.Decoder (float32) + numpy de-whitening and mask."""
    torch = pytest.importorskip("torch")
    from trainer.training.models import Decoder
    mod = Decoder.from_weights(asset.decoder)
    with torch.no_grad():
        y = mod.decode(torch.as_tensor(asset.latents[ty, tx]), torch.as_tensor(wi, dtype=torch.float32),
                       torch.as_tensor(wo, dtype=torch.float32)).double().numpy()
    wh = Whitening(asset.whitening.mean[ty, tx], asset.whitening.std[ty, tx])
    x = wh.inverse(y[:, None, :])[:, 0, :].astype(np.float64) * horizon_mask(wi, wo)[:, None]
    return y, x


def assert_torch_agrees(asset: Asset, ty, tx, wi, wo, what: str) -> None:
    y_t, x_t = torch_path(asset, ty, tx, wi, wo)
    y_n = evaluate(asset.decoder, asset.latents[ty, tx], wi, wo)
    assert np.all(np.abs(y_t - y_n) <= TORCH_Y_REL * (np.abs(y_n) + 1.0)), \
        f"{what}: whitened max rel diff {np.max(np.abs(y_t - y_n) / (np.abs(y_n) + 1)):.3g}"
    x_n = reconstruct(asset, ty, tx, wi, wo).astype(np.float64)
    check_values(x_t, wi, wo, what + " (torch)")
    clipped = (x_n >= X_MAX * 0.999) | (x_n <= 1e-12)
    ok = np.abs(x_t - x_n) <= TORCH_X_REL * x_n + 1e-12
    both_clipped = clipped & ((x_t >= X_MAX * 0.99) | (x_t <= 1e-9))
    assert np.all(ok | both_clipped), f"{what}: linear values differ"


# -- directions -----------------------------------------------------------------------------------
@pytest.mark.parametrize("hidden,act", [((2,), "relu"), ((2, 2), "tanh"), ((512,), "leaky_relu"),
                                        ((512, 512), "relu"), ((32, 32), "relu")])
def test_extreme_directions_numpy_and_torch(hidden, act):
    wi, wo = direction_pairs()
    n = wi.shape[0]
    dec = random_decoder(6, hidden, act, seed=len(hidden))
    rng = np.random.default_rng(1)
    asset = neural_asset(rng.normal(0, 1, (4, 4, 6)).astype(np.float32), dec)
    ty, tx = np.arange(n) % 4, (np.arange(n) // 4) % 4
    x = reconstruct(asset, ty, tx, wi, wo)
    check_values(x, wi, wo, f"numpy {hidden}")
    above = (wi[:, 2] > 1e-3) & (wo[:, 2] > 1e-3)
    assert np.all(x[above] > 0.0)   # not vacuous: above the horizon the values are positive
    assert_torch_agrees(asset, ty, tx, wi, wo, f"torch {hidden}")
    # exactly at 90 degrees (z = 6e-17) and at 89.99: finite and continuous with the grazing values
    assert_continuous_to_the_horizon(asset, f"{hidden}")


GRAZING = (89.0, 89.9, 89.99, 89.999, 90.0)
# Continuity bound: between two grazing angles the value may change by at most SLOPE per degree of their
# difference, relative to its value at 89 degrees, plus FLOOR (float32 rounding). Measured with the decoders
# above: at most 5.1e-3 per degree, shrinking linearly (89.999 -> 90: 5e-6 of the value).
CONTINUITY_SLOPE = 0.02
CONTINUITY_FLOOR = {"numpy": 1e-6, "torch": 1e-5}


def assert_continuous_to_the_horizon(asset: Asset, what: str) -> None:
    """Light, view or both tilted through 89, 89.9, 89.99, 89.999 and 90 degrees (cos(pi/2) = 6e-17 > 0, on the
    horizon, not below it): the value stays positive and changes by at most CONTINUITY_SLOPE per degree, so
    nothing is cut off or jumps at the horizon, in the numpy and the torch path."""
    th = np.array(GRAZING)
    n = len(th)
    for which in ("light", "view", "both"):
        wi = np.array([direction(t if which != "view" else 45.0, 30.0) for t in th])
        wo = np.array([direction(t if which != "light" else 45.0, -120.0) for t in th])
        for texel in ((0, 0), (1, 2), (3, 3)):
            ty, tx = np.full(n, texel[0]), np.full(n, texel[1])
            for path, x in (("numpy", reconstruct(asset, ty, tx, wi, wo).astype(np.float64)),
                            ("torch", torch_path(asset, ty, tx, wi, wo)[1])):
                tag = f"{what} {path} {which} grazing, texel {texel}"
                assert np.all(np.isfinite(x)) and np.all(x > 0), f"{tag}: {x.tolist()}"
                step = np.abs(np.diff(x, axis=0))                           # (n - 1, 3)
                bound = (CONTINUITY_SLOPE * np.diff(th)[:, None] + CONTINUITY_FLOOR[path]) * x[0]
                assert np.all(step <= bound), f"{tag}: steps {step.max(axis=1).tolist()} > {bound.min(axis=1)}"


def test_extreme_directions_pca():
    rng = np.random.default_rng(2)
    s = parse_spec("grid:5,4")
    k = 3
    wh = Whitening(rng.normal(-1.5, 0.5, (4, 4, 3)).astype(np.float32),
                   rng.uniform(0.2, 1, (4, 4, 3)).astype(np.float32))
    asset = Asset(name="p", method="pca", height=4, width=4, sampling=s, cosine_included=True, texel_size_mm=None,
                  whitening=wh, pca_coeffs=rng.normal(0, 2, (4, 4, k)).astype(np.float32),
                  pca_basis=rng.normal(0, 0.5, (k, s.n_configs, 3)).astype(np.float32),
                  pca_mean=rng.normal(0, 0.3, (s.n_configs, 3)).astype(np.float32))
    wi, wo = direction_pairs()
    n = wi.shape[0]
    x = reconstruct(asset, np.arange(n) % 4, np.arange(n) // 4 % 4, wi, wo)
    check_values(x, wi, wo, "pca numpy")


# -- half-float latent limits -----------------------------------------------------------------------
@pytest.mark.parametrize("hidden,act", [((2,), "relu"), ((512,), "tanh"), ((512, 512), "leaky_relu")])
def test_half_float_latents_numpy_and_torch(hidden, act):
    lat = half_limit_latents(5)
    asset = neural_asset(lat, random_decoder(5, hidden, act, seed=3))
    wi, wo = direction_pairs()
    n = wi.shape[0]
    ty = np.repeat(np.arange(4), 4)
    tx = np.tile(np.arange(4), 4)
    # every texel against every direction pair
    T, D = np.meshgrid(np.arange(16), np.arange(n), indexing="ij")
    x = reconstruct(asset, ty[T.ravel()], tx[T.ravel()], wi[D.ravel()], wo[D.ravel()])
    check_values(x, wi[D.ravel()], wo[D.ravel()], f"numpy half limits {hidden}")
    assert_torch_agrees(asset, ty[T.ravel()], tx[T.ravel()], wi[D.ravel()], wo[D.ravel()], f"torch {hidden}")


def test_half_float_latents_survive_the_asset_round_trip(tmp_path):
    """Every half-limit value (+-65504, the smallest subnormal 2^-24, the smallest normal 2^-14, 0, -0) is
    exactly representable in half float, so the round trip is exact, sign of zero included, whether the
    writer picks half or float. Values that are not representable come back within half's own rounding
    (2^-11 relative, 2^-25 absolute for subnormals), not merely within the map tolerance the manifest states
    (1e-3 of the value range: 131 here)."""
    lat = half_limit_latents(5)
    asset = neural_asset(lat, random_decoder(5, (8,), seed=4))
    back = read_asset(write_asset(asset, tmp_path / "h.nbtf"))
    assert back.latents.dtype == np.float32
    assert np.array_equal(back.latents, lat) and np.array_equal(np.signbit(back.latents), np.signbit(lat))
    # the same range with values between: half (its error is within the stated tolerance), to half's rounding
    rng = np.random.default_rng(8)
    mixed = lat.copy()
    mixed[2] = (rng.choice([-1.0, 1.0], mixed[2].shape) * 10.0 ** rng.uniform(-7, 4.8, mixed[2].shape))
    mixed[3, :, 1:] = rng.uniform(-3.0, 3.0, mixed[3, :, 1:].shape)
    mixed = mixed.astype(np.float32)
    path = write_asset(neural_asset(mixed, random_decoder(5, (8,), seed=4)), tmp_path / "m.nbtf")
    got = read_asset(path).latents.astype(np.float64)
    err = np.abs(got - mixed)
    assert np.all(err <= np.abs(mixed.astype(np.float64)) * 2.0 ** -11 + 2.0 ** -25), float(err.max())
    assert np.any(err > 0)   # not vacuous: these went through half float


# -- degenerate texels through preprocess -> fit -> reconstruction ------------------------------------
TEXEL_KINDS = {"black": 0.0, "constant": 0.5, "saturated": 1e4, "tiny": 1e-8}


def degenerate_dataset() -> tuple[DenseDataset, dict]:
    """4 x 4 texels: row 0 black, row 1 constant 0.5, row 2 saturated 1e4, row 3 tiny 1e-8; except
    column 3, a normal varying texel in each row (so the PCA and the decoder have something to fit)."""
    s = parse_spec("grid:4,3")
    c = s.n_configs
    vals = np.empty((4, 4, c, 3), np.float32)
    rows = {}
    for r, (name, v) in enumerate(TEXEL_KINDS.items()):
        vals[r, :3] = v
        rows[name] = r
    rng = np.random.default_rng(5)
    cos = np.cos(s.light_theta)
    for r in range(4):
        vals[r, 3] = (rng.uniform(0.1, 0.9, 3)[None, :] * (0.2 + cos)[:, None]).astype(np.float32)
    return DenseDataset(vals, s, DatasetInfo(cosine_included=True)), rows


def _check_degenerate(asset, ds, rows, what, rel=1e-4):
    s = ds.sampling
    c = s.n_configs
    ty, tx, cfg = np.meshgrid(np.arange(4), np.arange(3), np.arange(c), indexing="ij")
    x = reconstruct(asset, ty.ravel(), tx.ravel(), s.light_dirs[cfg.ravel()], s.view_dirs[cfg.ravel()])
    x = x.reshape(4, 3, c, 3).astype(np.float64)
    assert np.all(np.isfinite(x)) and np.all(x >= 0), what
    for name, v in TEXEL_KINDS.items():
        got = x[rows[name]]
        if name in ("black", "tiny"):
            assert np.max(np.abs(got - v)) <= 1e-6, (what, name, float(np.max(np.abs(got - v))))
        else:
            assert np.max(np.abs(got - v) / v) <= rel, (what, name, float(np.max(np.abs(got - v) / v)))
    # and at the extreme directions: finite, >= 0, 0 below the horizon
    wi, wo = direction_pairs()
    n = wi.shape[0]
    xe = reconstruct(asset, np.arange(n) % 4, np.arange(n) // 4 % 4, wi, wo)
    check_values(xe, wi, wo, what + " extreme directions")


@pytest.mark.parametrize("method", ["pca", "neural"])
def test_degenerate_texels_through_fit_and_reconstruction(tmp_path, method):
    if method == "neural":
        torch = pytest.importorskip("torch")
        threads = torch.get_num_threads()
    from trainer.commands.cli_fit import FitOptions, fit_asset
    ds, rows = degenerate_dataset()
    opts = FitOptions(latent=2, layers=1, width=8, seed=0, quiet=True, max_minutes=1.0,
                      neural={"max_steps": 40, "batch_size": 256, "progress": False, "threads": 1})
    try:
        asset = fit_asset(ds, method, opts)
    finally:
        if method == "neural":
            torch.set_num_threads(threads)
    assert np.all(np.isfinite(asset.whitening.mean)) and np.all(asset.whitening.std > 0)
    _check_degenerate(asset, ds, rows, f"{method} in memory")
    back = read_asset(write_asset(asset, tmp_path / f"{method}.nbtf"))
    _check_degenerate(back, ds, rows, f"{method} after write/read", rel=2e-3)
    if method == "neural":
        n = 16
        wi, wo = direction_pairs()
        assert_torch_agrees(back, np.arange(n) % 4, np.arange(n) // 4, wi[:n], wo[:n], "torch degenerate")


def test_all_black_and_all_saturated_sources():
    """A source that is entirely one value: PCA of an all-zero whitened matrix, and a decoder fit to zeros."""
    from trainer.commands.cli_fit import FitOptions, fit_asset
    s = parse_spec("grid:3,2")
    for v in (0.0, 1e4, 1e-8):
        ds = DenseDataset(np.full((2, 2, s.n_configs, 3), v, np.float32), s, DatasetInfo(cosine_included=True))
        asset = fit_asset(ds, "pca", FitOptions(latent=1, quiet=True))
        x = reconstruct(asset, [0, 1], [1, 0], s.light_dirs[:2], s.view_dirs[:2])
        assert np.all(np.isfinite(x)) and np.allclose(x, v, rtol=1e-4, atol=1e-6), (v, x)


# -- Cycles: OSL decoder and PCA node group ---------------------------------------------------------
def _bpy_ok() -> bool:
    import bpy_scene as bs
    return bs.have_bpy_osl()


OSL_REL, OSL_ABS = 2e-3, 1e-5


def _close(img, ref, rel, abs_, what):
    err = np.abs(img - ref)
    bound = rel * np.abs(ref) + abs_
    clipped = (ref >= 0.99 * X_MAX) & (img >= 0.99 * X_MAX)    # both at the exp(LOG_MAX) clamp
    assert np.all((err <= bound) | clipped), f"{what}: max rel {np.max(err / (np.abs(ref) + 1e-12)):.3g}"


@pytest.mark.bpy
@pytest.mark.parametrize("hidden", [(2, 2), (512,)], ids=["width2", "width512"])
def test_osl_render_half_float_latents_and_grazing_lights(tmp_path, hidden):
    """One 4 x 4 render per decoder width: latents at the half limits; suns at 0 / 45 / 89.99 (lit),
    90.01 and 180 degrees (below: must add exactly nothing)."""
    if not _bpy_ok():
        pytest.skip("needs bpy with Cycles OSL")
    import bpy_scene as bs
    material = bs.load("blender_addon.material")
    k = 5
    asset = bs.random_asset(4, latent_dim=k, hidden=hidden, activation="relu", seed=11, name=f"ext{hidden[0]}")
    asset.latents = half_limit_latents(k)
    scene, plane, _ = bs.reset_scene(4)
    lit = [(0.0, 0.0, 0.5), (45.0, 60.0, 1.0), (89.99, -30.0, 2.0)]
    for i, (t, p, e) in enumerate(lit):
        bs.add_sun(scene, bs.direction(t, p), strength=e, name=f"Lit{i}")
    bs.add_sun(scene, bs.direction(90.01, 10.0), strength=5.0, name="Below1")
    bs.add_sun(scene, bs.direction(180.0, 0.0), strength=5.0, name="Below2")
    material.build_material(asset, plane, mode="key_lights")
    img = bs.rgb(bs.render(scene, os.path.join(str(tmp_path), "r.exr")))
    assert np.all(np.isfinite(img)) and np.all(img >= 0.0)
    wo = np.array([0.0, 0.0, 1.0])
    ref = sum(bs.reference(asset, bs.direction(t, p), wo, e) for t, p, e in lit)
    below = bs.reference(asset, bs.direction(90.01, 10.0), wo, 5.0) + bs.reference(asset, bs.direction(180.0, 0.0),
                                                                                   wo, 5.0)
    assert np.all(below == 0.0)
    assert np.any(ref > 0) and np.any((ref > 0) & (ref < 0.99 * X_MAX))   # not vacuous
    _close(img, ref, OSL_REL, OSL_ABS, f"OSL {hidden}")


@pytest.mark.bpy
def test_pca_node_group_render_extreme_coefficients(tmp_path):
    """PCA fallback (SVM): coefficients at +-65504 and subnormal, a sun at the normal (a grid direction),
    suns at 90.01 and 180 degrees: finite, >= 0, equal to the node group's numpy twin."""
    if not _bpy_ok():
        pytest.skip("needs bpy with Cycles OSL")
    import bpy_scene as bs
    material = bs.load("blender_addon.material")
    pca_nodes = bs.load("blender_addon.pca_nodes")
    asset = bs.random_pca_asset(4, k=4, seed=3)
    asset.pca_coeffs = half_limit_latents(4)
    scene, plane, _ = bs.reset_scene(4)
    scene.cycles.shading_system = False
    wi = np.array([0.0, 0.0, 1.0])
    bs.add_sun(scene, wi, strength=1.0, name="Top")
    bs.add_sun(scene, bs.direction(90.01, 10.0), strength=5.0, name="Below1")
    bs.add_sun(scene, bs.direction(180.0, 0.0), strength=5.0, name="Below2")
    material.build_material(asset, plane, representation="pca", mode="key_lights")
    img = bs.rgb(bs.render(scene, os.path.join(str(tmp_path), "p.exr")))
    assert np.all(np.isfinite(img)) and np.all(img >= 0.0)
    grid, n = pca_nodes.basis_grid(asset)
    wo = np.array([0.0, 0.0, 1.0])
    ref = pca_nodes.grid_reference(asset, grid, n, wi, wo)
    for d in (bs.direction(90.01, 10.0), bs.direction(180.0, 0.0)):
        assert np.all(pca_nodes.grid_reference(asset, grid, n, d, wo) == 0.0)
    assert np.any((ref > 0) & (ref < 0.99 * X_MAX))
    _close(img, ref, 2e-3, 1e-5, "PCA node group")
