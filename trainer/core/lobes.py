"""The lobe decoder of closure mode, defined once: its numpy reference evaluation.

Closure mode renders the BTF as closures that Cycles itself evaluates for every
light sample, world sample and bounce. Per texel x the latents z(x) and the view
direction wo (tangent frame) go through a small MLP, the *lobe decoder*

    raw = MLP([z, stereographic(wo)])                       (evaluated once per shading point)

whose outputs a fixed *head* (:func:`lobe_params`) turns into the weights and
parameters of a fixed set of closures (:class:`LobeLayout`):

* ``ramps`` diffuse_ramp lobes. Ramp 0 has its axis on the shading normal; ramps
  1.. have learned axes tilted up to ``TILT_MAX_DEG`` from it. A ramp's 8 RGB
  knots are a piecewise-linear function of cos(axis, wi), so the sum is a
  ridge-function expansion of f_cos over wi: ramp 0 alone holds Lambert (knots
  a * i / 7) and any dependence on the light's elevation (masking, cast
  shadows); tilted axes add azimuthal structure (a weave's parallax shadows).
* ``specular``: one GGX microfacet lobe (``microfacet("ggx", ...)``, no
  Fresnel), anisotropic along the UV tangent, with a tilted normal
  (mesostructure) and an RGB tint.

Cycles evaluates each closure for a light direction wi exactly as
``trainer.core.closures`` (its numpy twin) does, so the model's reflectance is

    f_cos(x, wi, wo) = sum_r diffuse_ramp(a_r, knots_r, wi, wo) + tint * ggx(m, t, ax, ay, wi, wo)

(cosine included, as Cycles' eval returns it). The torch module
(``trainer.training.lobes_torch``) and the generated OSL (``osl.closure_shader``)
implement exactly this and are tested against it.

Head (all finite for every finite or non-finite raw value; raw is clamped to
+-RAW_CLAMP first):

* colours (ramp knots, GGX tint) = ``exp(clip(mean, LOG_MIN, LOG_MAX)) * softplus(raw)``,
  ``mean`` the texel's whitening mean (log units, per channel): the network
  works relative to the texel's typical reflectance, and a colour is >= 0;
  ramp knot i is further scaled by ``i / 7`` (:data:`KNOT_FALLOFF`), so every
  ramp is 0 at its axis' horizon and equal raw knots are a Lambertian: BTF
  captures rarely sample the light beyond 75 degrees (UBO2014), and without the
  falloff the knots there were unconstrained and grazing light glowed (a sphere
  under a sun 1.4 to 8 x too bright past 85 degrees, measured);
* roughness ``alpha = ALPHA_MIN + (ALPHA_MAX - ALPHA_MIN) * sigmoid(raw)``;
* tilts: a raw pair r becomes the stereographic offset
  ``s = TILT_S_MAX * tanh(|r|) * r / |r|`` (|r| guarded by TILT_EPS), so the
  axis ``inverse_stereographic(s)`` is tilted at most TILT_MAX_DEG.

Why this set (measured, ``benchmarks/bench_lobes.py``, see docs/rendering.md):
the ramps are the only closures whose response to the light direction a shader
can shape freely, and a BTF's light dependence is mostly shadowing and masking,
which Lambert and GGX cannot express.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .decoder import MLPLayers, layers_from_arrays, mlp_forward, stereographic

RAMP_KNOTS = 8
RAW_CLAMP = 30.0
ALPHA_MIN = 0.03
ALPHA_MAX = 1.0
TILT_MAX_DEG = 60.0
TILT_S_MAX = math.tan(math.radians(TILT_MAX_DEG) / 2.0)   # stereographic radius of the largest tilt
COLOR_LOG_MIN = math.log(1e-3)     # = preprocess.LOG_MIN: the colour scale of a black texel
COLOR_LOG_MAX = math.log(1e6)      # = preprocess.LOG_MAX
MAX_RAMPS = 8
KNOT_FALLOFF = np.arange(RAMP_KNOTS) / (RAMP_KNOTS - 1.0)   # knot i of a ramp is scaled by i / 7
TILT_EPS = 1e-12


@dataclasses.dataclass(frozen=True)
class LobeLayout:
    """Which closures the lobe decoder feeds, and where their parameters sit in its raw output."""

    ramps: int = 1
    specular: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.ramps, int) and 0 <= self.ramps <= MAX_RAMPS):
            raise ValueError(f"lobe layout: ramps must be an integer 0..{MAX_RAMPS}, got {self.ramps!r}")
        if self.ramps == 0 and not self.specular:
            raise ValueError("lobe layout: needs at least one lobe")

    def slices(self) -> dict[str, slice]:
        """Name -> slice of the raw output: ``ramp{r}_knots`` (24), ``ramp{r}_tilt`` (2, r >= 1),
        ``ggx_tint`` (3), ``ggx_alpha`` (2), ``ggx_tilt`` (2)."""
        out, i = {}, 0
        for r in range(self.ramps):
            if r > 0:
                out[f"ramp{r}_tilt"] = slice(i, i + 2)
                i += 2
            out[f"ramp{r}_knots"] = slice(i, i + 3 * RAMP_KNOTS)
            i += 3 * RAMP_KNOTS
        if self.specular:
            for name, n in (("ggx_tint", 3), ("ggx_alpha", 2), ("ggx_tilt", 2)):
                out[name] = slice(i, i + n)
                i += n
        return out

    @property
    def n_outputs(self) -> int:
        return max(s.stop for s in self.slices().values())

    def to_json(self) -> dict:
        return {"ramps": self.ramps, "specular": self.specular}

    @classmethod
    def from_json(cls, doc) -> LobeLayout:
        if not isinstance(doc, dict):
            raise ValueError("lobe layout: expected an object")
        ramps, spec = doc.get("ramps"), doc.get("specular")
        if isinstance(ramps, bool) or not isinstance(ramps, int) or not isinstance(spec, bool):
            raise ValueError(f"lobe layout: 'ramps' must be an integer and 'specular' a boolean, got {doc!r}")
        return cls(ramps, spec)


@dataclasses.dataclass
class LobeDecoderWeights(MLPLayers):
    """Weights of the lobe decoder MLP (torch Linear layout: ``weights[i]`` (out, in)).

    Input ``latent_dim + 2`` (latents, stereographic(wo)); output ``layout.n_outputs``.
    """

    latent_dim: int
    layout: LobeLayout
    weights: list[np.ndarray]
    biases: list[np.ndarray]
    activation: str = "relu"

    def layer_io(self) -> tuple[int, int, str]:
        return self.latent_dim + 2, self.layout.n_outputs, "lobe decoder"

    def architecture(self) -> dict:
        return {"latent_dim": self.latent_dim, "hidden": self.hidden_widths, "activation": self.activation,
                "inputs": "latent + stereographic(wo)", "layout": self.layout.to_json(),
                "outputs": self.layout.n_outputs}

    @classmethod
    def from_arrays(cls, arrays, latent_dim: int, layout: LobeLayout, activation_name: str) -> LobeDecoderWeights:
        ws, bs = layers_from_arrays(arrays, "lobe decoder")
        return cls(latent_dim, layout, ws, bs, activation_name)


# -- the head -----------------------------------------------------------------------------------------
def softplus(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return np.maximum(x, 0.0) + np.log1p(np.exp(-np.abs(x)))


def sigmoid(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def inverse_stereographic(s: np.ndarray) -> np.ndarray:
    """(..., 2) points of the disc -> unit directions (..., 3) of the upper hemisphere."""
    s = np.asarray(s, dtype=np.float64)
    r2 = np.sum(s * s, axis=-1, keepdims=True)
    return np.concatenate([2.0 * s, 1.0 - r2], axis=-1) / (1.0 + r2)


def tilt(r: np.ndarray) -> np.ndarray:
    """Raw pairs (..., 2) -> unit axes (..., 3) tilted at most TILT_MAX_DEG from the normal."""
    r = np.asarray(r, dtype=np.float64)
    rho = np.sqrt(np.sum(r * r, axis=-1, keepdims=True) + TILT_EPS)
    return inverse_stereographic(TILT_S_MAX * r * (np.tanh(rho) / rho))


def tangent_for(normal: np.ndarray) -> np.ndarray:
    """The tangent frame's x axis made orthogonal to a (tilted) lobe normal: the GGX anisotropy axis."""
    n = np.asarray(normal, dtype=np.float64)
    x = np.zeros_like(n)
    x[..., 0] = 1.0
    t = x - n * n[..., 0:1]
    return t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)


