"""The closure node group's tables: closure mode's lobe parameters, factorized over the view (numpy only).

GPU Cycles (without OSL) and EEVEE cannot run the lobe decoder, but they can
read images and do node math. So, per texel x, the parameters of the SVM
closures that stand in for closure mode's lobes are written as functions of
the view direction wo (tangent frame) and factorized:

    p(x, wo) ~= m(x) + sum_k c_k(x) B_k(wo)                  (k = 0 .. rank-1)

``m`` (one value per channel) and ``c_k`` are per-texel maps; the ``B_k`` are
small tables over the stereographic view disc (``views`` x ``views`` grid,
``trainer.core.asset.pca_grid_directions``: points outside the unit disc sit on the
horizon), read with bilinear filtering. The node group
(``blender_addon.closure_nodes``) assembles the channels and feeds Cycles'
own SVM closures; :func:`reflectance` is its numpy twin.

Channels (``TableLayout``), in the closures' own units, so the nodes only add,
multiply and clamp:

* ``ramp{r}_color`` (3): a Diffuse BSDF's colour per diffuse_ramp lobe r. A
  ramp's knots c_i (piecewise linear in mu = cos(axis, wi), f_cos = ramp(mu) / pi)
  become the colour C of the Lambertian ``C mu / pi`` closest in least squares
  over mu in [0, 1]: ``C = 3 int ramp(mu) mu dmu = sum_i RAMP_TO_DIFFUSE[i] c_i``.
  Exact for a Lambertian ramp (knots a i / 7); a ramp that is not linear in mu
  (shadowing, masking) loses its shape but keeps this weighted level
  (measured, docs/rendering.md "Closure node group").
* ``ramp{r}_slope`` (2, r >= 1): the ramp axis a as the Diffuse normal's slope
  ``(a_x / a_z, a_y / a_z)`` (normal = normalize(n + s_x t + s_y b)).
* ``ggx_color`` (3), ``ggx_roughness`` (1), ``ggx_anisotropy`` (1), ``ggx_slope`` (2):
  the GGX lobe as a Glossy BSDF (distribution GGX: no Fresnel, like closure mode's
  ``microfacet("ggx")``). Cycles 5.0's SVM maps (roughness, anisotropy) to
  alpha = roughness^2, ``a >= 0: (alpha (1 - a), alpha / (1 - a))``,
  ``a < 0: (alpha / (1 + a), alpha (1 + a))`` (kernel/svm/closure.h), which
  :func:`glossy_inputs` inverts exactly.

Channels are packed in RGBA quads (colours on RGB, so one image read gives a
vector); the factorization is a truncated SVD of the per-texel residuals
``p - m`` with every channel divided by its spread over the whole asset, so no
channel's unit dominates.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .lobes import RAMP_KNOTS, LobeDecoderWeights, LobeLayout, evaluate_raw, lobe_params

DEFAULT_VIEWS = 9     # odd: the grid holds the normal direction
DEFAULT_RANK = 4
MAX_VIEWS = 33
MAX_RANK = 16
ANISO_MAX = 0.99      # Cycles clamps the Glossy BSDF's anisotropy to +-0.99
ANISO_ISO = 1e-4      # ... and treats |a| <= 1e-4 as isotropic
TABLE_CHUNK = 4096    # texels per decoder evaluation (memory: chunk x views^2 x outputs)


def _ramp_to_diffuse() -> np.ndarray:
    """(8,) weights: the least-squares Lambertian colour of a piecewise-linear ramp with unit knot i."""
    mu = (np.arange(70000) + 0.5) / 70000.0          # midpoint rule on [0, 1]
    knots_mu = np.arange(RAMP_KNOTS) / (RAMP_KNOTS - 1.0)
    return np.array([3.0 * np.mean(np.interp(mu, knots_mu, np.eye(RAMP_KNOTS)[i]) * mu) for i in range(RAMP_KNOTS)])


RAMP_TO_DIFFUSE = _ramp_to_diffuse()


@dataclasses.dataclass(frozen=True)
class TableLayout:
    """Channel names and widths, their place in the flat channel vector and in the RGBA quads."""

    ramps: int
    specular: bool

    @classmethod
    def for_lobes(cls, layout: LobeLayout) -> TableLayout:
        return cls(layout.ramps, layout.specular)

    def channels(self) -> list[tuple[str, int]]:
        """(name, width) in packing order: each colour starts a quad, scalars fill its alpha."""
        colors, scalars = [], []
        for r in range(self.ramps):
            colors.append(f"ramp{r}_color")
            if r > 0:
                scalars += [f"ramp{r}_slope_x", f"ramp{r}_slope_y"]
        if self.specular:
            colors.append("ggx_color")
            scalars += ["ggx_roughness", "ggx_anisotropy", "ggx_slope_x", "ggx_slope_y"]
        out = []
        for c in colors:
            out.append((c, 3))
            if scalars:
                out.append((scalars.pop(0), 1))
            else:
                out.append(("unused", 1))
        out += [(s, 1) for s in scalars]
        while sum(w for _, w in out) % 4:
            out.append(("unused", 1))
        return out

    def offsets(self) -> dict[str, int]:
        """name -> first index in the flat channel vector (quad = index // 4, lane = index % 4)."""
        out, i = {}, 0
        for name, w in self.channels():
            if name != "unused":
                out[name] = i
            i += w
        return out

    @property
    def n_channels(self) -> int:
        return sum(w for _, w in self.channels())

    @property
    def n_quads(self) -> int:
        return self.n_channels // 4

    def to_json(self) -> dict:
        return {"ramps": self.ramps, "specular": self.specular,
                "channels": [name for name, w in self.channels() for _ in range(w)]}


@dataclasses.dataclass
class ClosureTables:
    """The factorized SVM closure parameters of one asset (see the module docstring).

    ``mean`` (H, W, C) float32 and ``coeffs`` (H, W, K) float32 per texel; ``basis`` (K, V, V, C) float32 on
    the view grid (index [k, iy, ix, c], stereographic x fastest); ``layout`` names the C channels.
    """

    layout: TableLayout
    mean: np.ndarray
    coeffs: np.ndarray
    basis: np.ndarray

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        c = self.layout.n_channels
        m, co, b = (np.asarray(a) for a in (self.mean, self.coeffs, self.basis))
        if m.ndim != 3 or m.shape[2] != c:
            raise ValueError(f"closure tables: mean has shape {m.shape}, expected (H, W, {c})")
        if co.ndim != 3 or co.shape[:2] != m.shape[:2] or not 1 <= co.shape[2] <= MAX_RANK:
            raise ValueError(f"closure tables: coeffs has shape {co.shape}, expected {m.shape[:2]} x rank "
                             f"1..{MAX_RANK}")
        k = co.shape[2]
        if b.ndim != 4 or b.shape[0] != k or b.shape[1] != b.shape[2] or b.shape[3] != c \
                or not 2 <= b.shape[1] <= MAX_VIEWS:
            raise ValueError(f"closure tables: basis has shape {b.shape}, expected ({k}, V, V, {c}), "
                             f"V in 2..{MAX_VIEWS}")
        for name, a in (("mean", m), ("coeffs", co), ("basis", b)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"closure tables: {name} holds NaN or Inf")

    @property
    def rank(self) -> int:
        return int(self.coeffs.shape[2])

    @property
    def views(self) -> int:
        return int(self.basis.shape[1])

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"mean": np.asarray(self.mean, np.float32), "coeffs": np.asarray(self.coeffs, np.float32),
                "basis": np.asarray(self.basis, np.float32)}

    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.to_arrays().values())


