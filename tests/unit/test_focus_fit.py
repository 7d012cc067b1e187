"""``fit --focus`` (trainer/fitting/focus_fit.py): the crop on the torus, the level, the weights honoured by every fit
(the paper's decoder, closure mode's lobes, PCA), the asset padded back to the tile, the shot's error, and bad
input refused naming the file with nothing written."""

from __future__ import annotations

import json
import types

import numpy as np
import pytest
from test_focus import _direction

from trainer.commands.cli import run as cli_main
from trainer.core import focus
from trainer.core.dataset import DatasetInfo, DenseDataset
from trainer.core.focus import FocusError
from trainer.core.preprocess import Whitening
from trainer.core.sampling import parse_spec
from trainer.fitting import focus_fit


def _shot(height=16, width=16, x0=10.0, x1=20.0, y0=2.0, y1=8.0, scale=2.0, n_configs=None, theta_o=50.0,
          theta_i=30.0, phi_i=90.0):
    """A shot over texels [x0, x1) x [y0, y1) (x past the width wraps the seam), ``scale`` texels per pixel,
    one view and one light direction."""
    xs = np.arange(x0, x1, scale) + 0.5 * scale
    ys = np.arange(y0, y1, scale) + 0.5 * scale
    gx, gy = np.meshgrid(xs, ys)
    tex = np.stack([gx.ravel(), gy.ravel()], axis=1)
    n = len(tex)
    asset = {"name": None, "source_shape": None if n_configs is None else [height, width, n_configs, 3]}
    return focus.build_requirements(height, width, tex, np.broadcast_to(np.eye(2) * scale, (n, 2, 2)),
                                    np.broadcast_to(_direction(theta_o), (n, 3)),
                                    np.broadcast_to(_direction(theta_i, phi_i), (n, 1, 3)), np.ones((n, 1)),
                                    [{"name": "Sun", "kind": "sun"}], cell=(1.0, 1.0), asset=asset)


def _dataset(height=16, width=16, spec="grid:4,4", seed=0):
    sampling = parse_spec(spec)
    rng = np.random.default_rng(seed)
    vals = rng.uniform(0.05, 1.0, size=(height, width, sampling.n_configs, 3)).astype(np.float32)
    return DenseDataset(vals, sampling, DatasetInfo(cosine_included=True, texel_size_mm=0.5, source="random"))


# -- the crop on the torus ----------------------------------------------------------------------------
def test_torus_crop_reads_across_the_seam():
    ds = _dataset(8, 8)
    view = ds.crop_torus(6, 5, 4, 6)
    rows, cols = (5 + np.arange(6)) % 8, (6 + np.arange(4)) % 8
    want = ds.array[np.ix_(rows, cols)]
    np.testing.assert_array_equal(view.to_array(), want)                     # blocks, split at the seam
    np.testing.assert_array_equal(view.block(1, 1, 3, 2), want[1:4, 1:3])
    np.testing.assert_array_equal(view.values([0, 23], [2, 3]), want.reshape(24, -1, 3)[[0, 23], [2, 3]])
    assert type(ds.crop_torus(1, 1, 4, 4)).__name__ == "CropView"             # no seam: the plain crop
    with pytest.raises(Exception, match="does not fit"):
        ds.crop_torus(8, 0, 2, 2)


