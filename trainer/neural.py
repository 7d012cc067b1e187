"""Fitting a neural BTF on the CPU: latents + decoder, minibatches of (texel, configuration) samples.

``fit_neural(train, light_dirs, view_dirs, config, val=None, log=None) -> NeuralResult``
takes *whitened* log values (``trainer.preprocess``) of shape (H, W, C, 3) and
returns per-texel latents (H, W, k) and the decoder weights (``DecoderWeights``).

Latent modes (``NeuralConfig.mode``)
    ``"autodecoder"`` (default): a per-texel latent table optimized jointly with
    the decoder (DeepSDF-style auto-decoding; optional L2 penalty ``latent_l2``).
    ``"encoder"``: the paper's encoder (``trainer.models.Encoder``), trained end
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
    reproducible runs). torch threads come from ``trainer.threads``.

    Validation (``val``, e.g. held-out configurations of the same texels) uses a
    fixed random subset of ``val_samples`` samples, plain MSE in whitened space,
    every ``val_every`` steps; training stops after ``early_stopping_patience``
    checks without improvement and the best state is returned.

    PSNR in progress (``whitening``: the training data's per-texel mean and std):
    each check also reports ``psnr_db`` = 20 log10(peak / RMSE) in linear RGB,
    the unit of the held-out metrics of ``trainer.evaluate`` (peak: the largest
    reference value of the split), on the validation subset, or without a
    validation split on a fixed subset of the training samples
    (``psnr_split`` "validation" or "training"). The whitened loss cannot be
    read as an error by an artist; this can.

Checkpoints (``checkpoint`` path)
    One dict saved with ``torch.save`` atomically (``trainer.atomic.atomic_file``:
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
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import time
from collections.abc import Callable

import numpy as np
import torch

from .architecture import DEFAULT
from .atomic import atomic_file
from .decoder import ACTIVATIONS, DecoderWeights
from .errors import UsageError
from .models import Decoder, Encoder, abrdf_order, direction_features
from .preprocess import LOG_EPS, LOG_MAX, LOG_MIN
from .progress import progress
from .threads import configure_torch_threads

MODES = ("autodecoder", "encoder")
PRECISIONS = ("auto", "fp32", "bf16")
LOSSES = ("l2", "relative_l2")
CHECKPOINT_FORMAT = "nbtf-neural-checkpoint"
CHECKPOINT_VERSION = 1
RELATIVE_L2_EPS = 0.01
# Config fields that may differ between a checkpoint and the run resuming it.
_RESUMABLE_CHANGES = {"max_minutes", "max_steps", "checkpoint", "checkpoint_every_s", "progress",
                      "early_stopping_patience", "threads"}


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


def sampling_cdf(weights, n: int) -> np.ndarray | None:
    """The cumulative distribution (n,) float64 of drawing index i in proportion to ``weights[i]``; None for
    None (uniform). Refuses weights of another length, negative, non-finite or all zero."""
    if weights is None:
        return None
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.size != n:
        raise UsageError(f"{w.size} configuration weights for {n} configurations")
    if not np.all(np.isfinite(w)) or np.any(w < 0) or not w.sum() > 0:
        raise UsageError("configuration weights must be finite, >= 0 and not all 0")
    cdf = np.cumsum(w)
    return cdf / cdf[-1]


def draw(cdf: np.ndarray, rng: np.random.Generator, size) -> np.ndarray:
    """Indices drawn from the distribution ``cdf`` (sampling_cdf), int64 of ``size``."""
    return np.minimum(np.searchsorted(cdf, rng.random(size), side="right"), cdf.size - 1).astype(np.int64)


def lr_at(step: int, base_lr: float, warmup_steps: int, total_steps: int, final_ratio: float = 0.05) -> float:
    """Learning rate at ``step`` (0-based): linear warmup to ``base_lr``, then cosine to ``final_ratio * base_lr``.

    Past ``total_steps`` the rate stays at the final value.
    """
    warmup_steps = max(int(warmup_steps), 0)
    if step < warmup_steps:
        return base_lr * (step + 1) / warmup_steps
    span = max(int(total_steps) - warmup_steps, 1)
    t = min(max(step - warmup_steps, 0) / span, 1.0)
    return base_lr * (final_ratio + (1.0 - final_ratio) * 0.5 * (1.0 + math.cos(math.pi * t)))


def cpu_has_amx_bf16() -> bool:
    """True where the CPU has AMX bf16 tiles (Intel Sapphire Rapids and later; Linux /proc/cpuinfo)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return "amx_bf16" in line.split()
    except OSError:
        pass
    return False


