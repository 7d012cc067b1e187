"""The neural BTF decoder, defined once: its numpy reference evaluation.

    decoder(latent, wi, wo) = MLP([latent, stereo(wi), stereo(wo)]) -> RGB (whitened log space)

The torch module (``trainer.training.models``) and the generated OSL (``osl.generator``)
implement exactly this and are tested against it.

Directions are unit vectors in the texel's tangent frame (z = normal).
``stereographic`` maps the upper hemisphere onto the unit disc by
``(x, y) / (1 + z)``; z is clamped to >= 0 first so a direction below the
horizon still maps to a finite point (on the circle). Reflectance below the
horizon is made zero by ``horizon_mask``, not by the network.
"""

from __future__ import annotations

import dataclasses

import numpy as np

ACTIVATIONS = ("relu", "leaky_relu", "tanh")
LEAKY_SLOPE = 0.01


def normalize(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    return d / np.maximum(n, 1e-12)


def stereographic(d: np.ndarray) -> np.ndarray:
    """Unit direction(s) (..., 3) -> (..., 2) on the closed unit disc; finite for every input."""
    d = normalize(np.nan_to_num(np.asarray(d, dtype=np.float64)))
    z = np.maximum(d[..., 2:3], 0.0)
    return d[..., :2] / (1.0 + z)


def horizon_mask(wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """1 where both directions are strictly above the horizon, else 0 (shape (...,))."""
    wi = np.asarray(wi, dtype=np.float64)
    wo = np.asarray(wo, dtype=np.float64)
    return ((wi[..., 2] > 0.0) & (wo[..., 2] > 0.0)).astype(np.float64)


FADE_COS_MIN = 1e-3   # a sampling that reaches the horizon fades only within this cosine of it


def fade_limits(sampling) -> tuple[float, float]:
    """(light, view) cosines of the most grazing sampled directions: the exact key-light modes fade the
    response to 0 at the horizon beyond them (:func:`horizon_fade`), where the decoder has seen no data."""
    lo = float(np.min(np.asarray(sampling.light_dirs)[:, 2]))
    vo = float(np.min(np.asarray(sampling.view_dirs)[:, 2]))
    return (min(max(lo, FADE_COS_MIN), 1.0), min(max(vo, FADE_COS_MIN), 1.0))


def smooth_fade(cos_theta: np.ndarray, cos_limit: float) -> np.ndarray:
    """1 at and above ``cos_limit``, smoothstep down to 0 at the horizon (and 0 below it)."""
    t = np.clip(np.asarray(cos_theta, dtype=np.float64) / float(cos_limit), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def horizon_fade(wi: np.ndarray, wo: np.ndarray, limits: tuple[float, float]) -> np.ndarray:
    """The exact key-light modes' fade (...,): ``smooth_fade`` of the light's and of the view's cosine."""
    wi = np.asarray(wi, dtype=np.float64)
    wo = np.asarray(wo, dtype=np.float64)
    return smooth_fade(wi[..., 2], limits[0]) * smooth_fade(wo[..., 2], limits[1])


def activation(x: np.ndarray, name: str) -> np.ndarray:
    if name == "relu":
        return np.maximum(x, 0.0)
    if name == "leaky_relu":
        return np.where(x > 0.0, x, LEAKY_SLOPE * x)
    if name == "tanh":
        return np.tanh(x)
    raise ValueError(f"unknown activation {name!r}; known: {', '.join(ACTIVATIONS)}")


def check_layers(weights, biases, n_in: int, n_out: int, what: str) -> None:
    """Shapes and finiteness of an MLP's layers (torch Linear layout); ValueError naming ``what``."""
    if len(weights) != len(biases) or not weights:
        raise ValueError(f"{what}: need as many bias vectors as weight matrices, at least one")
    expected_in = n_in
    for i, (w, b) in enumerate(zip(weights, biases)):
        if w.ndim != 2 or b.ndim != 1 or w.shape[0] != b.shape[0]:
            raise ValueError(f"{what} layer {i}: weight {w.shape} and bias {b.shape} disagree")
        if w.shape[1] != expected_in:
            raise ValueError(f"{what} layer {i}: expects {w.shape[1]} inputs, previous layer gives {expected_in}")
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
            raise ValueError(f"{what} layer {i}: non-finite weights")
        expected_in = w.shape[0]
    if expected_in != n_out:
        raise ValueError(f"{what}: last layer gives {expected_in} outputs, expected {n_out}")


def layers_to_arrays(weights, biases) -> dict[str, np.ndarray]:
    out = {}
    for i, (w, b) in enumerate(zip(weights, biases)):
        out[f"W{i}"] = np.asarray(w, dtype=np.float32)
        out[f"b{i}"] = np.asarray(b, dtype=np.float32)
    return out


def layers_from_arrays(arrays, what: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
    n = sum(1 for k in arrays if k.startswith("W"))
    try:
        ws = [np.asarray(arrays[f"W{i}"], dtype=np.float32) for i in range(n)]
        bs = [np.asarray(arrays[f"b{i}"], dtype=np.float32) for i in range(n)]
    except KeyError as exc:
        raise ValueError(f"{what}: missing array {exc}") from None
    return ws, bs


class MLPLayers:
    """What both decoders' weight classes share: ``weights`` and ``biases`` in torch Linear layout."""

    weights: list[np.ndarray]
    biases: list[np.ndarray]

    def __post_init__(self) -> None:
        self.validate()

    def layer_io(self) -> tuple[int, int, str]:
        """(the first layer's input width, the last layer's output width, the name errors give)."""
        raise NotImplementedError

    def validate(self) -> None:
        n_in, n_out, what = self.layer_io()
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"{what}: unknown activation {self.activation!r}")
        check_layers(self.weights, self.biases, n_in, n_out, what)

    @property
    def hidden_widths(self) -> list[int]:
        return [w.shape[0] for w in self.weights[:-1]]

    @property
    def n_parameters(self) -> int:
        return int(sum(w.size + b.size for w, b in zip(self.weights, self.biases)))

    def to_arrays(self) -> dict[str, np.ndarray]:
        return layers_to_arrays(self.weights, self.biases)


@dataclasses.dataclass
class DecoderWeights(MLPLayers):
    """Weights of the decoder MLP.

    ``weights[i]`` has shape (out_i, in_i) (torch's Linear layout), ``biases[i]``
    shape (out_i,). The first layer's input is ``latent_dim + 4``; the last
    layer's output is 3. ``activation`` applies after every layer but the last.
    """

    latent_dim: int
    weights: list[np.ndarray]
    biases: list[np.ndarray]
    activation: str = "relu"

    def layer_io(self) -> tuple[int, int, str]:
        return self.latent_dim + 4, 3, "decoder"

    def architecture(self) -> dict:
        return {"latent_dim": self.latent_dim, "hidden": self.hidden_widths, "activation": self.activation,
                "inputs": "latent + stereographic(wi) + stereographic(wo)", "outputs": 3}

    @classmethod
    def from_arrays(cls, arrays, latent_dim: int, activation_name: str) -> DecoderWeights:
        ws, bs = layers_from_arrays(arrays, "decoder")
        return cls(latent_dim, ws, bs, activation_name)


def decoder_inputs(latents: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """Concatenate latents (N, k) with stereographic(wi), stereographic(wo): (N, k + 4)."""
    latents = np.asarray(latents, dtype=np.float64)
    n = latents.shape[0]
    si = np.broadcast_to(stereographic(wi), (n, 2))
    so = np.broadcast_to(stereographic(wo), (n, 2))
    return np.concatenate([latents, si, so], axis=1)


def mlp_forward(weights, biases, activation_name: str, h: np.ndarray) -> np.ndarray:
    """The MLP both decoders share: Linear layers (torch layout), the activation after all but the last."""
    h = np.asarray(h, dtype=np.float64)
    last = len(weights) - 1
    for i, (w, b) in enumerate(zip(weights, biases)):
        h = h @ np.asarray(w, dtype=np.float64).T + np.asarray(b, dtype=np.float64)
        if i < last:
            h = activation(h, activation_name)
    return h


def evaluate(dec: DecoderWeights, latents: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """Raw decoder output (N, 3) in whitened log space, float64."""
    return mlp_forward(dec.weights, dec.biases, dec.activation, decoder_inputs(latents, wi, wo))