# -- lobe parameters -> SVM closure inputs ------------------------------------------------------------
def glossy_inputs(alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) GGX alphas (along t, along b) -> the Glossy BSDF's (Roughness, Anisotropy) in Cycles 5.0."""
    ax, ay = np.asarray(alpha[..., 0], np.float64), np.asarray(alpha[..., 1], np.float64)
    roughness = (ax * ay) ** 0.25
    aniso = np.where(ay >= ax, 1.0 - np.sqrt(ax / ay), np.sqrt(ay / ax) - 1.0)
    return roughness, aniso


def glossy_alphas(roughness: np.ndarray, aniso: np.ndarray) -> np.ndarray:
    """Cycles 5.0's SVM Glossy BSDF: (Roughness, Anisotropy) -> (N, 2) alphas (kernel/svm/closure.h)."""
    r = np.clip(np.asarray(roughness, np.float64), 0.0, 1.0) ** 2
    a = np.clip(np.asarray(aniso, np.float64), -ANISO_MAX, ANISO_MAX)
    iso = np.abs(a) <= ANISO_ISO
    ax = np.where(a < 0.0, r / (1.0 + a), r * (1.0 - a))
    ay = np.where(a < 0.0, r * (1.0 + a), r / (1.0 - a))
    return np.stack([np.where(iso, r, ax), np.where(iso, r, ay)], axis=-1)


