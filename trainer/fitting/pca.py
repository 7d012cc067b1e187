"""PCA of the whitened ABRDF matrix (the seed paper's baseline).

The matrix X has one row per texel and one column per (configuration, channel):
(T, D) with T = H * W and D = 3 * n_configs, holding whitened log values
(``trainer.fitting.prepare``). PCA at rank k:

    X ~= 1 mean^T + coeffs @ basis,   mean (D,), basis (k, D) orthonormal rows

so ``mean`` is reshaped to (n_configs, 3), ``basis`` to (k, n_configs, 3) and
``coeffs`` to (H, W, k). The mean is subtracted implicitly (no centred copy of X
is ever made: peak memory stays at X plus small matrices).

- exact (``min(T, D) <= EXACT_MAX_SIDE``): eigen-decomposition of the float64
  Gram matrix of the smaller side, accumulated in blocks. Singular values
  below ~1e-7 of the largest lose relative precision (they are squared).
- randomized (above that): Halko, Martinsson and Tropp (2011), Algorithm 4.4:
  a seeded Gaussian test matrix with ``OVERSAMPLE`` extra columns and
  ``POWER_ITERATIONS`` QR-orthonormalized power iterations.

Signs are deterministic (scikit-learn's ``svd_flip`` idea): the entry of
largest magnitude of each basis vector is positive. ``k`` must satisfy
``1 <= k <= min(T, D)`` (the matrix rank bound), else ``UsageError``;
components beyond the numerical rank have singular value 0 and zero
coefficients (e.g. a 1 x 1 texel source, reconstructed exactly by the mean).
numpy only (used inside Blender).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..core.errors import UsageError

EXACT_MAX_SIDE = 2048
OVERSAMPLE = 10
POWER_ITERATIONS = 4
BLOCK_ELEMENTS = 1 << 22  # float64 elements per temporary block (32 MiB)


@dataclasses.dataclass
class PCAModel:
    mean: np.ndarray             # (n_configs, 3) float32
    basis: np.ndarray            # (k, n_configs, 3) float32, orthonormal as (k, D)
    coeffs: np.ndarray           # (H, W, k) float32
    singular_values: np.ndarray  # (k,) float64
    method: str = "exact"
    total_variance: float = 0.0  # squared Frobenius norm of the centred matrix

    @property
    def k(self) -> int:
        return int(self.basis.shape[0])

    @property
    def explained_variance_ratio(self) -> np.ndarray:
        if self.total_variance <= 0:
            return np.zeros(self.k)
        return self.singular_values ** 2 / self.total_variance

    def reconstruct(self, configs=None) -> np.ndarray:
        """Whitened values at measured configurations: (H, W, n, 3) float32."""
        b = self.basis if configs is None else self.basis[:, configs]
        m = self.mean if configs is None else self.mean[configs]
        out = np.einsum("hwk,knc->hwnc", self.coeffs.astype(np.float64), b.astype(np.float64))
        return (out + m).astype(np.float32)


class _Centred:
    """X - 1 mean^T without forming it; products over row blocks.

    ``fast=False``: blocks cast to float64 and centred explicitly (exact path).
    ``fast=True``: float32 products on the stored rows with the mean
    subtracted algebraically (``Xc M = X M - 1 (mean^T M)``), for the
    randomized path, where float32 rounding (~1e-6 relative) is far below the
    approximation error.
    """

    def __init__(self, x: np.ndarray, fast: bool = False):
        self.x = x
        self.fast = fast
        self.T, self.D = x.shape
        self.mean = np.zeros(self.D, dtype=np.float64)
        rows = self.rows_per_block()
        for r in range(0, self.T, rows):
            self.mean += self.x[r:r + rows].sum(axis=0, dtype=np.float64)
        self.mean /= self.T
        self.mean32 = self.mean.astype(np.float32)

    def rows_per_block(self) -> int:
        return max(1, BLOCK_ELEMENTS // max(1, self.D))

    def blocks(self):
        rows = self.rows_per_block()
        for r in range(0, self.T, rows):
            yield r, self.x[r:r + rows].astype(np.float64) - self.mean

    def matmul(self, m: np.ndarray) -> np.ndarray:
        """Xc @ m, m (D, l) -> (T, l)."""
        out = np.empty((self.T, m.shape[1]), dtype=np.float64)
        if self.fast:
            m32 = np.ascontiguousarray(m, dtype=np.float32)
            shift = self.mean @ m
            rows = self.rows_per_block() * 4
            for r in range(0, self.T, rows):
                out[r:r + rows] = self.x[r:r + rows] @ m32
            return out - shift
        for r, blk in self.blocks():
            out[r:r + blk.shape[0]] = blk @ m
        return out

    def rmatmul(self, m: np.ndarray) -> np.ndarray:
        """Xc^T @ m, m (T, l) -> (D, l)."""
        out = np.zeros((self.D, m.shape[1]), dtype=np.float64)
        if self.fast:
            m32 = np.ascontiguousarray(m, dtype=np.float32)
            rows = self.rows_per_block() * 4
            for r in range(0, self.T, rows):
                out += self.x[r:r + rows].T @ m32[r:r + rows]
            return out - np.outer(self.mean, m.sum(axis=0))
        for r, blk in self.blocks():
            out += blk.T @ m[r:r + blk.shape[0]]
        return out

    def sq_norm(self) -> float:
        return float(sum(np.sum(blk * blk) for _, blk in self.blocks()))

    def gram_rows(self) -> np.ndarray:
        """Xc Xc^T (T, T), accumulated over column blocks."""
        g = np.zeros((self.T, self.T), dtype=np.float64)
        cols = max(1, BLOCK_ELEMENTS // max(1, self.T))
        for c in range(0, self.D, cols):
            blk = self.x[:, c:c + cols].astype(np.float64) - self.mean[c:c + cols]
            g += blk @ blk.T
        return g

    def gram_cols(self) -> np.ndarray:
        """Xc^T Xc (D, D)."""
        g = np.zeros((self.D, self.D), dtype=np.float64)
        for _, blk in self.blocks():
            g += blk.T @ blk
        return g


def _complete_orthonormal(v: np.ndarray, good: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Replace rows of v (k, D) not in ``good`` by unit vectors orthonormal to all the others."""
    v = v.copy()
    for i in np.flatnonzero(~good):
        others = np.delete(v, i, axis=0)[np.delete(good, i)]
        for _ in range(8):
            r = rng.standard_normal(v.shape[1])
            if others.size:
                r -= others.T @ (others @ r)
                r -= others.T @ (others @ r)
            nrm = np.linalg.norm(r)
            if nrm > 1e-8:
                break
        v[i] = r / nrm
        good = good.copy()
        good[i] = True
    return v