def resolve_precision(precision: str) -> str:
    """``"auto"`` -> ``"bf16"`` where the CPU multiplies bf16 in AMX tiles (measured ~2x faster), else fp32."""
    if precision == "auto":
        return "bf16" if cpu_has_amx_bf16() else "fp32"
    return precision


# ---------------------------------------------------------------------------------------------
def _all_finite(values: np.ndarray, chunk: int = 1 << 22) -> bool:
    """``np.isfinite(values).all()`` in chunks (no temporary of the data's size)."""
    flat = values.reshape(-1)
    return all(np.isfinite(flat[i:i + chunk]).all() for i in range(0, flat.size, chunk))


def _check_inputs(train, light_dirs, view_dirs, val) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    train = np.asarray(train)
    if train.ndim != 4 or train.shape[-1] != 3:
        raise UsageError(f"neural: training data must be (H, W, C, 3), got shape {train.shape}")
    h, w, c, _ = train.shape
    if h < 1 or w < 1 or c < 1:
        raise UsageError(f"neural: empty training data of shape {train.shape}")
    light_dirs = np.asarray(light_dirs, dtype=np.float64)
    view_dirs = np.asarray(view_dirs, dtype=np.float64)
    if light_dirs.shape != (c, 3) or view_dirs.shape != (c, 3):
        raise UsageError(f"neural: need (C, 3) light and view directions for C = {c}, "
                         f"got {light_dirs.shape} and {view_dirs.shape}")
    if train.dtype != np.float32 or not train.flags.c_contiguous:
        train = np.ascontiguousarray(train, dtype=np.float32)  # the one copy, only if unavoidable
    if not _all_finite(train):
        raise UsageError("neural: training data holds NaN or Inf (whitened values must be finite)")
    if val is not None:
        vdata, vl, vv = val
        vdata = np.asarray(vdata)
        if vdata.ndim != 4 or vdata.shape[:2] != (h, w) or vdata.shape[-1] != 3:
            raise UsageError(f"neural: validation data must be (H, W, Cv, 3) with the training texel grid "
                             f"{h} x {w}, got {vdata.shape}")
        cv = vdata.shape[2]
        if np.shape(vl) != (cv, 3) or np.shape(vv) != (cv, 3):
            raise UsageError(f"neural: need (Cv, 3) validation directions for Cv = {cv}")
        if cv == 0:
            val = None
        elif not _all_finite(vdata):
            raise UsageError("neural: validation data holds NaN or Inf")
    return train, light_dirs, view_dirs


class PSNRProbe:
    """Linear-RGB PSNR of whitened predictions at fixed samples (texel indices ``t``, whitened ``target``).

    ``peak``: the largest linear reference value of the split the samples come from."""

    def __init__(self, t: torch.Tensor, target: torch.Tensor, mean: np.ndarray, std: np.ndarray, peak: float):
        self.mean = torch.as_tensor(np.asarray(mean, np.float32).reshape(-1, 3))[t]
        self.std = torch.as_tensor(np.asarray(std, np.float32).reshape(-1, 3))[t]
        self.peak = float(peak)
        self.reference = self.linear(target, slice(None))

    def linear(self, y: torch.Tensor, rows) -> torch.Tensor:
        z = (y.double() * self.std[rows] + self.mean[rows]).clamp(LOG_MIN, LOG_MAX)
        return (z.exp() - LOG_EPS).clamp_min(0.0)

    def psnr(self, sse: float, n: int) -> float | None:
        rmse = math.sqrt(sse / max(n, 1))
        return 20.0 * math.log10(self.peak / rmse) if rmse > 0 and self.peak > 0 else None


