"""The closure node group's tables: closure mode's lobe parameters, factorized over the view (numpy only).

GPU Cycles (without OSL) and EEVEE cannot run the lobe decoder, but they can
read images and do node math. So, per texel x, the parameters of the SVM
closures that stand in for closure mode's lobes are written as functions of
the view direction wo (tangent frame) and factorized:

    p(x, wo) ~= m(x) + sum_k c_k(x) B_{cl(x),k}(wo)           (k = 0 .. rank-1)

``m`` (one value per channel), ``c_k`` and the cluster ``cl`` are per-texel
maps: local PCA, each cluster of texels with its own tables
(:func:`factorize_clustered`). The ``B`` are small tables over the
stereographic view disc (``views`` x ``views`` grid,
``trainer.core.asset.pca_grid_directions``: points outside the unit disc sit on the
horizon), read with bilinear filtering. The node group
(``blender_addon.closure_nodes``) assembles the channels and feeds Cycles'
own SVM closures; :func:`reflectance` is its numpy twin.

Channels (``TableLayout``), in the closures' own units, so the nodes only add,
multiply and clamp:

* ``ramp{r}_color`` (3) and ``ramp{r}_flat`` (3): per diffuse_ramp lobe r, the colours of a Diffuse BSDF
  and of a diffuse Toon BSDF of Size ``s`` and Smooth ``1 - s`` (``flat_size``, one per asset). A ramp's
  knots c_i (piecewise linear in mu = cos(axis, wi), f_cos = ramp(mu) / pi) become the pair (C, T) whose
  ``C mu / pi + T toon_s(mu) / (2 pi)`` is closest in least squares over mu in [0, 1], both >= 0
  (:func:`ramp_to_closures`). ``toon_s`` is 1 up to the angle ``s pi / 2`` and falls linearly to 0 at the
  horizon: the flat response in mu of a sheen seen at grazing views (f_cos ~ constant), which a
  Lambertian alone cannot give. Exact for a Lambertian ramp (knots a i / 7: T = 0); ``flat_size`` is the
  size that fits the asset's ramps best (:func:`best_flat_size`). Measured, docs/rendering.md "Closure
  node group".
* ``ramp{r}_slope`` (2, r >= 1): the ramp axis a as the Diffuse normal's slope
  ``(a_x / a_z, a_y / a_z)`` (normal = normalize(n + s_x t + s_y b)).
* ``ggx_color`` (3), ``ggx_roughness`` (1), ``ggx_anisotropy`` (1), ``ggx_slope`` (2):
  the GGX lobe as a Glossy BSDF (distribution GGX: no Fresnel, like closure mode's
  ``microfacet("ggx")``). Cycles 5.0's SVM maps (roughness, anisotropy) to
  alpha = roughness^2, ``a >= 0: (alpha (1 - a), alpha / (1 - a))``,
  ``a < 0: (alpha / (1 + a), alpha (1 + a))`` (kernel/svm/closure.h), which
  :func:`glossy_inputs` inverts exactly.

Channels are packed in RGBA quads (colours on RGB, so one image read gives a
vector); each cluster's factorization is a truncated SVD of the per-texel residuals
``p - m`` with every channel divided by its spread over the whole asset, so no
channel's unit dominates, and every grid view weighted by what a camera sees
of a surface from it (:func:`view_weights`); then the colour channels' means
are de-biased for the clamp at 0 the nodes apply (:func:`debias_colours`).
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from .lobes import RAMP_KNOTS, LobeDecoderWeights, LobeLayout, evaluate_raw, lobe_params

DEFAULT_VIEWS = 17    # odd: the grid holds the normal direction
DEFAULT_RANK = 1      # components per cluster
DEFAULT_CLUSTERS = 64
MAX_VIEWS = 33
MAX_RANK = 16
MAX_CLUSTERS = 1024
CLUSTER_TEXELS = 2    # at least this many texels a cluster: at most N / 2 clusters
CLUSTER_FEATURES = 32  # texels are clustered by their first 32 global components (docs/rendering.md)
ANISO_MAX = 0.99      # Cycles clamps the Glossy BSDF's anisotropy to +-0.99
ANISO_ISO = 1e-4      # ... and treats |a| <= 1e-4 as isotropic
TABLE_CHUNK = 512     # texels per decoder evaluation (memory: chunk x views^2 x hidden width)


_MU = (np.arange(20000) + 0.5) / 20000.0          # midpoint rule on mu in [0, 1]
_HATS = np.stack([np.interp(_MU, np.arange(RAMP_KNOTS) / (RAMP_KNOTS - 1.0), np.eye(RAMP_KNOTS)[i])
                  for i in range(RAMP_KNOTS)])    # (8, M): the ramp of unit knot i
# The Toon sizes best_flat_size tries. Not below 0.5: smaller sizes approach the Lambertian's own shape (size 0 is
# 1 - 2 angle / pi), so the pair (C, T) turns ill-conditioned; on the demo fabric the best fit in mu, size 0.05,
# rendered worse than 0.5 (RMSE 0.15973 against 0.15841, `make demo`).
FLAT_SIZES = np.round(np.arange(0.5, 1.0001, 0.025), 3)


def toon_intensity(size: float, mu: np.ndarray) -> np.ndarray:
    """The diffuse Toon BSDF's intensity at ``mu = cos(n, wi)`` for Size ``size``, Smooth ``1 - size``."""
    from .closures import toon_intensity as cycles_intensity  # noqa: PLC0415 (the asset reader needs none of this)

    return cycles_intensity(size, 1.0 - size, mu)


