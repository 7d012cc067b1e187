"""torch twin of the lobe decoder (``trainer.core.lobes``) and its fit.

``LobeDecoder`` is the MLP ``[latent, stereographic(wo)] -> raw``; ``lobe_params``
and ``reflectance`` are the head and the closure sum of ``trainer.core.lobes``, in
torch (closures from ``trainer.training.closures_torch``, Cycles' own formulas). The
tests check module, head and closures against the numpy reference.

``fit_lobes`` fits the lobe decoder (and, unless they are given and frozen,
the per-texel latents) to whitened log values, the same loss as the paper's
decoder: ``(log(f_cos + LOG_EPS) - mean) / std`` against the prepared data, so
closure mode's RMSEs use the same keys and units as neural and PCA.

Training draws (texel, view) pairs and, for each, ``lights_per_view``
configurations with that view where the sampling is a product (UBO2014, grid):
the decoder runs once per (texel, view) as it does once per shading point in
the shader, and every light of the batch reuses its closures.

Budget: ``max_steps`` (reproducible: the same steps on any machine with the same
thread count), with ``max_minutes`` as a safety cap; without ``max_steps`` the
time budget alone (the schedule then depends on the machine's speed). Each
check reports a PSNR (dB, linear RGB, as ``trainer.training.neural``) on the validation
samples, or without a validation split on a fixed subset of the training ones.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from ..core.architecture import DEFAULT
from ..core.errors import UsageError
from ..core.lobes import (
    ALPHA_MAX,
    ALPHA_MIN,
    COLOR_LOG_MAX,
    COLOR_LOG_MIN,
    KNOT_FALLOFF,
    RAMP_KNOTS,
    RAW_CLAMP,
    TILT_EPS,
    TILT_S_MAX,
    LobeDecoderWeights,
    LobeLayout,
)
from ..core.preprocess import LOG_EPS
from ..core.progress import progress
from . import closures_torch as ct
from .models import layer_arrays, load_layers, mlp_forward, stereographic
from .neural import PSNRProbe, draw, lr_at, sampling_cdf, split_peak
from .threads import configure_torch_threads


class LobeDecoder(nn.Module):
    """MLP ``[latent (k), stereographic(wo) (2)] -> raw (layout.n_outputs)``; see ``trainer.core.lobes``."""

    def __init__(self, latent_dim: int, layout: LobeLayout, hidden=(64, 64), activation: str = "relu"):
        super().__init__()
        self.latent_dim = int(latent_dim)
        self.layout = layout
        self.hidden = [int(h) for h in hidden]
        self.activation = activation
        widths = [self.latent_dim + 2, *self.hidden, layout.n_outputs]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        return mlp_forward(self.layers, self.activation, inputs)

    def raw(self, latents: torch.Tensor, wo: torch.Tensor) -> torch.Tensor:
        so = stereographic(wo.to(latents.dtype))
        if so.dim() == 1:
            so = so.expand(latents.shape[0], 2)
        return self(torch.cat([latents, so], dim=1))

    def to_weights(self) -> LobeDecoderWeights:
        return LobeDecoderWeights(self.latent_dim, self.layout, *layer_arrays(self.layers), self.activation)

    @classmethod
    def from_weights(cls, dec: LobeDecoderWeights) -> LobeDecoder:
        module = cls(dec.latent_dim, dec.layout, dec.hidden_widths, dec.activation)
        load_layers(module.layers, dec.weights, dec.biases)
        return module


def inverse_stereographic(s: torch.Tensor) -> torch.Tensor:
    r2 = (s * s).sum(-1, keepdim=True)
    return torch.cat([2.0 * s, 1.0 - r2], dim=-1) / (1.0 + r2)


def tilt(r: torch.Tensor) -> torch.Tensor:
    rho = torch.sqrt((r * r).sum(-1, keepdim=True) + TILT_EPS)
    return inverse_stereographic(TILT_S_MAX * r * (torch.tanh(rho) / rho))


def tangent_for(normal: torch.Tensor) -> torch.Tensor:
    t = -normal * normal[..., 0:1]
    t = t + torch.nn.functional.pad(torch.ones_like(normal[..., :1]), (0, 2))
    return t / torch.linalg.vector_norm(t, dim=-1, keepdim=True).clamp_min(1e-12)


def lobe_params(layout: LobeLayout, raw: torch.Tensor, mean: torch.Tensor) -> dict[str, torch.Tensor]:
    """Twin of ``trainer.core.lobes.lobe_params``."""
    raw = torch.nan_to_num(raw, nan=0.0).clamp(-RAW_CLAMP, RAW_CLAMP)
    scale = torch.exp(torch.nan_to_num(mean, nan=COLOR_LOG_MIN).clamp(COLOR_LOG_MIN, COLOR_LOG_MAX))
    sl = layout.slices()
    n = raw.shape[0]
    sp = torch.nn.functional.softplus
    falloff = torch.as_tensor(KNOT_FALLOFF, dtype=raw.dtype)[:, None]
    out: dict[str, torch.Tensor] = {}
    if layout.ramps:
        axes, colors = [], []
        for r in range(layout.ramps):
            if r == 0:
                axes.append(torch.tensor([0.0, 0.0, 1.0], dtype=raw.dtype).expand(n, 3))
            else:
                axes.append(tilt(raw[:, sl[f"ramp{r}_tilt"]]))
            knots = sp(raw[:, sl[f"ramp{r}_knots"]]).reshape(n, RAMP_KNOTS, 3) * falloff
            colors.append(knots * scale[:, None, :])
        out["ramp_axes"] = torch.stack(axes, dim=1)
        out["ramp_colors"] = torch.stack(colors, dim=1)
    if layout.specular:
        m = tilt(raw[:, sl["ggx_tilt"]])
        out["ggx_normal"] = m
        out["ggx_tangent"] = tangent_for(m)
        out["ggx_alpha"] = ALPHA_MIN + (ALPHA_MAX - ALPHA_MIN) * torch.sigmoid(raw[:, sl["ggx_alpha"]])
        out["ggx_tint"] = sp(raw[:, sl["ggx_tint"]]) * scale
    return out


def reflectance(params: dict[str, torch.Tensor], wi: torch.Tensor, wo: torch.Tensor) -> torch.Tensor:
    """Twin of ``trainer.core.lobes.reflectance``: f_cos (..., 3); directions (..., 3) in the tangent frame.

    Leading dimensions broadcast: the fit passes parameters (B, 1, ...) of B (texel, view) pairs and
    lights (B, L, 3), so the closures of a pair serve its L lights without copies.
    """
    some = params.get("ramp_axes", params.get("ggx_normal"))
    dtype = some.dtype
    wi, wo = wi.to(dtype), wo.to(dtype)
    ng = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    f = torch.zeros((), dtype=dtype)
    if "ramp_axes" in params:
        for r in range(params["ramp_axes"].shape[-2]):
            f = f + ct.diffuse_ramp(params["ramp_axes"][..., r, :], params["ramp_colors"][..., r, :, :], wi, wo, ng)
    if "ggx_normal" in params:
        a = params["ggx_alpha"]
        g = ct.microfacet_ggx(params["ggx_normal"], params["ggx_tangent"], a[..., 0], a[..., 1], wi, wo, ng)
        f = f + params["ggx_tint"] * g[..., None]
    above = (wi[..., 2] > 0.0) & (wo[..., 2] > 0.0)
    f = torch.nan_to_num(f, nan=0.0, posinf=0.0)
    return torch.where(above[..., None], f, torch.zeros_like(f))


def whitened_log(f: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """The loss space of every fit: ``(log(max(f, 0) + LOG_EPS) - mean) / std`` (``preprocess``)."""
    return (torch.log(f.clamp_min(0.0) + LOG_EPS) - mean) / std


# -- fitting --------------------------------------------------------------------------------------------
@dataclasses.dataclass
class LobeConfig:
    """Everything that defines a lobe fit; saved in the asset's manifest."""

    latent_dim: int = DEFAULT.latent
    hidden: list[int] = dataclasses.field(default_factory=lambda: list(DEFAULT.lobe_hidden))
    activation: str = DEFAULT.activation
    ramps: int = DEFAULT.lobe_ramps
    specular: bool = True
    batch_views: int = 2048          # (texel, view) pairs per step
    lights_per_view: int = 8         # configurations per pair (product samplings)
    lr: float = 1e-2
    latent_lr_scale: float = 3.0
    warmup_steps: int = 100
    final_lr_ratio: float = 0.05
    latent_init_std: float = 0.1
    max_minutes: float = 2.0
    max_steps: int | None = None
    val_every: int = 200
    val_samples: int = 65536
    seed: int = 0
    threads: int | None = None
    progress: bool = True
    # torch.compile the closure sum and the loss (fused elementwise kernels: about 5 x faster per step,
    # benchmarks/bench_closure.py --compile): "auto" compiles for budgets of COMPILE_MIN_MINUTES or more
    # (the first compile takes a minute or two, a cached one seconds); eager if compiling fails.
    compile: str = "auto"

    def validate(self) -> None:
        from ..core.decoder import ACTIVATIONS
        if self.compile not in ("auto", "on", "off"):
            raise UsageError(f"lobes: compile must be auto, on or off, got {self.compile!r}")
        if self.activation not in ACTIVATIONS:
            raise UsageError(f"lobes: unknown activation {self.activation!r}; known: {', '.join(ACTIVATIONS)}")
        if self.latent_dim < 1 or any(int(h) < 1 for h in self.hidden):
            raise UsageError(f"lobes: latent_dim and widths must be >= 1, got {self.latent_dim}, {self.hidden}")
        try:
            LobeLayout(int(self.ramps), bool(self.specular))
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        if self.batch_views < 1 or self.lights_per_view < 1:
            raise UsageError("lobes: batch_views and lights_per_view must be >= 1")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise UsageError(f"lobes: learning rate must be positive, got {self.lr}")
        if not (self.max_minutes > 0):
            raise UsageError(f"lobes: max_minutes must be positive, got {self.max_minutes}")
        if self.max_steps is not None and self.max_steps < 0:
            raise UsageError(f"lobes: max_steps must be >= 0, got {self.max_steps}")

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = [int(h) for h in self.hidden]
        return d


