"""Fitting a neural BTF on the CPU: latents + decoder, minibatches of (texel, configuration) samples.

``fit_neural(train, light_dirs, view_dirs, config, val=None, log=None) -> NeuralResult``
takes *whitened* log values (``trainer.core.preprocess``) of shape (H, W, C, 3) and
returns per-texel latents (H, W, k) and the decoder weights (``DecoderWeights``).

Latent modes (``NeuralConfig.mode``)
    ``"autodecoder"`` (default): a per-texel latent table optimized jointly with
    the decoder (DeepSDF-style auto-decoding; optional L2 penalty ``latent_l2``).
    ``"encoder"``: the paper's encoder (``trainer.training.models.Encoder``), trained end
    to end; each step encodes ``encoder_texels`` texels' full training ABRDFs and
    decodes ``batch_size // encoder_texels`` random configurations of each; the
    final latents are the encoder's outputs (batch norm in eval mode).

    Why the default is the auto-decoder (measured with
    ``benchmarks/bench_neural.py --compare-modes``: synthetic fabric 64 x 64,
    UBO2014, 20 % of the configurations held out, same time budget, 2 shared
    CPU cores): after 1 minute the auto-decoder's held-out RMSE (whitened) was
    0.22 (PCA(8) with barycentric interpolation: 0.46, reached after 8 s), the
    encoder's 0.51 (it had not reached PCA). An encoder step must convolve every
    sampled texel's whole ABRDF (18,000 configurations; the cost of ~1,000
    decoder samples per texel), so in the same time it makes 5-6 x fewer
    decoder samples and fewer steps. The auto-decoder's cost per sample is
    the decoder alone, and compression only needs latents for the training
    texels, which the table provides directly.

Training loop
    ``precision="auto"`` runs the forward/backward matmuls in bf16 (torch
    autocast; weights, Adam state, loss and validation stay fp32) where the CPU
    has AMX bf16 units: measured about 2 x the fp32 samples/s on a Sapphire
    Rapids core pair and the same validation loss per step; elsewhere fp32.
    Each step draws ``batch_size`` flat indices into the (H*W*C) samples with a
    numpy ``Generator`` (PCG64) seeded by ``seed``, gathers targets, latents and
    the precomputed stereographic direction features by index (no per-sample
    Python), and takes one Adam step (``foreach`` implementation). The learning
    rate follows ``lr_at`` (linear warmup, then cosine decay to
    ``final_lr_ratio * lr``) over ``schedule_steps`` steps, else ``max_steps``,
    else the number of steps projected from the time budget (then the schedule,
    like the run itself, depends on the machine's speed: use ``max_steps`` for
    reproducible runs). torch threads come from ``trainer.training.threads``.

    Validation (``val``, e.g. held-out configurations of the same texels) uses a
    fixed random subset of ``val_samples`` samples, plain MSE in whitened space,
    every ``val_every`` steps; training stops after ``early_stopping_patience``
    checks without improvement and the best state is returned.

    PSNR in progress (``whitening``: the training data's per-texel mean and std):
    each check also reports ``psnr_db`` = 20 log10(peak / RMSE) in linear RGB,
    the unit of the held-out metrics of ``trainer.fitting.evaluate`` (peak: the largest
    reference value of the split), on the validation subset, or without a
    validation split on a fixed subset of the training samples
    (``psnr_split`` "validation" or "training"). The whitened loss cannot be
    read as an error by an artist; this can.

Checkpoints (``checkpoint`` path)
    One dict saved with ``torch.save`` atomically (``trainer.core.atomic.atomic_file``:
    a temporary file, then ``os.replace``) every ``checkpoint_every_s`` seconds, at the end and on
    KeyboardInterrupt: decoder/encoder state, latents, Adam state, numpy and
    torch RNG states, step, elapsed seconds, best validation loss and state,
    history, config. Only tensors and plain Python types, so it loads with
    ``torch.load(weights_only=True)``. If the file exists, ``fit_neural``
    resumes from it and continues exactly as an uninterrupted run would
    (same steps, same weights), given the same learning-rate schedule length
    (``schedule_steps``, or the same ``max_steps``; a larger ``max_steps``
    extends a finished run with a stretched schedule); ``max_minutes`` counts
    the time of all runs together. A checkpoint from another architecture, mode or data shape is
    refused with a ``UsageError``.

Degenerate data: 1 x 1 texel and a single configuration train normally in
auto-decoder mode; the encoder mode needs at least 2 texels (batch norm
statistics) and says so with a ``UsageError``.

This module holds the configuration, the result and the fit loop (``fit_neural``); the fit's state, its
checkpoints, the PSNR probe and the sampling helpers are in ``trainer.training.neural_state`` (re-exported here).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import time
from collections.abc import Callable

import numpy as np

from ..core.architecture import DEFAULT
from ..core.decoder import ACTIVATIONS, DecoderWeights
from ..core.errors import UsageError
from ..core.progress import progress
from .neural_state import (  # noqa: F401 (re-exported: trainer.training.neural is their interface)
    _RESUMABLE_CHANGES,
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    RELATIVE_L2_EPS,
    PSNRProbe,
    _all_finite,
    _check_inputs,
    _Fit,
    cpu_has_amx_bf16,
    draw,
    lr_at,
    resolve_precision,
    sampling_cdf,
    split_peak,
)
from .threads import configure_torch_threads

MODES = ("autodecoder", "encoder")
PRECISIONS = ("auto", "fp32", "bf16")
LOSSES = ("l2", "relative_l2")


@dataclasses.dataclass
class NeuralConfig:
    """Everything that defines a neural fit; saved with checkpoints and assets."""

    latent_dim: int = DEFAULT.latent
    hidden: list[int] = dataclasses.field(default_factory=lambda: list(DEFAULT.hidden))
    activation: str = DEFAULT.activation
    mode: str = "autodecoder"
    # 32768: 0.53 of the fp32 GEMM rate on 2 quiet cores (16384: 0.47, 65536: 0.46) at the same held-out
    # RMSE after 36 s (benchmarks/bench_neural.py --batch-size B --minutes 0.6)
    batch_size: int = 32768
    lr: float = 2e-2
    latent_lr_scale: float = 3.0      # latents learn at lr * this (each gets few samples per step)
    warmup_steps: int = 100
    schedule_steps: int | None = None  # cosine length; None: max_steps, else projected from max_minutes
    final_lr_ratio: float = 0.05
    latent_init_std: float = 0.1
    latent_l2: float = 0.0            # penalty on mean squared latent norm (auto-decoder)
    encoder_texels: int = 32          # texels encoded per step (encoder mode)
    encoder_channels: list[int] = dataclasses.field(default_factory=lambda: [16, 32, 64, 64])
    max_minutes: float = 10.0
    max_steps: int | None = None
    seed: int = 0
    checkpoint: str | None = None
    checkpoint_every_s: float = 60.0
    early_stopping_patience: int | None = 20
    val_every: int = 250
    val_samples: int = 65536
    loss: str = "l2"
    precision: str = "auto"           # "fp32", "bf16" (autocast matmuls, fp32 weights) or "auto"
    threads: int | None = None
    progress: bool = True

    def validate(self) -> None:
        if self.mode not in MODES:
            raise UsageError(f"neural: unknown mode {self.mode!r}; known: {', '.join(MODES)}")
        if self.loss not in LOSSES:
            raise UsageError(f"neural: unknown loss {self.loss!r}; known: {', '.join(LOSSES)}")
        if self.activation not in ACTIVATIONS:
            raise UsageError(f"neural: unknown activation {self.activation!r}; known: {', '.join(ACTIVATIONS)}")
        if self.latent_dim < 1:
            raise UsageError(f"neural: latent dimension must be >= 1, got {self.latent_dim}")
        if any(int(h) < 1 for h in self.hidden):
            raise UsageError(f"neural: hidden layer widths must be >= 1, got {list(self.hidden)}")
        if self.batch_size < 1:
            raise UsageError(f"neural: batch size must be >= 1, got {self.batch_size}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise UsageError(f"neural: learning rate must be positive, got {self.lr}")
        if self.max_steps is not None and self.max_steps < 0:
            raise UsageError(f"neural: max_steps must be >= 0, got {self.max_steps}")
        if not (self.max_minutes > 0):
            raise UsageError(f"neural: max_minutes must be positive, got {self.max_minutes}")
        if self.precision not in PRECISIONS:
            raise UsageError(f"neural: unknown precision {self.precision!r}; known: {', '.join(PRECISIONS)}")
        if self.val_every < 1 or self.val_samples < 1 or self.encoder_texels < 1:
            raise UsageError("neural: val_every, val_samples and encoder_texels must be >= 1")

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = [int(h) for h in self.hidden]
        d["encoder_channels"] = [int(c) for c in self.encoder_channels]
        return d


@dataclasses.dataclass
class NeuralResult:
    latents: np.ndarray          # (H, W, k) float32
    decoder: DecoderWeights
    stats: dict


def fit_neural(train: np.ndarray, light_dirs: np.ndarray, view_dirs: np.ndarray,
               config: NeuralConfig | None = None, val=None,
               log: Callable[[dict], None] | None = None, whitening=None, config_weights=None) -> NeuralResult:
    """Fit latents and decoder to whitened log values ``train`` (H, W, C, 3); see the module docstring.

    ``val``: ``(values (H, W, Cv, 3), light_dirs (Cv, 3), view_dirs (Cv, 3))`` or None.
    ``log``: called with one dict per event (``{"event": "progress" | "val" | "checkpoint" |
    "done", ...}``), for machine-readable progress.
    ``whitening``: ``(mean, std)`` (H, W, 3) of ``train``; with it every check reports a PSNR (dB).
    ``config_weights``: (C,) >= 0, or None: configurations are drawn in proportion to them (``fit --focus``:
    the loss weighted by a scene's (wi, wo) distribution); the validation loss stays unweighted.
    """
    config = copy.deepcopy(config) if config is not None else NeuralConfig()
    config.validate()
    train, light_dirs, view_dirs = _check_inputs(train, light_dirs, view_dirs, val)
    if val is not None and np.asarray(val[0]).shape[2] == 0:
        val = None
    threads = configure_torch_threads(config.threads)
    emit = log or (lambda record: None)

    if whitening is not None:
        whitening = (getattr(whitening, "mean", None), getattr(whitening, "std", None)) \
            if not isinstance(whitening, tuple) else whitening
    fit = _Fit(train, light_dirs, view_dirs, config, val, whitening, config_weights)
    resumed = False
    if config.checkpoint and os.path.exists(config.checkpoint):
        fit.load_checkpoint(config.checkpoint)
        resumed = True
        emit({"event": "resumed", "step": fit.step, "seconds": round(fit.seconds, 3)})

    budget_s = config.max_minutes * 60.0
    start_seconds = fit.seconds
    t0 = time.perf_counter()
    last_ckpt = t0
    last_report = t0
    report_losses: list[float] = []
    last_train_loss = math.nan
    stopped = "max_steps" if config.max_steps is not None else "max_minutes"
    bar = progress(total=config.max_steps if config.max_steps is not None else int(budget_s),
                   desc=f"neural {config.mode}", enabled=config.progress,
                   unit="step" if config.max_steps is not None else "s")
    bar_pos = 0
    if config.max_steps is not None:
        bar.update(fit.step)
        bar_pos = fit.step
    steps_at_start = fit.step
    samples_at_start = fit.samples_seen

    def elapsed() -> float:
        return start_seconds + (time.perf_counter() - t0)

    def total_steps_now() -> int:
        if config.schedule_steps is not None:
            return config.schedule_steps
        if config.max_steps is not None:
            return config.max_steps
        run_s = time.perf_counter() - t0
        done = fit.step - steps_at_start
        if done < 20 or run_s <= 0:
            return max(10 * config.warmup_steps, fit.step + 1)
        remaining = max(budget_s - elapsed(), 0.0)
        return int(fit.step + remaining * done / run_s)

    def record_val() -> bool:
        """Validate (if there is a split), update history/best; True when early stopping triggers."""
        nonlocal report_losses
        train_loss = float(np.mean(report_losses)) if report_losses else last_train_loss
        report_losses = []
        val_loss = fit.validate() if fit._val is not None else None
        psnr = fit.probe_psnr()
        fit.history.append([round(elapsed(), 3), fit.step, train_loss, val_loss])
        stop = False
        if val_loss is None and psnr is not None:
            emit({"event": "val", "step": fit.step, "seconds": round(elapsed(), 3), "train_loss": train_loss,
                  "val_loss": None, "psnr_db": psnr, "psnr_split": fit.psnr_split})
        if val_loss is not None:
            if val_loss < fit.best_val * (1.0 - 1e-4):
                fit.best_val = val_loss
                fit.bad_checks = 0
                fit.remember_best()
            else:
                fit.bad_checks += 1
                patience = config.early_stopping_patience
                stop = patience is not None and fit.bad_checks >= patience
            emit({"event": "val", "step": fit.step, "seconds": round(elapsed(), 3), "train_loss": train_loss,
                  "val_loss": val_loss, "best_val_loss": fit.best_val, "psnr_db": psnr,
                  "psnr_split": fit.psnr_split})
        return stop

    try:
        while True:
            if config.max_steps is not None and fit.step >= config.max_steps:
                stopped = "max_steps"
                break
            if elapsed() >= budget_s:
                stopped = "max_minutes"
                break
            lr = fit.set_lr(total_steps_now())
            last_train_loss = fit.train_step()
            if not math.isfinite(last_train_loss):
                raise UsageError(f"neural: training diverged at step {fit.step} (loss {last_train_loss}); "
                                 "lower the learning rate")
            report_losses.append(last_train_loss)
            if fit.step % config.val_every == 0 and record_val():
                stopped = "early_stopping"
                break
            now = time.perf_counter()
            if now - last_report >= 0.5:
                last_report = now
                rate = (fit.samples_seen - samples_at_start) / max(now - t0, 1e-9)
                if config.max_steps is not None:
                    bar.update(fit.step - bar_pos)
                    bar_pos = fit.step
                else:
                    pos = min(int(elapsed()), int(budget_s))
                    bar.update(pos - bar_pos)
                    bar_pos = pos
                bar.set_postfix(loss=f"{last_train_loss:.4g}", samples_s=f"{rate:,.0f}", lr=f"{lr:.2g}")
                emit({"event": "progress", "step": fit.step, "seconds": round(elapsed(), 3),
                      "train_loss": last_train_loss, "lr": lr, "samples_per_s": rate,
                      "eta_s": round(_eta(config, fit.step, steps_at_start, now - t0, budget_s - elapsed()), 1)})
            if config.checkpoint and now - last_ckpt >= config.checkpoint_every_s:
                fit.seconds = elapsed()
                fit.save_checkpoint(config.checkpoint)
                last_ckpt = time.perf_counter()
                emit({"event": "checkpoint", "step": fit.step, "path": config.checkpoint})
    except KeyboardInterrupt:
        if config.checkpoint:
            fit.seconds = elapsed()
            fit.save_checkpoint(config.checkpoint)
        bar.close()
        raise
    # The checkpoint holds the state *before* the closing validation, so that a run resumed from it
    # goes through exactly the validations (and best-state choices) of an uninterrupted run.
    fit.seconds = elapsed()
    if config.checkpoint:
        fit.save_checkpoint(config.checkpoint)
        emit({"event": "checkpoint", "step": fit.step, "path": config.checkpoint})
    if report_losses or not fit.history or fit.history[-1][1] != fit.step:
        if record_val():
            stopped = "early_stopping"
    fit.seconds = elapsed()
    bar.close()

    if fit.best_state is not None:
        fit._load_model_state(fit.best_state)
    run_s = time.perf_counter() - t0
    run_samples = fit.samples_seen - samples_at_start
    stats = {
        "mode": config.mode,
        "steps": fit.step,
        "epochs": fit.samples_seen / float(fit.n_texels * fit.n_configs),
        "seconds": fit.seconds,
        "samples_per_s": run_samples / run_s if run_s > 0 and run_samples else 0.0,
        "train_loss": float(np.mean([h[2] for h in fit.history[-1:]])) if fit.history else math.nan,
        "best_val_loss": fit.best_val if math.isfinite(fit.best_val) else None,
        "last_psnr_db": fit.last_psnr, "psnr_split": fit.psnr_split,
        "history": [tuple(h) for h in fit.history],
        "resumed": resumed,
        "stopped": stopped,
        "threads": threads,
        "precision": "bf16" if fit.bf16 else "fp32",
        "decoder_parameters": fit.decoder.n_parameters,
        "batch_size": config.batch_size,
        "config": config.to_json(),
    }
    result = NeuralResult(fit.final_latents(), fit.decoder.to_weights(), stats)
    emit({"event": "done", **{k: v for k, v in stats.items() if k not in ("history", "config")}})
    return result


def _eta(config: NeuralConfig, step: int, steps_at_start: int, run_s: float, time_left: float) -> float:
    if config.max_steps is not None and step > steps_at_start:
        by_steps = (config.max_steps - step) * run_s / (step - steps_at_start)
        return max(min(by_steps, time_left), 0.0)
    return max(time_left, 0.0)