@dataclasses.dataclass(frozen=True)
class RampFit:
    """Least squares of ramps by ``C mu + T toon(mu) / 2`` (ramp units, f_cos = ramp / pi; a Toon BSDF of
    colour T has f_cos = T toon / (2 pi)) at one Toon size."""

    size: float
    gram: np.ndarray        # (2, 2) of the basis (mu, toon / 2)
    proj: np.ndarray        # (2, 8): knots -> the basis' inner products with the ramp
    knot_gram: np.ndarray   # (8, 8): the ramps' own inner products (for the residual)

    @classmethod
    def at(cls, size: float) -> RampFit:
        basis = np.stack([_MU, 0.5 * toon_intensity(size, _MU)])            # (2, M): (C, T)
        m = _MU.size
        return cls(float(size), basis @ basis.T / m, basis @ _HATS.T / m, _HATS @ _HATS.T / m)

    def _solve_rhs(self, rhs: np.ndarray) -> np.ndarray:
        """(M, 2) inner products -> (M, 2) non-negative least-squares (C, T)."""
        g = self.gram
        both = rhs @ np.linalg.inv(g).T
        # a side of the quadrant: the better of C alone and T alone (the quadratic's minimum there)
        one = np.maximum(rhs / np.diag(g), 0.0)                         # (M, 2): C alone, T alone
        gain = one * (2.0 * rhs - np.diag(g) * one)                     # the drop of the squared error
        side = np.where((gain[:, :1] >= gain[:, 1:]), one * [1.0, 0.0], one * [0.0, 1.0])
        return np.where(np.all(both >= 0.0, axis=1, keepdims=True), both, side)

    @staticmethod
    def _rows(knots: np.ndarray) -> tuple[np.ndarray, tuple]:
        k = np.asarray(knots, np.float64)
        lead = k.shape[:-2]
        return np.moveaxis(k, -1, -2).reshape(-1, RAMP_KNOTS), lead    # (M, 8), one row per ramp channel

    def solve(self, knots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """knots (..., 8, 3) -> (C, T), each (..., 3), >= 0: the 2-variable non-negative least squares."""
        rows, lead = self._rows(knots)
        x = self._solve_rhs(rows @ self.proj.T).reshape(lead + (3, 2))
        return x[..., 0], x[..., 1]

    def residual(self, knots: np.ndarray) -> float:
        """Sum over ramps and channels of the squared L2 error of the fit over mu in [0, 1]."""
        rows, _ = self._rows(knots)
        rhs = rows @ self.proj.T
        x = self._solve_rhs(rhs)
        kk = np.sum((rows @ self.knot_gram) * rows)
        return float(kk - 2.0 * np.sum(x * rhs) + np.sum((x @ self.gram) * x))


def ramp_to_closures(knots: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Ramp knots (..., 8, 3) -> (Diffuse colour, Toon colour), each (..., 3): see the module docstring."""
    return RampFit.at(size).solve(knots)


def best_flat_size(knots: np.ndarray) -> float:
    """The Toon size of FLAT_SIZES whose fit leaves the least squared error over all ramps ``knots`` (..., 8, 3)."""
    k = np.asarray(knots, np.float64).reshape(-1, RAMP_KNOTS, 3)
    errors = [RampFit.at(s).residual(k) for s in FLAT_SIZES]
    return float(FLAT_SIZES[int(np.argmin(errors))])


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
            colors += [f"ramp{r}_color", f"ramp{r}_flat"]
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

    def colour_indices(self) -> list[int]:
        """The flat indices of every colour channel (the ones the closures clamp at 0)."""
        off = self.offsets()
        return [off[name] + i for name, w in self.channels() if w == 3 for i in range(3)]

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

    ``mean`` (H, W, C) float32 and ``coeffs`` (H, W, K) float32 per texel; ``clusters`` (H, W) int32, each
    texel's cluster; ``basis`` (M, K, V, V, C) float32, cluster m's K tables on the view grid (index
    [m, k, iy, ix, c], stereographic x fastest); ``layout`` names the C channels; ``flat_size`` is the Size of
    the Toon BSDFs (their Smooth is ``1 - flat_size``). A 4-D ``basis`` (K, V, V, C) without ``clusters`` is
    one cluster (tables written before the clusters).
    """

    layout: TableLayout
    mean: np.ndarray
    coeffs: np.ndarray
    basis: np.ndarray
    flat_size: float
    clusters: np.ndarray | None = None

    def __post_init__(self) -> None:
        try:
            self.flat_size = float(self.flat_size)
        except (TypeError, ValueError):
            raise ValueError(f"closure tables: flat_size must be a number, got {self.flat_size!r}") from None
        if np.ndim(self.basis) == 4 and self.clusters is None:   # one cluster
            self.basis = np.asarray(self.basis)[None]
        if self.clusters is None:
            self.clusters = np.zeros(np.shape(self.mean)[:2], np.int32)
        self.validate()

    def validate(self) -> None:
        c = self.layout.n_channels
        m, co, b = (np.asarray(a) for a in (self.mean, self.coeffs, self.basis))
        cl = np.asarray(self.clusters)
        if m.ndim != 3 or m.shape[2] != c:
            raise ValueError(f"closure tables: mean has shape {m.shape}, expected (H, W, {c})")
        if co.ndim != 3 or co.shape[:2] != m.shape[:2] or not 1 <= co.shape[2] <= MAX_RANK:
            raise ValueError(f"closure tables: coeffs has shape {co.shape}, expected {m.shape[:2]} x rank "
                             f"1..{MAX_RANK}")
        k = co.shape[2]
        if b.ndim != 5 or b.shape[1] != k or b.shape[2] != b.shape[3] or b.shape[4] != c \
                or not 2 <= b.shape[2] <= MAX_VIEWS or not 1 <= b.shape[0] <= MAX_CLUSTERS:
            raise ValueError(f"closure tables: basis has shape {b.shape}, expected (clusters, {k}, V, V, {c}), "
                             f"V in 2..{MAX_VIEWS}, clusters 1..{MAX_CLUSTERS}")
        if cl.shape != m.shape[:2] or not np.issubdtype(cl.dtype, np.integer):
            raise ValueError(f"closure tables: clusters has shape {cl.shape} ({cl.dtype}), expected integers "
                             f"of shape {m.shape[:2]}")
        if cl.size and (cl.min() < 0 or cl.max() >= b.shape[0]):
            raise ValueError(f"closure tables: clusters holds {cl.min()}..{cl.max()}, the basis has "
                             f"{b.shape[0]} clusters")
        for name, a in (("mean", m), ("coeffs", co), ("basis", b)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"closure tables: {name} holds NaN or Inf")
        if not FLAT_SIZES[0] <= self.flat_size <= 1.0:   # also False for NaN
            raise ValueError(f"closure tables: flat_size must be in {FLAT_SIZES[0]}..1, got {self.flat_size!r}")

    @property
    def rank(self) -> int:
        return int(self.coeffs.shape[2])

    @property
    def views(self) -> int:
        return int(self.basis.shape[2])

    @property
    def n_clusters(self) -> int:
        return int(self.basis.shape[0])

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"mean": np.asarray(self.mean, np.float32), "coeffs": np.asarray(self.coeffs, np.float32),
                "basis": np.asarray(self.basis, np.float32), "clusters": np.asarray(self.clusters, np.int32)}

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


def svm_channels(layout: LobeLayout, params: dict[str, np.ndarray], flat_size: float) -> np.ndarray:
    """Closure parameters of :func:`trainer.core.lobes.lobe_params` (N rows) -> (N, C) flat SVM channels."""
    tl = TableLayout.for_lobes(layout)
    off = tl.offsets()
    some = params.get("ramp_colors", params.get("ggx_tint"))
    out = np.zeros((some.shape[0], tl.n_channels))
    for r in range(layout.ramps):
        o, f = off[f"ramp{r}_color"], off[f"ramp{r}_flat"]
        out[:, o:o + 3], out[:, f:f + 3] = ramp_to_closures(params["ramp_colors"][:, r], flat_size)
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


def _params_at_grid(dec: LobeDecoderWeights, latents: np.ndarray, mean: np.ndarray, dirs: np.ndarray) -> dict:
    m, g = latents.shape[0], dirs.shape[0]
    raw = evaluate_raw(dec, np.repeat(latents, g, axis=0), np.tile(dirs, (m, 1)))
    return lobe_params(dec.layout, raw, np.repeat(mean, g, axis=0))


def fit_flat_size(dec: LobeDecoderWeights, latents: np.ndarray, mean: np.ndarray, views: int,
                  texels: int = 1024) -> float:
    """:func:`best_flat_size` of the ramps at the grid views of up to ``texels`` texels (evenly strided)."""
    if not dec.layout.ramps:
        return 1.0
    latents = np.asarray(latents, np.float64)
    pick = np.unique(np.linspace(0, latents.shape[0] - 1, min(texels, latents.shape[0])).astype(np.int64))
    params = _params_at_grid(dec, latents[pick], np.asarray(mean, np.float64)[pick], view_grid(views))
    return best_flat_size(params["ramp_colors"])


def sample_channels(dec: LobeDecoderWeights, latents: np.ndarray, mean: np.ndarray, views: int,
                    flat_size: float, chunk: int = TABLE_CHUNK) -> np.ndarray:
    """(N, V*V, C) float32 SVM channels of N texels (latents (N, k), whitening means (N, 3)) at the grid views."""
    latents = np.asarray(latents, np.float64)
    mean = np.asarray(mean, np.float64)
    dirs = view_grid(views)
    g = dirs.shape[0]
    n = latents.shape[0]
    out = np.empty((n, g, TableLayout.for_lobes(dec.layout).n_channels), np.float32)
    for s in range(0, n, chunk):
        params = _params_at_grid(dec, latents[s:s + chunk], mean[s:s + chunk], dirs)
        out[s:s + chunk] = svm_channels(dec.layout, params, flat_size).reshape(-1, g, out.shape[2])
    return out


FULL_EIGH_MAX = 2048   # up to this many view-channel values: the Gram matrix's eigh; beyond, subspace iteration


def view_weights(views: int) -> np.ndarray:
    """(V * V,) weights of the grid views in the factorization: the solid angle a grid cell spans (the inverse
    stereographic Jacobian ``4 / (1 + |s|^2)^2``) times the view's cosine, floored at 0.02: what a camera sees
    of a surface from that view (grazing views cover little of the image; the corner points on the horizon
    only steady the bilinear reads at the rim). Mean 1. Measured on the scene test's capture against equal
    weights: 0.049 -> 0.044 in the bounce scene against the OSL closures."""
    g = np.linspace(-1.0, 1.0, int(views))
    r2 = np.minimum((g[None, :] ** 2 + g[:, None] ** 2).ravel(), 1.0)
    w = 4.0 / (1.0 + r2) ** 2 * np.maximum((1.0 - r2) / (1.0 + r2), 0.02)
    return w / w.mean()


def factorize(samples: np.ndarray, rank: int, chunk: int = 1024,
              weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, G, C) samples -> mean (N, C), coeffs (N, K), basis (K, G, C): a truncated SVD of the residual,
    every channel scaled by its spread first (so the rank goes where the rendering error is), each view g
    weighted by ``weights[g]`` (default equal; ``compute_tables`` passes :func:`view_weights`).

    The residual matrix A (N, G C) is never copied whole to float64 (at 17 x 17 views a 256 x 256 asset's
    samples are 1.2 GB as float32): few texels, the eigenvectors of A A^T; few columns (G C <= FULL_EIGH_MAX),
    those of A^T A; else a block subspace iteration on A (16 extra vectors, 8 rounds, a fixed seed, so the
    tables are the same every run), each round ``chunk`` texels at a time."""
    n, g, c = samples.shape
    d = g * c
    mean = samples.mean(axis=1, dtype=np.float64)
    sq = np.zeros(c)
    for s in range(0, n, chunk):
        sq += np.sum((samples[s:s + chunk] - mean[s:s + chunk, None, :]) ** 2, axis=(0, 1))
    spread = np.sqrt(sq / (n * g))
    spread = np.where(spread > 1e-12, spread, 1.0)

    sw = np.ones((g, 1)) if weights is None else np.sqrt(np.asarray(weights, np.float64)).reshape(g, 1)

    def rows(s):
        return ((samples[s:s + chunk] - mean[s:s + chunk, None, :]) / spread * sw).reshape(-1, d)

    def descending(vals, vecs, k):
        return vecs[:, np.argsort(vals)[::-1][:k]]

    k = min(int(rank), d, n)
    if n <= min(d, FULL_EIGH_MAX):           # few texels: the texel Gram's eigenvectors give the coefficients
        mat = np.concatenate([rows(s) for s in range(0, n, chunk)])
        top = mat.T @ descending(*np.linalg.eigh(mat @ mat.T), k)
        top /= np.maximum(np.linalg.norm(top, axis=0), 1e-300)          # (G*C, K), orthonormal
    elif d <= FULL_EIGH_MAX:
        gram = np.zeros((d, d))
        for s in range(0, n, chunk):
            r = rows(s)
            gram += r.T @ r
        top = descending(*np.linalg.eigh(gram), k)
    else:
        q = np.linalg.qr(np.random.default_rng(0).standard_normal((d, min(d, k + 16))))[0]
        for _ in range(8):
            w = np.zeros_like(q)
            for s in range(0, n, chunk):
                r = rows(s)
                w += r.T @ (r @ q)
            q = np.linalg.qr(w)[0]
        small = np.zeros((q.shape[1], q.shape[1]))
        for s in range(0, n, chunk):
            z = rows(s) @ q
            small += z.T @ z
        top = q @ descending(*np.linalg.eigh(small), k)
    coeffs = np.concatenate([rows(s) @ top for s in range(0, n, chunk)])
    basis = top.T.reshape(k, g, c) * spread / sw
    if k < rank:   # fewer degrees of freedom than asked: zero components keep the requested shape
        coeffs = np.concatenate([coeffs, np.zeros((n, rank - k))], axis=1)
        basis = np.concatenate([basis, np.zeros((rank - k, g, c))], axis=0)
    return mean, coeffs, basis


def cluster_texels(features: np.ndarray, clusters: int, seed: int = 0) -> np.ndarray:
    """(N,) cluster labels 0..M'-1 of texels by k-means (scipy, k-means++ seeding, a fixed seed, so the tables are
    the same every run) on ``features`` (N, F); empty clusters are dropped, so M' <= ``clusters``."""
    from scipy.cluster.vq import kmeans2  # noqa: PLC0415 (the trainer's, never Blender's)

    n = features.shape[0]
    m = max(1, min(int(clusters), n))
    if m == 1:
        return np.zeros(n, np.int32)
    scale = float(np.abs(features).max()) or 1.0
    with warnings.catch_warnings():   # an empty cluster is dropped below
        warnings.simplefilter("ignore")
        _, labels = kmeans2(np.asarray(features, np.float64) / scale, m, iter=20, minit="++",
                            rng=np.random.default_rng(seed))
    return np.unique(labels, return_inverse=True)[1].astype(np.int32).reshape(n)


