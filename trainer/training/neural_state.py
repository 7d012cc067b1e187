"""The state of one neural fit (``trainer.training.neural`` re-exports its public names): the model, optimizer,
data views and RNG of ``_Fit``, one training step, the atomic checkpoints (``trainer.core.atomic``) and their
resume checks, the PSNR probe, and the helpers shared with the lobe fit (``sampling_cdf``, ``draw``,
``lr_at``, ``split_peak``, the precision choice). torch.
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..core.atomic import atomic_file
from ..core.errors import UsageError
from ..core.preprocess import LOG_EPS, LOG_MAX, LOG_MIN
from .models import Decoder, Encoder, abrdf_order, direction_features

if TYPE_CHECKING:  # pragma: no cover
    from .neural import NeuralConfig

CHECKPOINT_FORMAT = "nbtf-neural-checkpoint"
CHECKPOINT_VERSION = 1
RELATIVE_L2_EPS = 0.01
# Config fields that may differ between a checkpoint and the run resuming it.
_RESUMABLE_CHANGES = {"max_minutes", "max_steps", "checkpoint", "checkpoint_every_s", "progress",
                      "early_stopping_patience", "threads"}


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
