"""Neural fitting: schedule, determinism, exact resume, early stopping, degenerate data, bad input."""

from __future__ import annotations

import math
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import torch

from trainer.core import decoder as ref
from trainer.core.errors import UsageError
from trainer.core.sampling import directions_from_angles
from trainer.training.neural import NeuralConfig, fit_neural, lr_at
from trainer.training.threads import available_cores, configure_torch_threads, thread_count


def _smooth_data(h=4, w=4, c=60, seed=0):
    """Whitened-looking smooth ABRDFs: per-texel random combinations of smooth functions of wi, wo."""
    rng = np.random.default_rng(seed)
    tl = np.arccos(rng.uniform(0.2, 1.0, c))
    tv = np.arccos(rng.uniform(0.2, 1.0, c))
    light = directions_from_angles(tl, rng.uniform(-np.pi, np.pi, c))
    view = directions_from_angles(tv, rng.uniform(-np.pi, np.pi, c))
    feats = np.concatenate([light, view, light * view], axis=1)            # (c, 9)
    coef = rng.normal(size=(h * w, 9, 3))
    values = np.tanh(np.einsum("tfk,cf->tck", coef, feats))
    values = (values - values.mean(1, keepdims=True)) / (values.std(1, keepdims=True) + 1e-6)
    return values.reshape(h, w, c, 3).astype(np.float32), light, view


def _tiny(**kw):
    base = dict(latent_dim=3, hidden=[16, 16], batch_size=256, lr=1e-2, warmup_steps=5, max_steps=40,
                val_every=10, progress=False, max_minutes=5.0, precision="fp32")  # bf16 is slow at tiny sizes
    base.update(kw)
    return NeuralConfig(**base)


def test_lr_schedule_warmup_and_cosine():
    assert lr_at(0, 1.0, 10, 110) == pytest.approx(0.1)
    assert lr_at(9, 1.0, 10, 110) == pytest.approx(1.0)
    assert lr_at(10, 1.0, 10, 110) == pytest.approx(1.0)
    assert lr_at(60, 1.0, 10, 110, final_ratio=0.0) == pytest.approx(0.5)
    assert lr_at(110, 1.0, 10, 110, final_ratio=0.1) == pytest.approx(0.1)
    assert lr_at(10_000, 1.0, 10, 110, final_ratio=0.1) == pytest.approx(0.1)
    assert lr_at(0, 2.0, 0, 100) == pytest.approx(2.0)
    values = [lr_at(s, 1.0, 10, 110) for s in range(10, 200)]
    assert all(a >= b for a, b in zip(values, values[1:]))


def test_fit_learns_and_returns_consistent_result():
    data, light, view = _smooth_data()
    val = (data[:, :, :15], light[:15], view[:15])
    res = fit_neural(data[:, :, 15:], light[15:], view[15:], _tiny(max_steps=100, lr=3e-2), val=val)
    assert res.latents.shape == (4, 4, 3) and res.latents.dtype == np.float32
    st = res.stats
    assert st["steps"] == 100 and st["mode"] == "autodecoder" and st["resumed"] is False
    assert st["best_val_loss"] is not None and st["best_val_loss"] < 0.9   # variance of the data is 1
    assert st["samples_per_s"] > 0 and st["epochs"] == pytest.approx(100 * 256 / (16 * 45))
    assert len(st["history"]) == 10 and all(len(h) == 4 for h in st["history"])
    # The returned decoder + latents reproduce the best validation loss through the numpy reference.
    lat = np.repeat(res.latents.reshape(16, 1, 3), 15, axis=1).reshape(-1, 3)
    wi = np.tile(light[:15], (16, 1))
    wo = np.tile(view[:15], (16, 1))
    pred = ref.evaluate(res.decoder, lat, wi, wo)
    mse = float(np.mean((pred - val[0].reshape(-1, 3)) ** 2))
    assert mse == pytest.approx(st["best_val_loss"], rel=1e-4)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_same_seed_same_result_other_seed_differs(precision):
    data, light, view = _smooth_data()
    a = fit_neural(data, light, view, _tiny(seed=3, precision=precision))
    b = fit_neural(data, light, view, _tiny(seed=3, precision=precision))
    c = fit_neural(data, light, view, _tiny(seed=4, precision=precision))
    assert a.stats["precision"] == precision
    np.testing.assert_array_equal(a.latents, b.latents)
    for wa, wb in zip(a.decoder.weights, b.decoder.weights):
        np.testing.assert_array_equal(wa, wb)
    assert not np.array_equal(a.latents, c.latents)