def factorize_clustered(samples: np.ndarray, rank: int, clusters: int, chunk: int = 1024,
                        weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(N, G, C) samples -> mean (N, C), coeffs (N, K), basis (M, K, G, C), labels (N,): local PCA. The texels
    are clustered by their first ``CLUSTER_FEATURES`` components of the global :func:`factorize` (k-means,
    :func:`cluster_texels`), at most ``N / CLUSTER_TEXELS`` clusters; each cluster gets its own rank-K
    :func:`factorize`. Measured on the demo fabric (docs/rendering.md, "Closure node group"): 64 clusters of
    rank 1 leave 1.6 % of the view-dependent variance unexplained where one global table set of rank 4 leaves
    25 %, and the node group reads 4 tables instead of 13."""
    n = samples.shape[0]
    m = max(1, min(int(clusters), n // CLUSTER_TEXELS))
    if m == 1:
        mean, coeffs, basis = factorize(samples, rank, chunk, weights)
        return mean, coeffs, basis[None], np.zeros(n, np.int32)
    _, features, _ = factorize(samples, CLUSTER_FEATURES, chunk, weights)
    labels = cluster_texels(features, m)
    g, c = samples.shape[1:]
    m = int(labels.max()) + 1
    mean = np.empty((n, c))
    coeffs = np.empty((n, int(rank)))
    basis = np.empty((m, int(rank), g, c))
    for j in range(m):
        idx = np.flatnonzero(labels == j)
        mean[idx], coeffs[idx], basis[j] = factorize(samples[idx], rank, chunk, weights)
    return mean, coeffs, basis, labels


DEBIAS_ROUNDS = 4


def debias_colours(samples: np.ndarray, layout: TableLayout, mean: np.ndarray, coeffs: np.ndarray,
                   basis: np.ndarray, labels: np.ndarray | None = None, rounds: int = DEBIAS_ROUNDS,
                   chunk: int = 1024, weights: np.ndarray | None = None) -> np.ndarray:
    """The per-texel means of the colour channels shifted so that the colours the closures clamp at 0 keep each
    texel's average over the grid views, weighted by ``weights`` (``compute_tables``: :func:`view_weights`; default
    equal). The clamp of a factorized colour that dips below 0 adds light: the scene test's node group rendered
    1.4-1.9 % brighter than closure mode without this; matching equal-weight averages instead let the horizon
    points steer the means (0.985-0.994, and 0.030 against the OSL closures in the sun scene, where the weighted
    averages measure 1.004-1.008 and 0.000). ``rounds`` Newton steps, each divided by the weighted share of
    unclamped views (at least 1/4, so a texel whose colour is clamped almost everywhere moves slowly rather than
    far). ``basis`` (M, K, G, C) with each texel's cluster in ``labels`` (N,), or (K, G, C) and no labels.
    Returns the new mean (N, C)."""
    cols = layout.colour_indices()
    if labels is None:
        basis, labels = np.asarray(basis)[None], np.zeros(samples.shape[0], np.int64)
    basis = np.asarray(basis)[..., cols]
    out = np.array(mean, np.float64)
    g = samples.shape[1]
    w = (np.ones(g) if weights is None else np.asarray(weights, np.float64)).reshape(1, g, 1)
    w = w / w.mean()
    want = np.mean(samples[:, :, cols] * w, axis=1, dtype=np.float64)
    for _ in range(rounds):
        for s in range(0, samples.shape[0], chunk):
            rec = out[s:s + chunk, None, cols] + np.einsum("nk,nkgc->ngc", coeffs[s:s + chunk],
                                                           basis[labels[s:s + chunk]])
            got = np.mean(np.maximum(rec, 0.0) * w, axis=1)
            slope = np.maximum(np.mean((rec > 0.0) * w, axis=1), 0.25)   # Newton: d got / d mean, the unclamped share
            out[s:s + chunk, cols] += (want[s:s + chunk] - got) / slope
    return out


def compute_tables(dec: LobeDecoderWeights, latents: np.ndarray, whitening_mean: np.ndarray,
                   views: int = DEFAULT_VIEWS, rank: int = DEFAULT_RANK,
                   clusters: int = DEFAULT_CLUSTERS) -> ClosureTables:
    """The tables of an asset's lobe decoder: latents (H, W, k), whitening mean (H, W, 3)."""
    if not 2 <= int(views) <= MAX_VIEWS:
        raise ValueError(f"closure tables: views must be 2..{MAX_VIEWS}, got {views}")
    if not 1 <= int(rank) <= MAX_RANK:
        raise ValueError(f"closure tables: rank must be 1..{MAX_RANK}, got {rank}")
    if not 1 <= int(clusters) <= MAX_CLUSTERS:
        raise ValueError(f"closure tables: clusters must be 1..{MAX_CLUSTERS}, got {clusters}")
    h, w, k = latents.shape
    lat, wm = latents.reshape(-1, k), whitening_mean.reshape(-1, 3)
    size = fit_flat_size(dec, lat, wm, int(views))
    samples = sample_channels(dec, lat, wm, int(views), size)
    weights = view_weights(int(views))
    mean, coeffs, basis, labels = factorize_clustered(samples, int(rank), int(clusters), weights=weights)
    mean = debias_colours(samples, TableLayout.for_lobes(dec.layout), mean, coeffs, basis, labels, weights=weights)
    c = samples.shape[2]
    return ClosureTables(TableLayout.for_lobes(dec.layout), mean.reshape(h, w, c).astype(np.float32),
                         coeffs.reshape(h, w, -1).astype(np.float32),
                         basis.reshape(basis.shape[0], -1, views, views, c).astype(np.float32), size,
                         labels.reshape(h, w).astype(np.int32))