def svm_channels(layout: LobeLayout, params: dict[str, np.ndarray]) -> np.ndarray:
    """Closure parameters of :func:`trainer.core.lobes.lobe_params` (N rows) -> (N, C) flat SVM channels."""
    tl = TableLayout.for_lobes(layout)
    off = tl.offsets()
    some = params.get("ramp_colors", params.get("ggx_tint"))
    out = np.zeros((some.shape[0], tl.n_channels))
    for r in range(layout.ramps):
        o = off[f"ramp{r}_color"]
        out[:, o:o + 3] = np.einsum("nkc,k->nc", params["ramp_colors"][:, r], RAMP_TO_DIFFUSE)
        if r > 0:
            a = params["ramp_axes"][:, r]
            out[:, off[f"ramp{r}_slope_x"]] = a[:, 0] / a[:, 2]
            out[:, off[f"ramp{r}_slope_y"]] = a[:, 1] / a[:, 2]
    if layout.specular:
        o = off["ggx_color"]
        out[:, o:o + 3] = params["ggx_tint"]
        rough, aniso = glossy_inputs(params["ggx_alpha"])
        out[:, off["ggx_roughness"]] = rough
        out[:, off["ggx_anisotropy"]] = aniso
        m = params["ggx_normal"]
        out[:, off["ggx_slope_x"]] = m[:, 0] / m[:, 2]
        out[:, off["ggx_slope_y"]] = m[:, 1] / m[:, 2]
    return out


def view_grid(views: int) -> np.ndarray:
    """(V * V, 3) unit view directions of the table grid, index ``iy * V + ix``."""
    from .asset import pca_grid_directions  # noqa: PLC0415 (asset imports this module)

    return pca_grid_directions(views)


def sample_channels(dec: LobeDecoderWeights, latents: np.ndarray, mean: np.ndarray, views: int,
                    chunk: int = TABLE_CHUNK) -> np.ndarray:
    """(N, V*V, C) SVM channels of N texels (latents (N, k), whitening means (N, 3)) at the grid views."""
    latents = np.asarray(latents, np.float64)
    mean = np.asarray(mean, np.float64)
    dirs = view_grid(views)
    g = dirs.shape[0]
    n = latents.shape[0]
    out = np.empty((n, g, TableLayout.for_lobes(dec.layout).n_channels), np.float64)
    for s in range(0, n, chunk):
        lat, mu = latents[s:s + chunk], mean[s:s + chunk]
        m = lat.shape[0]
        lat_r = np.repeat(lat, g, axis=0)
        wo = np.tile(dirs, (m, 1))
        raw = evaluate_raw(dec, lat_r, wo)
        params = lobe_params(dec.layout, raw, np.repeat(mu, g, axis=0))
        out[s:s + m] = svm_channels(dec.layout, params).reshape(m, g, -1)
    return out