def _resume_check(tmp_path, mode, n=20, precision="fp32"):
    data, light, view = _smooth_data(c=48)
    val = (data[:, :, :8], light[:8], view[:8])
    train = (data[:, :, 8:], light[8:], view[8:])
    kw = dict(mode=mode, precision=precision, schedule_steps=2 * n, val_every=n // 2, encoder_texels=4,
              encoder_channels=[4, 8])
    straight = fit_neural(*train, _tiny(max_steps=2 * n, **kw), val=val)
    ck = str(tmp_path / f"{mode}.ckpt")
    first = fit_neural(*train, _tiny(max_steps=n, checkpoint=ck, **kw), val=val)
    assert first.stats["resumed"] is False
    # A fresh process state: scramble the global RNGs before resuming.
    torch.manual_seed(12345)
    np.random.seed(999)  # noqa: NPY002 (the legacy global state is what we scramble)
    resumed = fit_neural(*train, _tiny(max_steps=2 * n, checkpoint=ck, **kw), val=val)
    assert resumed.stats["resumed"] is True and resumed.stats["steps"] == 2 * n
    np.testing.assert_allclose(resumed.latents, straight.latents, atol=1e-6)
    for wa, wb in zip(resumed.decoder.weights + resumed.decoder.biases,
                      straight.decoder.weights + straight.decoder.biases):
        np.testing.assert_allclose(wa, wb, atol=1e-6)
    assert resumed.stats["best_val_loss"] == pytest.approx(straight.stats["best_val_loss"], rel=1e-6)
    flat = [[float(v) for v in h[1:]] for h in resumed.stats["history"]]
    expected = [[float(v) for v in h[1:]] for h in straight.stats["history"]]
    assert np.allclose(flat, expected, rtol=1e-6)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_resume_is_exact_autodecoder(tmp_path, precision):
    _resume_check(tmp_path, "autodecoder", precision=precision)


def test_resume_is_exact_encoder(tmp_path):
    _resume_check(tmp_path, "encoder", n=10)


def test_checkpoint_is_one_plain_dict(tmp_path):
    data, light, view = _smooth_data()
    ck = tmp_path / "run.ckpt"
    fit_neural(data, light, view, _tiny(max_steps=5, checkpoint=str(ck)))
    d = torch.load(ck, weights_only=True)
    for key in ("model", "optimizer", "numpy_rng", "torch_rng", "step", "config", "best_val", "history"):
        assert key in d
    assert d["step"] == 5 and d["config"]["hidden"] == [16, 16]
    assert not list(tmp_path.glob("*.tmp*"))  # written atomically, nothing left behind


def test_resume_refuses_other_architecture(tmp_path):
    data, light, view = _smooth_data()
    ck = str(tmp_path / "run.ckpt")
    fit_neural(data, light, view, _tiny(max_steps=3, checkpoint=ck))
    with pytest.raises(UsageError, match="hidden"):
        fit_neural(data, light, view, _tiny(max_steps=6, checkpoint=ck, hidden=[8]))
    with pytest.raises(UsageError, match="shape"):
        fit_neural(data[:2], light, view, _tiny(max_steps=6, checkpoint=ck))


def test_early_stopping_stops_and_keeps_best():
    data, light, view = _smooth_data()
    rng = np.random.default_rng(5)
    noise_val = (rng.normal(size=(4, 4, 10, 3)).astype(np.float32), light[:10], view[:10])  # unlearnable
    res = fit_neural(data, light, view, _tiny(max_steps=2000, val_every=5, early_stopping_patience=3,
                                              lr=3e-2), val=noise_val)
    st = res.stats
    assert st["stopped"] == "early_stopping" and st["steps"] < 2000
    assert st["best_val_loss"] == pytest.approx(min(h[3] for h in st["history"]))


def test_max_minutes_stops():
    data, light, view = _smooth_data()
    res = fit_neural(data, light, view, _tiny(max_steps=None, max_minutes=0.5 / 60))
    assert res.stats["stopped"] == "max_minutes" and res.stats["seconds"] < 5.0 and res.stats["steps"] >= 1


def test_encoder_mode_trains():
    data, light, view = _smooth_data()
    res = fit_neural(data, light, view, _tiny(mode="encoder", max_steps=30, encoder_texels=8,
                                              encoder_channels=[4, 8]))
    assert res.latents.shape == (4, 4, 3) and np.all(np.isfinite(res.latents))
    assert res.stats["mode"] == "encoder"