# -- the node group's numpy twin ----------------------------------------------------------------------
def grid_coords(wo: np.ndarray, views: int) -> np.ndarray:
    """(..., 2) continuous grid index (x, y) in [0, V-1] of tangent-space views, as the node group computes it."""
    wo = np.asarray(wo, np.float64)
    s = wo[..., :2] / (1.0 + np.maximum(wo[..., 2:3], 0.0))
    return np.clip((s + 1.0) * (views - 1) / 2.0, 0.0, views - 1.0)


def basis_at(tables: ClosureTables, wo: np.ndarray, texels: np.ndarray | None = None) -> np.ndarray:
    """(K, N, C) the tables of each texel's cluster (flat indices ``texels``, default all; one view wo (3,) or
    one a texel (N, 3)), bilinear in the grid index as the node group's Linear reads."""
    n_tex = tables.mean.shape[0] * tables.mean.shape[1]
    idx = np.arange(n_tex) if texels is None else np.asarray(texels)
    wo = np.broadcast_to(np.asarray(wo, np.float64), (idx.shape[0], 3))
    v = tables.views
    gc = grid_coords(wo, v)
    x0 = np.minimum(np.floor(gc).astype(np.int64), v - 1)
    f = gc - x0
    x1 = np.minimum(x0 + 1, v - 1)
    cl = np.asarray(tables.clusters).reshape(-1)[idx]
    b = np.asarray(tables.basis, np.float64)                                  # (M, K, V, V, C)
    out = (b[cl, :, x0[:, 1], x0[:, 0]] * ((1 - f[:, 0]) * (1 - f[:, 1]))[:, None, None]
           + b[cl, :, x0[:, 1], x1[:, 0]] * (f[:, 0] * (1 - f[:, 1]))[:, None, None]
           + b[cl, :, x1[:, 1], x0[:, 0]] * ((1 - f[:, 0]) * f[:, 1])[:, None, None]
           + b[cl, :, x1[:, 1], x1[:, 0]] * (f[:, 0] * f[:, 1])[:, None, None])   # (N, K, C)
    return np.moveaxis(out, 1, 0)