@dataclasses.dataclass
class LobeResult:
    latents: np.ndarray              # (H, W, k) float32 (the given ones when frozen)
    decoder: LobeDecoderWeights
    stats: dict


COMPILE_MIN_MINUTES = 3.0


def _batch_loss(params: dict, wi: torch.Tensor, wo: torch.Tensor, mean: torch.Tensor, std: torch.Tensor,
                target: torch.Tensor) -> torch.Tensor:
    """Mean squared whitened-log error of the closures ``params`` (B, 1, ...) at lights ``wi`` (B, L, 3)."""
    pred = whitened_log(reflectance(params, wi, wo), mean, std)
    return ((pred - target) ** 2).mean()


def _loss_function(config: LobeConfig, emit):
    """The batch loss, compiled where it pays (see LobeConfig.compile), else eager."""
    want = config.compile == "on" or (config.compile == "auto" and config.max_steps is None
                                      and config.max_minutes >= COMPILE_MIN_MINUTES)
    if not want:
        return _batch_loss, False
    try:
        return torch.compile(_batch_loss, dynamic=False), True
    except Exception as exc:  # noqa: BLE001  (no compiler, unsupported platform: train eagerly)
        emit({"event": "stage", "message": f"lobes: torch.compile unavailable ({exc}); training eagerly"})
        return _batch_loss, False