# -- the plan ---------------------------------------------------------------------------------------
def test_plan_crop_level_and_weights():
    ds = _dataset()
    req = _shot(x0=11.0, x1=19.0, y0=3.0, n_configs=ds.n_configs)
    assert req.level == 1 and req.wraps[0] and req.crop[0] % 2 == 1        # the seen texels start at odd columns
    plan = focus_fit.plan_focus(req, ds)
    x, y, w, h = plan.crop
    rx, ry, rw, rh = req.crop
    assert x <= rx and x + w >= rx + rw and y <= ry and y + h >= ry + rh     # widened, never narrowed
    assert plan.level == 1 and x % 2 == 0 and y % 2 == 0 and w % 2 == 0 and h % 2 == 0   # whole blocks
    assert x + w > 16                                                        # continues across the seam
    sub = focus_fit.focus_dataset(ds, plan)
    assert (sub.height, sub.width) == (h // 2, w // 2) and sub.texel_size_mm == 1.0
    # texel (0, 0) of what the fit sees is the mean of the tile's block at the crop's origin
    block = ds.array[y:y + 2][:, [x % 16, (x + 1) % 16]].astype(np.float64).mean(axis=(0, 1))
    np.testing.assert_allclose(sub.block(0, 0, 1, 1)[0, 0], block, rtol=1e-6)
    wts = focus_fit.sampling_weights(plan, ds.sampling)
    assert wts.shape == (ds.n_configs,) and wts.mean() == pytest.approx(1.0) and wts.min() >= plan.floor - 1e-12
    assert wts.max() > 3.0                                                   # the shot's configuration stands out
    # a level that does not divide the tile is lowered to one that does
    odd = _dataset(12, 12)
    plan12 = focus_fit.plan_focus(_shot(12, 12, x0=2.0, x1=10.0, scale=4.0, n_configs=odd.n_configs), odd)
    assert plan12.req.level == 2 and plan12.level == 2
    plan12 = focus_fit.plan_focus(plan12.req, odd, level=3) if plan12.req.level_max >= 3 else plan12
    assert 12 % (1 << plan12.level) == 0


@pytest.mark.parametrize("case, match", [
    ("size", "another sample size"),
    ("sampling", "another sample or sampling"),
    ("floor", "0..1"),
    ("level", "outside 0.."),
    ("no arrays", "needs the arrays file"),
])
def test_plan_refuses_bad_input_naming_the_file(tmp_path, case, match):
    ds = _dataset()
    req = _shot(n_configs=ds.n_configs)
    path = focus.write_requirements(req, tmp_path / "shot.focus.json")
    kw = {}
    if case == "size":
        ds = _dataset(32, 32)
    elif case == "sampling":
        ds = _dataset(spec="grid:3,3")
    elif case == "floor":
        kw["floor"] = 1.5
    elif case == "level":
        kw["level"] = 9
    else:
        doc = json.loads(path.read_text())
        doc.pop("arrays")
        path.write_text(json.dumps(doc))
    with pytest.raises(FocusError, match=match) as err:
        focus_fit.plan_focus(path, ds, **kw)
    assert str(path) in str(err.value)


# -- the weights reach every fit ------------------------------------------------------------------------
def test_weighted_draws_follow_the_weights():
    from trainer.training.neural import draw, sampling_cdf
    cdf = sampling_cdf([1.0, 0.0, 3.0, 0.0, 6.0], 5)
    idx = draw(cdf, np.random.default_rng(0), 200_000)
    freq = np.bincount(idx, minlength=5) / idx.size
    np.testing.assert_allclose(freq, [0.1, 0.0, 0.3, 0.0, 0.6], atol=0.005)
    assert sampling_cdf(None, 5) is None
    for bad in ([1.0, 2.0], [1.0, -1.0, 1.0, 1.0, 1.0], [0.0] * 5, [np.nan, 1, 1, 1, 1]):
        with pytest.raises(Exception, match="weights"):
            sampling_cdf(bad, 5)


def _prepared(ds):
    from trainer.fitting.prepare import prepare
    return prepare(ds)


def test_neural_fit_draws_only_weighted_configurations(monkeypatch):
    from trainer.training import neural, neural_state
    ds = _dataset(4, 4)
    train = _prepared(ds)
    seen = []
    real = neural.draw
    monkeypatch.setattr(neural_state, "draw", lambda cdf, rng, size: seen.append(real(cdf, rng, size)) or seen[-1])
    wts = np.zeros(ds.n_configs)
    wts[[2, 5]] = [1.0, 3.0]
    cfg = neural.NeuralConfig(latent_dim=2, hidden=[8], max_steps=5, batch_size=512, progress=False,
                              early_stopping_patience=None, precision="fp32", threads=1)
    neural.fit_neural(train.values, train.light_dirs, train.view_dirs, cfg, config_weights=wts)
    drawn = np.concatenate(seen)
    assert len(seen) == 5 and set(np.unique(drawn)) == {2, 5}
    assert np.mean(drawn == 5) == pytest.approx(0.75, abs=0.03)


def test_lobe_fit_draws_only_weighted_configurations(monkeypatch):
    from trainer.training import lobes_torch
    ds = _dataset(4, 4)
    train = _prepared(ds)
    lights = []
    real = lobes_torch._batch_loss

    def spy(params, wi, wo, mean, std, target):
        lights.append(wi.detach().numpy().reshape(-1, 3))
        return real(params, wi, wo, mean, std, target)

    monkeypatch.setattr(lobes_torch, "_batch_loss", spy)
    wts = np.zeros(ds.n_configs)
    wts[7] = 1.0
    cfg = lobes_torch.LobeConfig(latent_dim=2, hidden=[8], max_steps=3, progress=False, threads=1, compile="off")
    lobes_torch.fit_lobes(train.values, train.light_dirs, train.view_dirs, train.whitening.mean,
                          train.whitening.std, cfg, config_weights=wts)
    got = np.concatenate(lights)
    assert len(lights) == 3
    np.testing.assert_allclose(got, np.broadcast_to(ds.sampling.light_dirs[7], got.shape), atol=1e-6)


def test_weighted_pca_fits_the_weighted_configurations_better():
    from trainer.fitting.pca import fit_pca
    rng = np.random.default_rng(1)
    T, C = 64, 24
    # the 20 light configurations vary strongly along 3 texel factors, the 4 heavy ones weakly along 3 others
    x = np.concatenate([0.3 * rng.normal(size=(T, 3)) @ rng.normal(size=(3, 4 * 3)),
                        3.0 * rng.normal(size=(T, 3)) @ rng.normal(size=(3, (C - 4) * 3))], axis=1)
    x = (x + 0.05 * rng.normal(size=x.shape)).reshape(8, 8, C, 3).astype(np.float32)
    w = np.full(C, 0.05)
    w[:4] = 20.0

    def weighted_err(model, weights):
        rec = model.reconstruct().reshape(8, 8, C, 3)
        return float(np.sum(weights[None, None, :, None] * (rec - x) ** 2))

    plain, weighted = fit_pca(x, 3), fit_pca(x, 3, config_weights=w)
    assert weighted_err(weighted, w) < 0.6 * weighted_err(plain, w)
    assert weighted_err(plain, np.ones(C)) <= weighted_err(weighted, np.ones(C))
    same = fit_pca(x, 3, config_weights=np.full(C, 2.0))                      # equal weights: the plain fit
    np.testing.assert_allclose(same.reconstruct(), plain.reconstruct(), atol=1e-4)


# -- back to the tile -----------------------------------------------------------------------------------
def test_pad_to_tile_places_the_crop_and_repeats_the_nearest_texel():
    ds = _dataset()
    plan = focus_fit.plan_focus(_shot(n_configs=ds.n_configs), ds)
    x, y, w, h = plan.crop_at_level
    th, tw = plan.tile_at_level
    lat = np.arange(h * w, dtype=np.float32).reshape(h, w, 1)
    asset = types.SimpleNamespace(height=h, width=w, latents=lat, pca_coeffs=None, albedo=lat.repeat(3, axis=2),
                                  whitening=Whitening(lat.repeat(3, axis=2), lat.repeat(3, axis=2) + 1),
                                  closure_tables="stale")
    focus_fit.pad_to_tile(asset, plan)
    assert (asset.height, asset.width) == (th, tw) and asset.latents.shape == (th, tw, 1)
    assert asset.closure_tables is None and asset.whitening.std.shape == (th, tw, 3)
    for r in range(h):
        for c in range(w):
            assert asset.latents[(y + r) % th, (x + c) % tw, 0] == lat[r, c, 0]
    # a texel outside the crop holds its nearest crop texel around the torus
    out_r = next(r for r in range(th) if (r - y) % th >= h)
    d_end, d_start = (out_r - (y + h - 1)) % th, (y - out_r) % th
    want_r = h - 1 if d_end <= d_start else 0
    assert asset.latents[out_r, x % tw, 0] == lat[want_r, 0, 0]


def test_shot_error_of_an_exact_asset_is_zero_at_the_shot_level():
    """An exact PCA asset (k = rank) at level 0, averaged over the shot's blocks, equals the block-averaged
    source: the shot error is ~0. A model that is not averaged (one texel per block) is far off."""
    from trainer.core.asset import Asset
    from trainer.fitting.pca import fit_pca
    from trainer.fitting.prepare import prepare

    ds = _dataset(8, 8, "grid:3,3")
    train = prepare(ds)
    k = min(64, ds.n_configs * 3)
    model = fit_pca(train, k)
    asset = Asset(name="exact", method="pca", height=8, width=8, sampling=ds.sampling, cosine_included=True,
                  texel_size_mm=0.5, whitening=train.whitening, pca_coeffs=model.coeffs, pca_basis=model.basis,
                  pca_mean=model.mean)
    req = _shot(8, 8, x0=1.0, x1=7.0, y0=1.0, y1=5.0, scale=2.0, n_configs=ds.n_configs)
    plan = focus_fit.plan_focus(req, ds)
    assert plan.level == 1
    m = focus_fit.shot_metrics(asset, ds, plan)
    assert m["shot"] < 2e-3 and m["uniform_configs"] < 2e-3 and m["blocks"] >= 4
    # the same asset read at level 0 texel (2r, 2c) only, as if it were the level-1 asset: not the filtered look
    sub = Whitening(train.whitening.mean[::2, ::2], train.whitening.std[::2, ::2])
    coarse = Asset(name="one texel", method="pca", height=4, width=4, sampling=ds.sampling, cosine_included=True,
                   texel_size_mm=1.0, whitening=sub,
                   pca_coeffs=model.coeffs[::2, ::2], pca_basis=model.basis, pca_mean=model.mean)
    assert focus_fit.shot_metrics(coarse, ds, plan)["shot"] > 0.05


# -- the command ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def source(tmp_path_factory):
    out = tmp_path_factory.mktemp("focus_src") / "fabric"
    assert cli_main(["synth", str(out), "--size", "16", "--sampling", "ubo2014:every=8"]) == 0
    return out


def _req_file(tmp_path, source, **kw):
    from trainer.formats import open_btf
    ds = open_btf(source)
    req = _shot(ds.height, ds.width, n_configs=ds.n_configs, **kw)
    return focus.write_requirements(req, tmp_path / "shot.focus.json"), ds


def test_fit_focus_writes_a_tile_asset_at_the_shot_level(tmp_path, source):
    from trainer.core.asset import read_asset
    path, ds = _req_file(tmp_path, source)
    out = tmp_path / "pca.nbtf"
    assert cli_main(["fit", str(source), str(out), "--method", "pca", "--focus", str(path)]) == 0
    asset = read_asset(out)
    assert (asset.height, asset.width) == (8, 8) and asset.texel_size_mm == pytest.approx(2 * ds.texel_size_mm)
    man = asset.manifest
    fo = man["training"]["focus"]
    assert fo["level"] == 1 and fo["file"] == str(path) and fo["floor"] == focus_fit.DEFAULT_FLOOR
    assert man["source"]["focus"]["tile"] == [16, 16] and man["source"]["shape"][:2] == [16, 16]
    assert man["training"]["holdout"]["n_samples"] > 0
    # the neural fit with its lobes: the closure tables cover the whole tile
    nout = tmp_path / "neural.nbtf"
    assert cli_main(["fit", str(source), str(nout), "--focus", str(path), "--latent", "2", "--layers", "1",
                     "--width", "8", "--max-steps", "5", "--lobe-steps", "3", "--lobe-width", "8"]) == 0
    na = read_asset(nout)
    assert na.latents.shape[:2] == (8, 8) and na.closure_tables is not None
    assert na.closure_tables.mean.shape[:2] == (8, 8) and na.closure_tables.coeffs.shape[:2] == (8, 8)
    # a focused asset refuses a lobe refit that would not see its crop
    assert cli_main(["lobes", str(nout), str(source), "--max-steps", "2"]) != 0


@pytest.mark.parametrize("case, match", [
    ("size", "another sample size"),
    ("crop", "drop --crop"),
    ("missing", "no such requirements file"),
])
def test_fit_focus_bad_input_is_one_message_and_no_asset(tmp_path, source, capsys, case, match):
    path, _ds = _req_file(tmp_path, source)
    args = ["fit", str(source), str(tmp_path / "x.nbtf"), "--method", "pca", "--focus", str(path)]
    if case == "size":
        big = _shot(32, 32, n_configs=_ds.n_configs)
        path = focus.write_requirements(big, tmp_path / "big.focus.json")
        args[-1] = str(path)
    elif case == "crop":
        args += ["--crop", "0,0,8,8"]
    else:
        args[-1] = str(tmp_path / "nothing.focus.json")
    assert cli_main(args) != 0
    err = capsys.readouterr().err
    assert match in err.lower() or match in err
    assert not (tmp_path / "x.nbtf").exists()