def lookup(tables: ClosureTables, wo: np.ndarray, texels: np.ndarray | None = None) -> np.ndarray:
    """(N, C) channels the node group assembles: per texel (flat index, default all) at view wo (N, 3) or (3,).

    Bilinear in the grid index, as the node group's Linear reads (see ``closure_nodes``)."""
    h, w, c = tables.mean.shape
    idx = np.arange(h * w) if texels is None else np.asarray(texels)
    interp = basis_at(tables, wo, idx)
    mean = np.asarray(tables.mean, np.float64).reshape(-1, c)[idx]
    co = np.asarray(tables.coeffs, np.float64).reshape(-1, tables.rank)[idx]
    return mean + np.einsum("nk,knc->nc", co, interp)


@dataclasses.dataclass(frozen=True)
class MixChain:
    """The tables as the node group sums them: ``m + sum_k c_k B_k`` as a chain of Mix nodes.

    A Vector Math node costs about 20 ns per shading point under SVM on the CPU, a Mix node in Vector mode
    (``a (1 - t) + b t``) about 6 (docs/rendering.md, "Node costs"). So the node group assembles every channel
    as ``S_0 = m / P_{-1}``, ``S_{k+1} = mix(S_k, sigma_k B_k, t_k)`` (a quad's RGB lanes in one Vector Mix, its
    alpha lane and the lanes of a packed scalar quad in Float Mixes), which is the same sum when
    ``t_k = c_k / (sigma_k P_k)``, ``P_k = prod_{j > k} (1 - t_j)`` (solved from the last component to the
    first). ``sigma_k`` scales table k so that ``|t_k| <= 1/2``: then every ``1 - t`` lies in [1/2, 3/2] and
    nothing divides by a small number. One set of factors serves every lane, so the texels carry no other
    coefficients.

    ``mean`` (H, W, C): the chains' start; ``mix`` (H, W, K): ``t_k``; ``sigma`` (K,): the factor of table k.
    """

    mean: np.ndarray
    mix: np.ndarray
    sigma: np.ndarray

    @classmethod
    def of(cls, tables: ClosureTables) -> MixChain:
        h, w, c = tables.mean.shape
        k = tables.rank
        co = np.asarray(tables.coeffs, np.float64).reshape(-1, k)
        prod = np.ones(co.shape[0])                      # P_k = prod_{j > k} (1 - t_j)
        t = np.zeros_like(co)
        sigma = np.ones(k)
        for kk in reversed(range(k)):
            ck = co[:, kk] / prod
            big = float(np.max(np.abs(ck))) if ck.size else 0.0
            sigma[kk] = 2.0 * big if big > 0.0 else 1.0
            t[:, kk] = ck / sigma[kk]
            prod *= 1.0 - t[:, kk]
        mean = np.asarray(tables.mean, np.float64).reshape(-1, c) / prod[:, None]
        return cls(mean.reshape(h, w, c), t.reshape(h, w, k), sigma)

    def assemble(self, basis_at: np.ndarray, texels: np.ndarray) -> np.ndarray:
        """(N, C) channels as the nodes compute them, from the tables at the view (K, N, C) (the numpy
        replay of the chains, for the tests)."""
        c = self.mean.shape[2]
        k = self.sigma.shape[0]
        s = self.mean.reshape(-1, c)[texels].copy()
        t = self.mix.reshape(-1, k)[texels]
        for kk in range(k):
            s = s * (1.0 - t[:, kk:kk + 1]) + basis_at[kk] * self.sigma[kk] * t[:, kk:kk + 1]
        return s