def _svd_exact(xc: _Centred, k: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(U_k (T, k), s (k,), Vt (k, D)) of the centred matrix."""
    if xc.T <= xc.D:
        lam, u = np.linalg.eigh(xc.gram_rows())
        order = np.argsort(lam)[::-1][:k]
        lam, u = np.maximum(lam[order], 0.0), u[:, order]
        s = np.sqrt(lam)
        vt = xc.rmatmul(u).T  # (k, D) = s * V^T
        tol = max(s[0] if s.size else 0.0, 1e-300) * 1e-7
        good = s > tol
        vt[good] /= s[good, None]
        s = np.where(good, s, 0.0)
        if not np.all(good):
            vt = _complete_orthonormal(vt, good, rng)
            u = u.copy()
            u[:, ~good] = 0.0
        return u, s, vt
    lam, v = np.linalg.eigh(xc.gram_cols())
    order = np.argsort(lam)[::-1][:k]
    s = np.sqrt(np.maximum(lam[order], 0.0))
    vt = v[:, order].T
    us = xc.matmul(vt.T)  # (T, k) = U * s
    good = s > max(s[0] if s.size else 0.0, 1e-300) * 1e-7
    u = np.zeros_like(us)
    u[:, good] = us[:, good] / s[good]
    s = np.where(good, s, 0.0)
    return u, s, vt


def _svd_randomized(xc: _Centred, k: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ell = min(k + OVERSAMPLE, xc.T, xc.D)
    omega = rng.standard_normal((xc.D, ell))
    q, _ = np.linalg.qr(xc.matmul(omega))
    for _ in range(POWER_ITERATIONS):
        z, _ = np.linalg.qr(xc.rmatmul(q))
        q, _ = np.linalg.qr(xc.matmul(z))
    b = xc.rmatmul(q).T  # (ell, D) = Q^T Xc
    ub, s, vt = np.linalg.svd(b, full_matrices=False)
    u = q @ ub
    return u[:, :k], s[:k], vt[:k]


def fit_pca(prepared, k: int, seed: int = 0, method: str = "auto", config_weights=None) -> PCAModel:
    """PCA at rank ``k`` of whitened values: a ``Prepared`` or an array (H, W, n_configs, 3).

    ``method``: "auto" (exact up to ``EXACT_MAX_SIDE`` on the smaller side),
    "exact" or "randomized". ``config_weights`` (n_configs,) > 0 or None (``fit --focus``): the weighted
    least-squares fit, min sum_c w_c |x_c - mean_c - coeffs basis_c|^2, i.e. the PCA of the columns scaled by
    sqrt(w_c), its mean and basis scaled back (the coefficients are the same).
    """
    values = prepared.values if hasattr(prepared, "values") else np.asarray(prepared)
    if values.ndim != 4 or values.shape[3] != 3:
        raise UsageError(f"PCA: expected whitened values of shape (H, W, n_configs, 3), got {values.shape}")
    H, W, C, _ = values.shape
    x = values.reshape(H * W, C * 3)
    scale = None
    if config_weights is not None:
        w = np.asarray(config_weights, dtype=np.float64).reshape(-1)
        if w.size != C or not np.all(np.isfinite(w)) or np.any(w <= 0):
            raise UsageError(f"PCA: configuration weights must be {C} finite positive numbers")
        scale = np.repeat(np.sqrt(w), 3).astype(np.float32)    # per column (configuration x RGB)
        x = x * scale[None, :]
    T, D = x.shape
    try:
        k = int(k)
    except (TypeError, ValueError):
        raise UsageError(f"PCA: k must be an integer, got {k!r}") from None
    rank_bound = min(T, D)
    if k < 1:
        raise UsageError(f"PCA: k must be at least 1, got {k}")
    if k > rank_bound:
        raise UsageError(f"PCA: k={k} exceeds the rank bound {rank_bound} of the {T} texel x {D} "
                         f"(configurations x RGB) matrix; choose k <= {rank_bound}")
    if method not in ("auto", "exact", "randomized"):
        raise UsageError(f"PCA: unknown method {method!r}")
    if not np.all(np.isfinite(x)):
        raise UsageError("PCA: the whitened values hold NaN or Inf")
    rng = np.random.default_rng(seed)
    if method == "auto":
        method = "exact" if min(T, D) <= EXACT_MAX_SIDE else "randomized"
    xc = _Centred(x, fast=method == "randomized")
    if method == "exact":
        u, s, vt = _svd_exact(xc, k, rng)
    else:
        u, s, vt = _svd_randomized(xc, k, rng)
    # deterministic signs: the largest-magnitude entry of every basis vector is positive
    pivot = np.argmax(np.abs(vt), axis=1)
    signs = np.sign(vt[np.arange(vt.shape[0]), pivot])
    signs[signs == 0] = 1.0
    vt = vt * signs[:, None]
    u = u * signs[None, :]
    if method == "randomized":
        coeffs = xc.matmul(vt.T)  # projection onto the basis: the best coefficients for it
    else:
        coeffs = u * s[None, :]
    coeffs = coeffs.reshape(H, W, k).astype(np.float32)
    mean = xc.mean
    if scale is not None:
        mean, vt = mean / scale, vt / scale[None, :]
    return PCAModel(mean=mean.reshape(C, 3).astype(np.float32),
                    basis=vt.reshape(k, C, 3).astype(np.float32),
                    coeffs=coeffs, singular_values=s.astype(np.float64), method=method,
                    total_variance=xc.sq_norm())
