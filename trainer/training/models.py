"""torch modules of the neural BTF: the decoder (mirrors ``trainer.core.decoder``) and the paper's encoder.

Decoder
    ``Decoder(latent_dim, hidden, activation)`` is the MLP that ``trainer.core.decoder``
    defines once: input ``[latent (k), stereographic(wi) (2), stereographic(wo) (2)]``,
    ``len(hidden)`` hidden layers, the activation after each, 3 outputs (RGB in
    whitened log space). ``to_weights()`` / ``from_weights()`` convert to and from
    ``DecoderWeights`` (torch Linear layout, so no transposes); the tests check that
    this module and ``trainer.core.decoder.evaluate`` agree to 1e-5.

Encoder (Rainer et al. 2019, section 4)
    ``Encoder(n_configs, latent_dim)`` maps a texel's ABRDF to its k latents:
    the ABRDF over the *training* configurations, in the fixed order given by
    ``abrdf_order`` (sorted by theta_l, phi_l, theta_v, phi_v), as a 3-channel
    1D signal of length C -> [conv1d -> max-pool -> batch norm -> ReLU] x N ->
    adaptive max-pool to a fixed length -> fully connected -> k latents.

    Irregular and sparse samplings: the input is always the vector of the C
    training configurations in that sorted order; nothing is resampled onto a
    regular angular grid. For the UBO2014 product sampling, neighbours in the
    sorted vector are neighbouring view azimuths of a ring at one light, so the
    convolutions see angular locality (and the ring jumps). For an irregular
    capture (e.g. 1,500 gonioreflectometer pairs) sorting by the light's theta
    first makes adjacent entries close in theta_l only; the convolution's
    locality prior is then weak and the encoder acts as a generic learned
    projection of the ABRDF vector, still trained end to end. Pooling stages
    are dropped where the vector is too short (a single configuration gives a
    length-1 signal and no pooling), and the adaptive pool makes the FC input
    size independent of C. Consequence: an encoder is tied to the
    configuration set it was trained on; encoding a new texel needs its values
    at exactly those configurations, which is what compression needs (the
    latents are computed once, for the training data), not a general
    any-sampling encoder. The decoder, by contrast, takes any (wi, wo).

Only this module and ``trainer.training.neural`` import torch.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..core.architecture import DEFAULT
from ..core.decoder import ACTIVATIONS, LEAKY_SLOPE, DecoderWeights
from ..core.sampling import angles_from_directions, wrap_phi

DEFAULT_HIDDEN = tuple(DEFAULT.hidden)
DEFAULT_ENCODER_CHANNELS = (16, 32, 64, 64)


def stereographic(d: torch.Tensor) -> torch.Tensor:
    """Unit direction(s) (..., 3) -> (..., 2): ``(x, y) / (1 + max(z, 0))`` after normalizing.

    Same definition as ``trainer.core.decoder.stereographic`` (finite for every input).
    """
    d = torch.nan_to_num(d)
    d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-12)
    z = d[..., 2:3].clamp_min(0.0)
    return d[..., :2] / (1.0 + z)


def direction_features(light_dirs: np.ndarray, view_dirs: np.ndarray) -> torch.Tensor:
    """(C, 4) float32 decoder direction inputs ``[stereo(wi), stereo(wo)]``, computed in float64."""
    wi = torch.as_tensor(np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3))
    wo = torch.as_tensor(np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3))
    return torch.cat([stereographic(wi), stereographic(wo)], dim=1).to(torch.float32).contiguous()


def _activate(x: torch.Tensor, name: str) -> torch.Tensor:
    """In place: ``x`` is a fresh Linear output that its backward does not need (saves a pass)."""
    if name == "relu":
        return torch.relu_(x)
    if name == "leaky_relu":
        return F.leaky_relu(x, LEAKY_SLOPE, inplace=True)
    if name == "tanh":
        return torch.tanh_(x)
    raise ValueError(f"unknown activation {name!r}; known: {', '.join(ACTIVATIONS)}")


def mlp_forward(layers: nn.ModuleList, activation_name: str, h: torch.Tensor) -> torch.Tensor:
    """Both decoders' MLP: the Linear layers, the activation after all but the last (``decoder.mlp_forward``)."""
    last = len(layers) - 1
    for i, layer in enumerate(layers):
        h = layer(h)
        if i < last:
            h = _activate(h, activation_name)
    return h


def layer_arrays(layers: nn.ModuleList) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """float32 copies of the layers' (weights, biases), torch Linear layout."""
    ws = [layer.weight.detach().cpu().numpy().astype(np.float32, copy=True) for layer in layers]
    bs = [layer.bias.detach().cpu().numpy().astype(np.float32, copy=True) for layer in layers]
    return ws, bs