def _view_groups(view_dirs: np.ndarray) -> list[np.ndarray]:
    """Configuration indices grouped by identical view direction (rounded to 1e-6)."""
    keys = np.round(np.asarray(view_dirs, np.float64), 6)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")
    bounds = np.flatnonzero(np.diff(inverse[order])) + 1
    return np.split(order, bounds)


def _eta(max_steps: int | None, step: int, run_s: float, budget_s: float) -> float:
    """Seconds left: by the step rate under a step budget (at most the time cap), else by the time budget."""
    left = max(budget_s - run_s, 0.0)
    if max_steps is not None and step > 0:
        return max(min((max_steps - step) * run_s / step, left), 0.0)
    return left


def fit_lobes(train: np.ndarray, light_dirs: np.ndarray, view_dirs: np.ndarray, mean: np.ndarray,
              std: np.ndarray, config: LobeConfig | None = None, latents: np.ndarray | None = None,
              train_latents: bool | None = None, val=None,
              log: Callable[[dict], None] | None = None, config_weights=None) -> LobeResult:
    """Fit the lobe decoder to whitened log values ``train`` (H, W, C, 3).

    ``mean``, ``std`` (H, W, 3): the whitening of ``train``. ``latents`` (H, W, k): start from these
    (e.g. a neural fit's); they stay fixed unless ``train_latents`` (default: trained when not given).
    ``val``: ``(values (H, W, Cv, 3), light_dirs, view_dirs)`` or None: its loss is reported, and the
    best decoder on it is kept. ``config_weights``: (C,) >= 0 or None: views, and the lights of a view, are
    drawn in proportion to them (``fit --focus``), so each configuration is drawn in proportion to its weight.
    """
    config = copy.deepcopy(config) if config is not None else LobeConfig()
    if latents is not None:
        config.latent_dim = int(np.asarray(latents).shape[-1])
    config.validate()
    train = np.asarray(train, dtype=np.float32)
    if train.ndim != 4 or train.shape[3] != 3:
        raise UsageError(f"lobes: training values must be (H, W, C, 3), got {train.shape}")
    H, W, C, _ = train.shape
    T = H * W
    light_dirs = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    view_dirs = np.asarray(view_dirs, np.float64).reshape(-1, 3)
    if light_dirs.shape[0] != C or view_dirs.shape[0] != C:
        raise UsageError(f"lobes: {C} configurations but {light_dirs.shape[0]} light / {view_dirs.shape[0]} "
                         "view directions")
    threads = configure_torch_threads(config.threads)
    emit = log or (lambda record: None)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    layout = LobeLayout(int(config.ramps), bool(config.specular))
    decoder = LobeDecoder(config.latent_dim, layout, config.hidden, config.activation)
    if train_latents is None:
        train_latents = latents is None
    if latents is None:
        gen = torch.Generator().manual_seed(config.seed)
        lat = torch.randn(T, config.latent_dim, generator=gen) * config.latent_init_std
    else:
        lat = torch.as_tensor(np.asarray(latents, np.float32).reshape(T, -1)).clone()
    groups = [{"params": list(decoder.parameters()), "lr_scale": 1.0}]
    if train_latents:
        lat = nn.Parameter(lat)
        groups.append({"params": [lat], "lr_scale": config.latent_lr_scale})
    optimizer = torch.optim.Adam(groups, lr=config.lr)

    data = torch.from_numpy(np.ascontiguousarray(train.reshape(T, C, 3)))
    mean_t = torch.as_tensor(np.asarray(mean, np.float32).reshape(T, 3))
    std_t = torch.as_tensor(np.asarray(std, np.float32).reshape(T, 3))
    li = torch.as_tensor(light_dirs, dtype=torch.float32)
    vi = torch.as_tensor(view_dirs, dtype=torch.float32)
    groups_by_view = _view_groups(view_dirs)
    n_views = len(groups_by_view)
    counts = np.array([g.size for g in groups_by_view])
    padded = np.stack([g[np.arange(counts.max()) % g.size] for g in groups_by_view])  # (V, maxL)
    padded_t = torch.from_numpy(padded)
    counts_t = torch.from_numpy(counts)
    view_cdf = light_cdf = None
    if config_weights is not None:   # fit --focus: P(view) ~ its configurations' weight, P(light | view) ~ weight
        cw = np.asarray(sampling_cdf(config_weights, C), np.float64)
        cw = np.diff(cw, prepend=0.0)
        per = np.where(np.arange(counts.max())[None, :] < counts[:, None], cw[padded], 0.0)   # (V, maxL)
        view_cdf = sampling_cdf(per.sum(axis=1), n_views)
        rows = np.cumsum(per, axis=1)
        light_cdf = torch.from_numpy(rows / np.maximum(rows[:, -1:], 1e-300))

    def samples(split, stream: int):
        """A fixed random subset (texels, wi, wo, whitened targets) of a split, and its PSNR probe."""
        vvals = np.asarray(split[0], np.float32).reshape(T, -1, 3)
        vrng = np.random.default_rng([config.seed, stream])
        n = min(config.val_samples, vvals.shape[0] * vvals.shape[1])
        if n == vvals.shape[0] * vvals.shape[1]:   # small enough: every sample once, exactly
            vt, vc = np.divmod(np.arange(n), vvals.shape[1])
        else:
            vt = vrng.integers(0, T, size=n)
            vc = vrng.integers(0, vvals.shape[1], size=n)
        out = (torch.from_numpy(vt), torch.as_tensor(np.asarray(split[1], np.float32)[vc]),
               torch.as_tensor(np.asarray(split[2], np.float32)[vc]), torch.from_numpy(vvals[vt, vc]))
        return out, PSNRProbe(out[0], out[3], mean, std, split_peak(vvals, mean, std))

    val_data = probe_data = None
    if val is not None and np.asarray(val[0]).shape[2] > 0:
        val_data, probe = samples(val, 1)
        psnr_split = "validation"
    else:   # no validation split: the PSNR of a fixed subset of the training samples
        probe_data, probe = samples((train, light_dirs, view_dirs), 2)
        psnr_split = "training"
    last_psnr = None

    def predict(texels, wi, wo):
        z = lat[texels]
        raw = decoder.raw(z, wo)
        return whitened_log(reflectance(lobe_params(layout, raw, mean_t[texels]), wi, wo), mean_t[texels],
                            std_t[texels])

    @torch.no_grad()
    def evaluate(data) -> float:
        """Whitened MSE at ``data``; sets ``last_psnr`` (linear RGB, the probe's split)."""
        nonlocal last_psnr
        t, wi, wo, target = data
        total = lin = 0.0
        for s in range(0, t.numel(), 16384):
            rows = slice(s, s + 16384)
            pred = predict(t[rows], wi[rows], wo[rows])
            total += float(((pred - target[rows]) ** 2).sum())
            lin += float(((probe.linear(pred, rows) - probe.reference[rows]) ** 2).sum())
        last_psnr = probe.psnr(lin, t.numel() * 3)
        return total / (t.numel() * 3)

    def validate() -> float | None:
        if val_data is None:
            evaluate(probe_data)
            return None
        return evaluate(val_data)

    budget = config.max_minutes * 60.0
    total_steps = config.max_steps
    t0 = time.perf_counter()
    step, history, best, best_state = 0, [], math.inf, None
    losses: list[float] = []
    bar = progress(total=config.max_steps if config.max_steps is not None else int(budget), desc="lobes",
                   enabled=config.progress, unit="step" if config.max_steps is not None else "s")
    bar_pos, last_report = 0, t0
    L = config.lights_per_view
    stopped = "max_steps" if config.max_steps is not None else "max_minutes"
    loss_fn, compiled = _loss_function(config, emit)
    while True:
        elapsed = time.perf_counter() - t0
        if config.max_steps is not None and step >= config.max_steps:
            break
        if elapsed >= budget:   # the time budget, or the safety cap of a step budget
            stopped = "max_minutes"
            break
        if config.max_steps is None:
            total_steps = int(step + (budget - elapsed) * step / elapsed) if step >= 20 else 10 * config.warmup_steps
        lr = lr_at(step, config.lr, config.warmup_steps, max(total_steps, 1), config.final_lr_ratio)
        for g in optimizer.param_groups:
            g["lr"] = lr * g["lr_scale"]
        B = config.batch_views
        texels = torch.from_numpy(rng.integers(0, T, size=B))
        if view_cdf is None:
            views = torch.from_numpy(rng.integers(0, n_views, size=B))
            pick = (torch.from_numpy(rng.random((B, L))) * counts_t[views, None]).long()
        else:
            views = torch.from_numpy(draw(view_cdf, rng, B))
            pick = torch.searchsorted(light_cdf[views], torch.from_numpy(rng.random((B, L))), right=True)
            pick = torch.minimum(pick, counts_t[views, None] - 1)
        cfg = padded_t[views[:, None], pick]                                  # (B, L) configuration indices
        wo = vi[cfg[:, 0]]
        raw = decoder.raw(lat[texels], wo)
        params = {k: v.unsqueeze(1) for k, v in lobe_params(layout, raw, mean_t[texels]).items()}
        args_ = (params, li[cfg], wo[:, None, :], mean_t[texels][:, None], std_t[texels][:, None],
                 data[texels[:, None], cfg])
        try:
            loss = loss_fn(*args_)
        except Exception as exc:  # noqa: BLE001  (a compile that fails at its first call)
            if not compiled:
                raise
            emit({"event": "stage", "message": f"lobes: compiled step failed ({type(exc).__name__}); eager"})
            loss_fn, compiled = _batch_loss, False
            loss = loss_fn(*args_)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        step += 1
        value = float(loss.detach())
        if not math.isfinite(value):
            raise UsageError(f"lobes: training diverged at step {step} (loss {value}); lower the learning rate")
        losses.append(value)
        if step % config.val_every == 0:
            v = validate()
            history.append([round(time.perf_counter() - t0, 3), step, float(np.mean(losses)), v])
            losses = []
            if v is not None and v < best:
                best = v
                best_state = (copy.deepcopy(decoder.state_dict()), lat.detach().clone() if train_latents else None)
            emit({"event": "val", "step": step, "seconds": history[-1][0], "train_loss": history[-1][2],
                  "val_loss": v, "psnr_db": last_psnr, "psnr_split": psnr_split, "stage": "lobes"})
        now = time.perf_counter()
        if now - last_report >= 0.5:
            last_report = now
            pos = step if config.max_steps is not None else min(int(now - t0), int(budget))
            bar.update(pos - bar_pos)
            bar_pos = pos
            bar.set_postfix(loss=f"{value:.4g}", lr=f"{lr:.2g}")
            emit({"event": "progress", "step": step, "seconds": round(now - t0, 3), "train_loss": value,
                  "lr": lr, "eta_s": round(_eta(config.max_steps, step, now - t0, budget), 1), "stage": "lobes"})
    v = validate()
    history.append([round(time.perf_counter() - t0, 3), step, float(np.mean(losses)) if losses else None, v])
    if v is not None and v < best:
        best, best_state = v, None
    if best_state is not None:
        decoder.load_state_dict(best_state[0])
        if best_state[1] is not None:   # trained latents go back with their decoder
            with torch.no_grad():
                lat.copy_(best_state[1])
    bar.close()
    stats = {"steps": step, "seconds": time.perf_counter() - t0, "stopped": stopped, "threads": threads,
             "train_loss": history[-1][2], "best_val_loss": best if math.isfinite(best) else None,
             "last_psnr_db": last_psnr, "psnr_split": psnr_split,
             "history": history, "latents_trained": bool(train_latents), "compiled": compiled,
             "decoder_parameters": int(sum(p.numel() for p in decoder.parameters())), "config": config.to_json()}
    emit({"event": "done", "stage": "lobes", "steps": step})
    out_lat = lat.detach().numpy().reshape(H, W, -1).astype(np.float32)
    return LobeResult(out_lat, decoder.to_weights(), stats)