def evaluate_raw(dec: LobeDecoderWeights, latents: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """Raw decoder outputs (N, n_outputs), float64. ``wo`` (N, 3) or (3,) in the tangent frame."""
    latents = np.asarray(latents, dtype=np.float64)
    so = np.broadcast_to(stereographic(wo), (latents.shape[0], 2))
    return mlp_forward(dec.weights, dec.biases, dec.activation, np.concatenate([latents, so], axis=1))


def lobe_params(layout: LobeLayout, raw: np.ndarray, mean: np.ndarray) -> dict[str, np.ndarray]:
    """Raw outputs (N, P) and the texels' whitening means (N, 3) -> closure parameters (tangent frame).

    ``ramp_axes`` (N, R, 3), ``ramp_colors`` (N, R, 8, 3); with a specular lobe ``ggx_normal`` (N, 3),
    ``ggx_tangent`` (N, 3), ``ggx_alpha`` (N, 2) (along the tangent, along the bitangent), ``ggx_tint`` (N, 3).
    """
    raw = np.clip(np.nan_to_num(np.asarray(raw, dtype=np.float64), nan=0.0), -RAW_CLAMP, RAW_CLAMP)
    scale = np.exp(np.clip(np.nan_to_num(np.asarray(mean, dtype=np.float64), nan=COLOR_LOG_MIN),
                           COLOR_LOG_MIN, COLOR_LOG_MAX))                      # (N, 3)
    sl = layout.slices()
    n = raw.shape[0]
    out: dict[str, np.ndarray] = {}
    if layout.ramps:
        axes, colors = [], []
        for r in range(layout.ramps):
            if r == 0:
                axes.append(np.broadcast_to(np.array([0.0, 0.0, 1.0]), (n, 3)))
            else:
                axes.append(tilt(raw[:, sl[f"ramp{r}_tilt"]]))
            knots = softplus(raw[:, sl[f"ramp{r}_knots"]]).reshape(n, RAMP_KNOTS, 3) * KNOT_FALLOFF[:, None]
            colors.append(knots * scale[:, None, :])
        out["ramp_axes"] = np.stack(axes, axis=1)
        out["ramp_colors"] = np.stack(colors, axis=1)
    if layout.specular:
        m = tilt(raw[:, sl["ggx_tilt"]])
        out["ggx_normal"] = m
        out["ggx_tangent"] = tangent_for(m)
        out["ggx_alpha"] = ALPHA_MIN + (ALPHA_MAX - ALPHA_MIN) * sigmoid(raw[:, sl["ggx_alpha"]])
        out["ggx_tint"] = softplus(raw[:, sl["ggx_tint"]]) * scale
    return out


def reflectance(params: dict[str, np.ndarray], wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """f_cos (N, 3) of the closures ``params`` (from :func:`lobe_params`) for light ``wi``, view ``wo``.

    Directions (N, 3) or (3,) in the tangent frame; the geometric normal is the frame's z. Zero where the
    light or the view is below the horizon (the BTF's convention; Cycles gives 0 for a light below Ng).
    """
    from . import closures  # noqa: PLC0415  (the asset reader needs none of this)

    wi = np.asarray(wi, dtype=np.float64)
    wo = np.asarray(wo, dtype=np.float64)
    some = params.get("ramp_axes", params.get("ggx_normal"))
    n = some.shape[0]
    wi = np.broadcast_to(wi, (n, 3))
    wo = np.broadcast_to(wo, (n, 3))
    ng = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (n, 3))
    f = np.zeros((n, 3))
    if "ramp_axes" in params:
        for r in range(params["ramp_axes"].shape[1]):
            f += closures.diffuse_ramp(params["ramp_axes"][:, r], params["ramp_colors"][:, r], wi, wo, ng)
    if "ggx_normal" in params:
        a = params["ggx_alpha"]
        g = closures.microfacet_ggx(params["ggx_normal"], params["ggx_tangent"], a[:, 0], a[:, 1], wi, wo, ng)
        f += params["ggx_tint"] * np.asarray(g)[:, None]
    above = (wi[:, 2] > 0.0) & (wo[:, 2] > 0.0)
    return np.where(above[:, None], np.nan_to_num(f, nan=0.0, posinf=0.0), 0.0)


def evaluate(dec: LobeDecoderWeights, latents: np.ndarray, mean: np.ndarray, wi: np.ndarray,
             wo: np.ndarray, view_fade: float = 0.0) -> np.ndarray:
    """The model's f_cos (N, 3) in linear RGB: decoder, head, closures.

    ``view_fade`` > 0: times ``trainer.core.decoder.smooth_fade(wo_z, view_fade)``, the fade to 0 at the view
    horizon beyond the sampled range that the closure material applies (1 inside it)."""
    raw = evaluate_raw(dec, latents, wo)
    return apply_view_fade(reflectance(lobe_params(dec.layout, raw, mean), wi, wo), wo, view_fade)


def apply_view_fade(f: np.ndarray, wo: np.ndarray, view_fade: float) -> np.ndarray:
    """``f`` (N, 3) times the view fade (see :func:`evaluate`); unchanged for ``view_fade`` <= 0."""
    if not view_fade > 0.0:
        return f
    from .decoder import smooth_fade  # noqa: PLC0415

    wo_z = np.broadcast_to(np.asarray(wo, np.float64).reshape(-1, 3)[:, 2], (f.shape[0],))
    return f * smooth_fade(wo_z, view_fade)[:, None]