def closure_inputs(layout: TableLayout, ch: np.ndarray) -> dict[str, np.ndarray]:
    """Flat channels (N, C) -> the SVM closures' inputs as the closures clamp them (tangent frame).

    ``diffuse_colors`` and ``toon_colors`` (N, R, 3) >= 0, ``diffuse_normals`` (N, R, 3) (the Toon BSDFs'
    too); ``ggx_color`` (N, 3) >= 0,
    ``ggx_normal`` (N, 3), ``ggx_alpha`` (N, 2) (Cycles' mapping of the clamped Roughness, Anisotropy).
    """
    off = layout.offsets()
    n = ch.shape[0]

    def tilted(prefix):
        s = np.stack([ch[:, off[f"{prefix}_slope_x"]], ch[:, off[f"{prefix}_slope_y"]], np.ones(n)], axis=-1)
        return s / np.linalg.norm(s, axis=-1, keepdims=True)

    out = {}
    if layout.ramps:
        cols, flats, nrms = [], [], []
        for r in range(layout.ramps):
            o, f = off[f"ramp{r}_color"], off[f"ramp{r}_flat"]
            cols.append(np.maximum(ch[:, o:o + 3], 0.0))
            flats.append(np.maximum(ch[:, f:f + 3], 0.0))
            nrms.append(np.broadcast_to([0.0, 0.0, 1.0], (n, 3)) if r == 0 else tilted(f"ramp{r}"))
        out["diffuse_colors"] = np.stack(cols, axis=1)
        out["toon_colors"] = np.stack(flats, axis=1)
        out["diffuse_normals"] = np.stack(nrms, axis=1)
    if layout.specular:
        o = off["ggx_color"]
        out["ggx_color"] = np.maximum(ch[:, o:o + 3], 0.0)
        out["ggx_normal"] = tilted("ggx")
        out["ggx_alpha"] = glossy_alphas(ch[:, off["ggx_roughness"]], ch[:, off["ggx_anisotropy"]])
    return out