def load_layers(layers: nn.ModuleList, weights, biases) -> None:
    with torch.no_grad():
        for layer, w, b in zip(layers, weights, biases):
            layer.weight.copy_(torch.as_tensor(np.asarray(w, dtype=np.float32)))
            layer.bias.copy_(torch.as_tensor(np.asarray(b, dtype=np.float32)))


class Decoder(nn.Module):
    """MLP ``[latent, stereo(wi), stereo(wo)] -> RGB`` (whitened log space); see ``trainer.core.decoder``."""

    def __init__(self, latent_dim: int = 8, hidden=DEFAULT_HIDDEN, activation: str = "relu"):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"decoder: unknown activation {activation!r}; known: {', '.join(ACTIVATIONS)}")
        hidden = [int(h) for h in hidden]
        if latent_dim < 1 or any(h < 1 for h in hidden):
            raise ValueError(f"decoder: latent_dim and widths must be >= 1, got {latent_dim}, {hidden}")
        self.latent_dim = int(latent_dim)
        self.hidden = hidden
        self.activation = activation
        widths = [self.latent_dim + 4, *hidden, 3]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))

    @property
    def n_parameters(self) -> int:
        return int(sum(p.numel() for p in self.parameters()))

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """``inputs`` (N, k + 4) = [latents, stereo(wi), stereo(wo)] -> (N, 3)."""
        return mlp_forward(self.layers, self.activation, inputs)

    def decode(self, latents: torch.Tensor, wi: torch.Tensor, wo: torch.Tensor) -> torch.Tensor:
        """Latents (N, k), unit directions (N, 3) or (3,) -> (N, 3); like ``trainer.core.decoder.evaluate``."""
        n = latents.shape[0]
        si = stereographic(wi.to(latents.dtype)).expand(n, 2) if wi.dim() == 1 else stereographic(wi.to(latents.dtype))
        so = stereographic(wo.to(latents.dtype)).expand(n, 2) if wo.dim() == 1 else stereographic(wo.to(latents.dtype))
        return self(torch.cat([latents, si, so], dim=1))

    def to_weights(self) -> DecoderWeights:
        return DecoderWeights(self.latent_dim, *layer_arrays(self.layers), self.activation)

    @classmethod
    def from_weights(cls, dec: DecoderWeights) -> Decoder:
        module = cls(dec.latent_dim, dec.hidden_widths, dec.activation)
        load_layers(module.layers, dec.weights, dec.biases)
        return module


def abrdf_order(light_dirs: np.ndarray, view_dirs: np.ndarray) -> np.ndarray:
    """Permutation of configurations sorted by (theta_l, phi_l, theta_v, phi_v) (the encoder's input order).

    Angles are rounded to 1e-6 rad so that directions of one ring compare equal
    in theta despite float noise; azimuths are wrapped to (-pi, pi].
    """
    tl, pl = angles_from_directions(np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3))
    tv, pv = angles_from_directions(np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3))
    keys = [np.round(a, 6) for a in (wrap_phi(pv), tv, wrap_phi(pl), tl)]
    return np.lexsort(keys).astype(np.int64)  # lexsort: the last key is the primary one


class Encoder(nn.Module):
    """Sorted ABRDF (B, C, 3) -> latents (B, k): conv1d + batch norm + max-pool stages, then FC."""

    def __init__(self, n_configs: int, latent_dim: int = 8, channels=DEFAULT_ENCODER_CHANNELS,
                 kernel_size: int = 5, pool: int = 4, pooled_length: int = 4):
        super().__init__()
        if n_configs < 1:
            raise ValueError("encoder: need at least one configuration")
        self.n_configs = int(n_configs)
        self.latent_dim = int(latent_dim)
        stages: list[nn.Module] = []
        in_ch, length = 3, self.n_configs
        for ch in channels:
            # conv -> max-pool -> batch norm -> ReLU: pooling first makes the memory-bound batch norm
            # and ReLU run on a quarter of the samples (max-pool commutes with the monotonic ReLU).
            stages.append(nn.Conv1d(in_ch, int(ch), kernel_size, padding=kernel_size // 2, bias=False))
            if length >= pool * pooled_length:  # no pooling stage on vectors that are already short
                stages.append(nn.MaxPool1d(pool))
                length //= pool
            stages += [nn.BatchNorm1d(int(ch)), nn.ReLU()]
            in_ch = int(ch)
        self.features = nn.Sequential(*stages)
        self.pool = nn.AdaptiveMaxPool1d(pooled_length)
        self.fc = nn.Linear(in_ch * pooled_length, self.latent_dim)

    def forward(self, abrdf: torch.Tensor) -> torch.Tensor:
        """``abrdf`` (B, C, 3) in ``abrdf_order`` -> (B, k)."""
        x = self.features(abrdf.transpose(1, 2))
        return self.fc(self.pool(x).flatten(1))