def split_peak(values: np.ndarray, mean: np.ndarray, std: np.ndarray) -> float:
    """The largest linear value of whitened ``values`` (H, W, C, 3): the inverse is monotonic per texel."""
    top = np.asarray(values, np.float32).reshape(np.asarray(mean).reshape(-1, 3).shape[0], -1, 3).max(axis=1)
    z = np.clip(top.astype(np.float64) * np.asarray(std, np.float64).reshape(-1, 3)
                + np.asarray(mean, np.float64).reshape(-1, 3), LOG_MIN, LOG_MAX)
    return float(np.max(np.exp(z) - LOG_EPS))


class _Fit:
    """The state of one fit: model, optimizer, data views, RNG; one training step; checkpoints."""

    def __init__(self, train: np.ndarray, light_dirs: np.ndarray, view_dirs: np.ndarray,
                 config: NeuralConfig, val, whitening=None, config_weights=None):
        self.config = config
        self.bf16 = resolve_precision(config.precision) == "bf16"
        self.height, self.width, self.n_configs, _ = train.shape
        self.n_texels = self.height * self.width
        k = config.latent_dim
        if config.mode == "encoder" and self.n_texels < 2:
            raise UsageError("neural: the encoder mode needs at least 2 texels (batch normalization); "
                             "use mode='autodecoder' for a single texel")
        self.data = torch.from_numpy(train.reshape(self.n_texels * self.n_configs, 3))  # no copy
        self.data_texels = self.data.view(self.n_texels, self.n_configs, 3)
        self.dirs = direction_features(light_dirs, view_dirs)
        # fit --focus: configurations drawn in proportion to the scene's weights (an importance-sampled weighted
        # loss: the same expected gradient as weighting each sample, with less variance); None: uniform
        self.config_cdf = sampling_cdf(config_weights, self.n_configs)

        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.decoder = Decoder(k, config.hidden, config.activation)
        self.encoder = None
        self.latents = None
        groups = [{"params": list(self.decoder.parameters()), "lr_scale": 1.0}]
        if config.mode == "autodecoder":
            gen = torch.Generator().manual_seed(config.seed)
            self.latents = torch.nn.Parameter(torch.randn(self.n_texels, k, generator=gen) * config.latent_init_std)
            groups.append({"params": [self.latents], "lr_scale": config.latent_lr_scale})
        else:
            self.order = torch.from_numpy(abrdf_order(light_dirs, view_dirs))
            self.encoder = Encoder(self.n_configs, k, config.encoder_channels)
            groups.append({"params": list(self.encoder.parameters()), "lr_scale": 1.0})
        self.optimizer = torch.optim.Adam(groups, lr=config.lr, foreach=True)

        self.step = 0
        self.seconds = 0.0
        self.best_val = math.inf
        self.best_state = None
        self.bad_checks = 0
        self.history: list[list] = []
        self.samples_seen = 0
        self._val = self._prepare_val(val) if val is not None else None
        # PSNR (linear RGB) at the validation samples, else at a fixed subset of the training samples
        self._psnr = self._psnr_probe = None
        self.psnr_split = None
        if whitening is not None:
            mean, std = whitening
            if self._val is not None:
                self._psnr = PSNRProbe(self._val[0], self._val[2], mean, std, split_peak(val[0], mean, std))
                self.psnr_split = "validation"
            else:
                self._psnr_probe = self._prepare_val((train, light_dirs, view_dirs), stream=2)
                self._psnr = PSNRProbe(self._psnr_probe[0], self._psnr_probe[2], mean, std,
                                       split_peak(train, mean, std))
                self.psnr_split = "training"
        self.last_psnr = None

    # -- validation ----------------------------------------------------------------------------
    def _prepare_val(self, val, stream: int = 1):
        vdata, vl, vv = val
        vdata = np.asarray(vdata)
        cv = vdata.shape[2]
        rng = np.random.default_rng([self.config.seed, stream])  # independent of the training stream
        n = min(self.config.val_samples, self.n_texels * cv)
        if n == self.n_texels * cv:  # small enough: every validation sample, exactly
            t, c = np.divmod(np.arange(n), cv)
        elif self.config.mode == "encoder":  # encoding costs per texel: draw from a few texels
            n_tex = min(self.n_texels, max(1, n // 64), 512)
            texels = np.sort(rng.choice(self.n_texels, size=n_tex, replace=False))
            t = texels[rng.integers(0, n_tex, size=n)]
        else:
            t = rng.integers(0, self.n_texels, size=n)
        if n != self.n_texels * cv:
            c = rng.integers(0, cv, size=n)
        flat = vdata.reshape(self.n_texels, cv, 3)
        target = torch.from_numpy(np.ascontiguousarray(flat[t, c], dtype=np.float32))
        dirs = direction_features(np.asarray(vl), np.asarray(vv))[torch.from_numpy(c)]
        return torch.from_numpy(t), dirs, target

    def _latents_for(self, texels: torch.Tensor) -> torch.Tensor:
        """Latents of the given texels without gradients (encoder: eval mode, in chunks)."""
        if self.latents is not None:
            return self.latents.detach()[texels]
        unique, inverse = torch.unique(texels, return_inverse=True)
        self.encoder.eval()
        chunks = []
        for i in range(0, unique.numel(), 64):
            part = unique[i:i + 64]
            chunks.append(self.encoder(self.data_texels[part][:, self.order]))
        self.encoder.train()
        return torch.cat(chunks)[inverse]

    @torch.no_grad()
    def validate(self) -> float:
        """Whitened MSE on the validation samples (and, with a PSNR probe on them, ``last_psnr``)."""
        return self._evaluate(self._val, self._psnr if self._psnr_probe is None else None)

    @torch.no_grad()
    def probe_psnr(self) -> float | None:
        """PSNR (dB) at the probe: the validation samples' (set by ``validate``) or the training subset's."""
        if self._psnr_probe is not None:
            self._evaluate(self._psnr_probe, self._psnr)
        return self.last_psnr

    def _evaluate(self, samples, probe: PSNRProbe | None) -> float:
        t, dirs, target = samples
        lat = self._latents_for(t)
        total = lin = 0.0
        for i in range(0, t.numel(), 65536):
            rows = slice(i, i + 65536)
            out = self.decoder(torch.cat([lat[rows], dirs[rows]], 1))
            total += float(((out - target[rows]) ** 2).sum())
            if probe is not None:
                lin += float(((probe.linear(out, rows) - probe.reference[rows]) ** 2).sum())
        if probe is not None:
            self.last_psnr = probe.psnr(lin, t.numel() * 3)
        return total / (t.numel() * 3)

    # -- one step ------------------------------------------------------------------------------
    def set_lr(self, total_steps: int) -> float:
        cfg = self.config
        lr = lr_at(self.step, cfg.lr, cfg.warmup_steps, total_steps, cfg.final_lr_ratio)
        for group in self.optimizer.param_groups:
            group["lr"] = lr * group["lr_scale"]
        return lr

    def train_step(self) -> float:
        cfg = self.config
        if self.latents is not None:
            if self.config_cdf is None:
                flat = torch.from_numpy(self.rng.integers(0, self.n_texels * self.n_configs, size=cfg.batch_size))
                texels = flat // self.n_configs
                configs = flat - texels * self.n_configs
            else:
                texels = torch.from_numpy(self.rng.integers(0, self.n_texels, size=cfg.batch_size))
                configs = torch.from_numpy(draw(self.config_cdf, self.rng, cfg.batch_size))
                flat = texels * self.n_configs + configs
            target = self.data[flat]
            lat = torch.nn.functional.embedding(texels, self.latents)
            penalty = cfg.latent_l2 * (lat ** 2).sum(1).mean() if cfg.latent_l2 > 0 else None
        else:
            n_tex = min(cfg.encoder_texels, self.n_texels)
            per = max(1, cfg.batch_size // n_tex)
            texels = torch.from_numpy(self.rng.integers(0, self.n_texels, size=n_tex))
            if self.config_cdf is None:
                configs = torch.from_numpy(self.rng.integers(0, self.n_configs, size=(n_tex, per))).reshape(-1)
            else:
                configs = torch.from_numpy(draw(self.config_cdf, self.rng, n_tex * per))
            abrdf = self.data_texels[texels]                      # (T, C, 3)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
                lat = self.encoder(abrdf[:, self.order]).float().repeat_interleave(per, dim=0)
            target = abrdf.reshape(-1, 3)[(torch.arange(n_tex).repeat_interleave(per) * self.n_configs) + configs]
            penalty = None
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            out = self.decoder(torch.cat([lat, self.dirs[configs]], 1))
        out = out.float()
        diff2 = (out - target) ** 2
        if cfg.loss == "relative_l2":
            diff2 = diff2 / (out.detach() ** 2 + RELATIVE_L2_EPS)
        loss = diff2.mean()
        if penalty is not None:
            loss = loss + penalty
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.step += 1
        self.samples_seen += out.shape[0]
        return float(loss.detach())

    # -- state ---------------------------------------------------------------------------------
    def _model_state(self) -> dict:
        state = {"decoder": {k: v.detach().clone() for k, v in self.decoder.state_dict().items()}}
        if self.latents is not None:
            state["latents"] = self.latents.detach().clone()
        else:
            state["encoder"] = {k: v.detach().clone() for k, v in self.encoder.state_dict().items()}
        return state

    def _load_model_state(self, state: dict) -> None:
        self.decoder.load_state_dict(state["decoder"])
        with torch.no_grad():
            if self.latents is not None:
                self.latents.copy_(state["latents"])
            else:
                self.encoder.load_state_dict(state["encoder"])

    def remember_best(self) -> None:
        self.best_state = self._model_state()

    def checkpoint_dict(self) -> dict:
        bit = self.rng.bit_generator.state
        return {
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "config": self.config.to_json(),
            "data_shape": [self.height, self.width, self.n_configs],
            "model": self._model_state(),
            "optimizer": self.optimizer.state_dict(),
            "numpy_rng": {"bit_generator": bit["bit_generator"],
                          "state": int(bit["state"]["state"]), "inc": int(bit["state"]["inc"]),
                          "has_uint32": int(bit["has_uint32"]), "uinteger": int(bit["uinteger"])},
            "torch_rng": torch.get_rng_state(),
            "step": self.step, "seconds": self.seconds, "samples_seen": self.samples_seen,
            "best_val": self.best_val, "bad_checks": self.bad_checks,
            "best_state": self.best_state,
            "history": [list(h) for h in self.history],
        }

    def save_checkpoint(self, path: str) -> None:
        directory = os.path.dirname(os.path.abspath(path))
        os.makedirs(directory, exist_ok=True)
        with atomic_file(path, "wb") as f:
            torch.save(self.checkpoint_dict(), f)

    def load_checkpoint(self, path: str) -> None:
        try:
            ck = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises a variety of errors for a bad file
            raise UsageError(f"{path}: not a readable neural checkpoint ({exc})") from None
        if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
            raise UsageError(f"{path}: not a neural BTF checkpoint")
        if ck.get("version") != CHECKPOINT_VERSION:
            raise UsageError(f"{path}: checkpoint version {ck.get('version')} is not supported")
        if list(ck["data_shape"]) != [self.height, self.width, self.n_configs]:
            raise UsageError(f"{path}: checkpoint was trained on data of shape {ck['data_shape']} (H, W, C), "
                             f"this data is {[self.height, self.width, self.n_configs]}")
        mine = self.config.to_json()
        changed = sorted(k for k, v in ck["config"].items() if k not in _RESUMABLE_CHANGES and mine.get(k) != v)
        if changed:
            raise UsageError(f"{path}: checkpoint configuration differs in {', '.join(changed)}; "
                             "resume with the same settings or use another checkpoint path")
        self._load_model_state(ck["model"])
        self.optimizer.load_state_dict(ck["optimizer"])
        r = ck["numpy_rng"]
        self.rng.bit_generator.state = {"bit_generator": r["bit_generator"],
                                        "state": {"state": int(r["state"]), "inc": int(r["inc"])},
                                        "has_uint32": int(r["has_uint32"]), "uinteger": int(r["uinteger"])}
        torch.set_rng_state(ck["torch_rng"])
        self.step = int(ck["step"])
        self.seconds = float(ck["seconds"])
        self.samples_seen = int(ck["samples_seen"])
        self.best_val = float(ck["best_val"])
        self.bad_checks = int(ck["bad_checks"])
        self.best_state = ck["best_state"]
        self.history = [list(h) for h in ck["history"]]

    # -- results -------------------------------------------------------------------------------
    @torch.no_grad()
    def final_latents(self) -> np.ndarray:
        if self.latents is not None:
            lat = self.latents.detach()
        else:
            lat = self._latents_for(torch.arange(self.n_texels))
        return lat.numpy().astype(np.float32).reshape(self.height, self.width, -1)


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