def factorize(samples: np.ndarray, rank: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, G, C) samples -> mean (N, C), coeffs (N, K), basis (K, G, C): a truncated SVD of the residual,
    every channel scaled by its spread first (so the rank goes where the rendering error is)."""
    n, g, c = samples.shape
    mean = samples.mean(axis=1)
    resid = samples - mean[:, None, :]
    spread = np.sqrt(np.mean(resid ** 2, axis=(0, 1)))
    spread = np.where(spread > 1e-12, spread, 1.0)
    mat = (resid / spread).reshape(n, g * c)
    gram = mat.T @ mat
    vals, vecs = np.linalg.eigh(gram)
    k = min(int(rank), g * c)
    top = vecs[:, np.argsort(vals)[::-1][:k]]                       # (G*C, K), orthonormal
    coeffs = mat @ top
    basis = top.T.reshape(k, g, c) * spread
    if k < rank:   # fewer degrees of freedom than asked: zero components keep the requested shape
        coeffs = np.concatenate([coeffs, np.zeros((n, rank - k))], axis=1)
        basis = np.concatenate([basis, np.zeros((rank - k, g, c))], axis=0)
    return mean, coeffs, basis


def compute_tables(dec: LobeDecoderWeights, latents: np.ndarray, whitening_mean: np.ndarray,
                   views: int = DEFAULT_VIEWS, rank: int = DEFAULT_RANK) -> ClosureTables:
    """The tables of an asset's lobe decoder: latents (H, W, k), whitening mean (H, W, 3)."""
    if not 2 <= int(views) <= MAX_VIEWS:
        raise ValueError(f"closure tables: views must be 2..{MAX_VIEWS}, got {views}")
    if not 1 <= int(rank) <= MAX_RANK:
        raise ValueError(f"closure tables: rank must be 1..{MAX_RANK}, got {rank}")
    h, w, k = latents.shape
    samples = sample_channels(dec, latents.reshape(-1, k), whitening_mean.reshape(-1, 3), int(views))
    mean, coeffs, basis = factorize(samples, int(rank))
    c = samples.shape[2]
    return ClosureTables(TableLayout.for_lobes(dec.layout), mean.reshape(h, w, c).astype(np.float32),
                         coeffs.reshape(h, w, -1).astype(np.float32),
                         basis.reshape(-1, views, views, c).astype(np.float32))


# -- the node group's numpy twin ----------------------------------------------------------------------
def grid_coords(wo: np.ndarray, views: int) -> np.ndarray:
    """(..., 2) continuous grid index (x, y) in [0, V-1] of tangent-space views, as the node group computes it."""
    wo = np.asarray(wo, np.float64)
    s = wo[..., :2] / (1.0 + np.maximum(wo[..., 2:3], 0.0))
    return np.clip((s + 1.0) * (views - 1) / 2.0, 0.0, views - 1.0)


def lookup(tables: ClosureTables, wo: np.ndarray, texels: np.ndarray | None = None) -> np.ndarray:
    """(N, C) channels the node group assembles: per texel (flat index, default all) at view wo (N, 3) or (3,).

    Bilinear in the grid index, as the node group's Linear image reads (see ``closure_nodes``)."""
    h, w, c = tables.mean.shape
    idx = np.arange(h * w) if texels is None else np.asarray(texels)
    n = idx.shape[0]
    wo = np.broadcast_to(np.asarray(wo, np.float64), (n, 3))
    v = tables.views
    gc = grid_coords(wo, v)
    x0 = np.minimum(np.floor(gc).astype(np.int64), v - 1)
    f = gc - x0
    x1 = np.minimum(x0 + 1, v - 1)
    b = np.asarray(tables.basis, np.float64)                                  # (K, V, V, C)
    interp = (b[:, x0[:, 1], x0[:, 0]] * ((1 - f[:, 0]) * (1 - f[:, 1]))[None, :, None]
              + b[:, x0[:, 1], x1[:, 0]] * (f[:, 0] * (1 - f[:, 1]))[None, :, None]
              + b[:, x1[:, 1], x0[:, 0]] * ((1 - f[:, 0]) * f[:, 1])[None, :, None]
              + b[:, x1[:, 1], x1[:, 0]] * (f[:, 0] * f[:, 1])[None, :, None])    # (K, N, C)
    mean = np.asarray(tables.mean, np.float64).reshape(-1, c)[idx]
    co = np.asarray(tables.coeffs, np.float64).reshape(-1, tables.rank)[idx]
    return mean + np.einsum("nk,knc->nc", co, interp)