def reflectance(tables: ClosureTables, wi: np.ndarray, wo: np.ndarray, texels: np.ndarray | None = None,
                channels: np.ndarray | None = None, view_fade: float = 0.0) -> np.ndarray:
    """f_cos (N, 3) of the node group's closures (Cycles' Diffuse, diffuse Toon and GGX Glossy, their numpy twins).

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
        nr = p["diffuse_normals"][:, r]
        f += p["diffuse_colors"][:, r] * np.asarray(closures.diffuse(nr, wi, wo, ng))[:, None]
        toon = closures.diffuse_toon(nr, tables.flat_size, 1.0 - tables.flat_size, wi, wo, ng)
        f += p["toon_colors"][:, r] * np.asarray(toon)[:, None]
    if tables.layout.specular:
        m = p["ggx_normal"]
        a = p["ggx_alpha"]
        g = closures.microfacet_ggx(m, tangent_for(m), a[:, 0], a[:, 1], wi, wo, ng)
        f += p["ggx_color"] * np.asarray(g)[:, None]
    above = (wi[:, 2] > 0.0) & (wo[:, 2] > 0.0)
    from .lobes import apply_view_fade  # noqa: PLC0415

    return apply_view_fade(np.where(above[:, None], np.nan_to_num(f, nan=0.0, posinf=0.0), 0.0), wo, view_fade)