def test_single_texel_single_configuration():
    data, light, view = _smooth_data(h=1, w=1, c=1)
    data[:] = 0.7
    res = fit_neural(data, light, view, _tiny(max_steps=100, lr=3e-2))
    assert res.latents.shape == (1, 1, 3)
    pred = ref.evaluate(res.decoder, res.latents.reshape(1, 3), light, view)
    np.testing.assert_allclose(pred, 0.7, atol=0.05)
    with pytest.raises(UsageError, match="at least 2 texels"):
        fit_neural(data, light, view, _tiny(mode="encoder", max_steps=3))


def test_single_configuration_many_texels_encoder():
    data, light, view = _smooth_data(h=3, w=2, c=1)
    res = fit_neural(data, light, view, _tiny(mode="encoder", max_steps=5, encoder_texels=4,
                                              encoder_channels=[4]))
    assert res.latents.shape == (3, 2, 3)


@pytest.mark.parametrize("bad", [
    dict(mode="vae"), dict(loss="l1"), dict(activation="gelu"), dict(batch_size=0), dict(latent_dim=0),
    dict(hidden=[0]), dict(lr=-1.0), dict(precision="fp16"),
])
def test_bad_config_is_usage_error(bad):
    data, light, view = _smooth_data()
    with pytest.raises(UsageError):
        fit_neural(data, light, view, _tiny(**bad))


def test_bad_data_is_usage_error():
    data, light, view = _smooth_data()
    with pytest.raises(UsageError, match="directions"):
        fit_neural(data, light[:5], view, _tiny())
    with pytest.raises(UsageError, match=r"\(H, W, C, 3\)"):
        fit_neural(data[0], light, view, _tiny())
    bad = data.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(UsageError, match="NaN"):
        fit_neural(bad, light, view, _tiny())
    with pytest.raises(UsageError, match="validation"):
        fit_neural(data, light, view, _tiny(), val=(data[:2], light, view))


def test_relative_l2_loss_and_log_records():
    data, light, view = _smooth_data()
    records = []
    res = fit_neural(data, light, view, _tiny(loss="relative_l2", max_steps=20), log=records.append)
    assert math.isfinite(res.stats["train_loss"])
    assert records[-1]["event"] == "done" and records[-1]["steps"] == 20


def test_bf16_training_reaches_fp32_quality():
    data, light, view = _smooth_data(c=80)
    val = (data[:, :, :20], light[:20], view[:20])
    losses = {p: fit_neural(data[:, :, 20:], light[20:], view[20:], _tiny(max_steps=120, precision=p),
                            val=val).stats["best_val_loss"] for p in ("fp32", "bf16")}
    assert losses["bf16"] < 1.15 * losses["fp32"] + 0.01


def test_threads_follow_affinity(monkeypatch):
    assert 1 <= available_cores() <= (len(__import__("os").sched_getaffinity(0)))
    monkeypatch.setenv("NBTF_NUM_THREADS", "1")
    assert thread_count() == 1 and thread_count(3) == 3
    before = torch.get_num_threads()
    try:
        assert configure_torch_threads(1) == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_neural_modules_keep_torch_out_of_numpy_modules():
    code = ("import sys; import trainer.core.decoder, trainer.core.preprocess, trainer.training.threads; "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=str(pathlib.Path(__file__).resolve().parents[2]))


_RESUME_SCRIPT = """
import sys, numpy as np
sys.path[:0] = [{root!r}, {tests!r}]
from test_neural import _smooth_data, _tiny
from trainer.training.neural import fit_neural
data, light, view = _smooth_data(c=48)
r = fit_neural(data, light, view, _tiny(max_steps=30, schedule_steps=30, checkpoint={ck!r}))
assert r.stats["resumed"]
np.savez({out!r}, latents=r.latents, *r.decoder.weights)
"""


def test_resume_in_a_fresh_process(tmp_path):
    import os
    data, light, view = _smooth_data(c=48)
    straight = fit_neural(data, light, view, _tiny(max_steps=30, schedule_steps=30))
    ck, out = str(tmp_path / "run.ckpt"), str(tmp_path / "out.npz")
    fit_neural(data, light, view, _tiny(max_steps=15, schedule_steps=30, checkpoint=ck))
    tests = os.path.dirname(os.path.abspath(__file__))
    script = _RESUME_SCRIPT.format(root=os.path.dirname(os.path.dirname(tests)), tests=tests, ck=ck, out=out)
    env = dict(os.environ, NBTF_NUM_THREADS=str(torch.get_num_threads()))
    subprocess.run([sys.executable, "-c", script], check=True, env=env)
    with np.load(out) as z:
        np.testing.assert_allclose(z["latents"], straight.latents, atol=1e-6)
        for i, w in enumerate(straight.decoder.weights):
            np.testing.assert_allclose(z[f"arr_{i}"], w, atol=1e-6)