def closure_inputs(layout: TableLayout, ch: np.ndarray) -> dict[str, np.ndarray]:
    """Flat channels (N, C) -> the SVM closures' inputs as the nodes clamp them (tangent frame).

    ``diffuse_colors`` (N, R, 3) >= 0, ``diffuse_normals`` (N, R, 3); ``ggx_color`` (N, 3) >= 0,
    ``ggx_normal`` (N, 3), ``ggx_alpha`` (N, 2) (Cycles' mapping of the clamped Roughness, Anisotropy).
    """
    off = layout.offsets()
    n = ch.shape[0]

    def tilted(prefix):
        s = np.stack([ch[:, off[f"{prefix}_slope_x"]], ch[:, off[f"{prefix}_slope_y"]], np.ones(n)], axis=-1)
        return s / np.linalg.norm(s, axis=-1, keepdims=True)

    out = {}
    if layout.ramps:
        cols, nrms = [], []
        for r in range(layout.ramps):
            o = off[f"ramp{r}_color"]
            cols.append(np.maximum(ch[:, o:o + 3], 0.0))
            nrms.append(np.broadcast_to([0.0, 0.0, 1.0], (n, 3)) if r == 0 else tilted(f"ramp{r}"))
        out["diffuse_colors"] = np.stack(cols, axis=1)
        out["diffuse_normals"] = np.stack(nrms, axis=1)
    if layout.specular:
        o = off["ggx_color"]
        out["ggx_color"] = np.maximum(ch[:, o:o + 3], 0.0)
        out["ggx_normal"] = tilted("ggx")
        out["ggx_alpha"] = glossy_alphas(ch[:, off["ggx_roughness"]], ch[:, off["ggx_anisotropy"]])
    return out


def reflectance(tables: ClosureTables, wi: np.ndarray, wo: np.ndarray, texels: np.ndarray | None = None,
                channels: np.ndarray | None = None, view_fade: float = 0.0) -> np.ndarray:
    """f_cos (N, 3) of the node group's closures (Cycles' Diffuse and GGX Glossy, their numpy twins).

    ``view_fade``: the fade to 0 at the view horizon the node group applies (``trainer.core.lobes.evaluate``).

    ``channels``: (N, C) SVM channels to evaluate instead of the tables' lookup (e.g. ``svm_channels`` of
    the lobe decoder itself: the closures' approximation error without the factorization's).
    """
    from . import closures  # noqa: PLC0415
    from .lobes import tangent_for  # noqa: PLC0415

    ch = lookup(tables, wo, texels) if channels is None else np.asarray(channels, np.float64)
    n = ch.shape[0]
    wi = np.broadcast_to(np.asarray(wi, np.float64), (n, 3))
    wo = np.broadcast_to(np.asarray(wo, np.float64), (n, 3))
    ng = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (n, 3))
    p = closure_inputs(tables.layout, ch)
    f = np.zeros((n, 3))
    for r in range(tables.layout.ramps):
        f += p["diffuse_colors"][:, r] * np.asarray(closures.diffuse(p["diffuse_normals"][:, r], wi, wo, ng))[:, None]
    if tables.layout.specular:
        m = p["ggx_normal"]
        a = p["ggx_alpha"]
        g = closures.microfacet_ggx(m, tangent_for(m), a[:, 0], a[:, 1], wi, wo, ng)
        f += p["ggx_color"] * np.asarray(g)[:, None]
    above = (wi[:, 2] > 0.0) & (wo[:, 2] > 0.0)
    from .lobes import apply_view_fade  # noqa: PLC0415

    return apply_view_fade(np.where(above[:, None], np.nan_to_num(f, nan=0.0, posinf=0.0), 0.0), wo, view_fade)
