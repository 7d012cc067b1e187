"""Barycentric interpolation over measured directions (the seed paper's PCA interpolation).

Directions are projected to the plane by ``trainer.core.decoder.stereographic``
(``(x, y) / (1 + z)``, the upper hemisphere onto the unit disc; below-horizon
directions land on the circle). Then, by sampling kind:

- **product** sampling (a light list x a view list, Bonn order
  ``v * n_lights + l``): one Delaunay triangulation (``scipy.spatial.Delaunay``)
  of the projected light directions and one of the view directions. A query
  ``(wi, wo)`` gets 3 barycentric weights over light vertices and 3 over view
  vertices; its 9 configuration weights are the products, so
  ``f(wi, wo) = sum_ij a_i b_j f(l_i, v_j)``. Functions linear in the projected
  light and view coordinates are reproduced exactly inside both hulls.
- **masked product**: an explicit sampling whose configurations are a subset of
  a product of its distinct light and view directions (a product sampling with
  held-out configurations). The same 9 weights; weights of missing pairs are
  dropped and the rest renormalized (exact at every present configuration,
  no longer exactly linear next to a missing one). If all 9 are missing the
  query falls back to the 4-D nearest-neighbour rule below.
- **explicit** (irregular) sampling: a Delaunay triangulation in the 4-D space
  (light-xy, view-xy), 5 barycentric weights; used up to
  ``MAX_DELAUNAY_4D`` configurations. Outside its hull (or above that size, or
  when qhull finds the points degenerate) the ``KNN_4D`` nearest configurations
  in 4-D with inverse-distance weights.

Outside a 2-D hull (grazing directions beyond the measured ones) a direction
gets the nearest two measured directions with inverse-distance weights, as the
paper does. A single direction gets weight 1; two, or collinear ones (no
triangulation), always the nearest-two rule. A query within ``SNAP`` of a
measured direction gets weight 1 on it, so interpolation is exact at measured
configurations. Every weight is >= 0 and each row sums to 1.

numpy/scipy only (used inside Blender). scipy is imported when an interpolator is built, not with the module: the
trainer's numpy core (trainer/core/) imports without scipy, which Blender does not ship.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .decoder import stereographic
from .errors import UsageError
from .sampling import AngularSampling

if TYPE_CHECKING:
    from scipy.spatial import Delaunay, cKDTree

SNAP = 1e-9
MAX_DELAUNAY_4D = 20000
KNN_4D = 4
_DIR_DECIMALS = 7


def _barycentric(tri: Delaunay, simplex: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of q (N, d) in the given simplices (N,), clipped to >= 0, summing to 1."""
    d = q.shape[1]
    t = tri.transform[simplex]                      # (N, d+1, d)
    b = np.einsum("nij,nj->ni", t[:, :d, :], q - t[:, d, :])
    b = np.concatenate([b, 1.0 - b.sum(axis=1, keepdims=True)], axis=1)
    b = np.maximum(b, 0.0)
    return b / np.maximum(b.sum(axis=1, keepdims=True), 1e-300)


def _inverse_distance(dist: np.ndarray) -> np.ndarray:
    """Inverse-distance weights from (N, m) distances; weight 1 on an exact hit."""
    dist = np.asarray(dist, dtype=np.float64)
    hit = dist[:, 0] <= SNAP
    w = 1.0 / np.maximum(dist, 1e-300)
    w = np.where(np.isfinite(w), w, 0.0)
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    w[hit] = 0.0
    w[hit, 0] = 1.0
    return w


class PlanarInterpolator:
    """Barycentric weights over a set of measured directions projected to the plane."""

    m = 3

    def __init__(self, dirs: np.ndarray):
        from scipy.spatial import Delaunay, QhullError, cKDTree  # noqa: PLC0415 (scipy: lazy, see the docstring)

        dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        if dirs.shape[0] < 1:
            raise UsageError("interpolation needs at least one measured direction")
        self.points = stereographic(dirs)
        self.n = self.points.shape[0]
        self.tree = cKDTree(self.points)
        self.tri = None
        if self.n >= 3:
            try:
                self.tri = Delaunay(self.points)
            except (QhullError, ValueError):
                self.tri = None  # collinear or coincident: the nearest-two rule everywhere

    def weights(self, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices (N, 3), weights (N, 3)) for query directions (N, 3)."""
        q = stereographic(np.asarray(dirs, dtype=np.float64).reshape(-1, 3))
        n = q.shape[0]
        idx = np.zeros((n, 3), dtype=np.int64)
        w = np.zeros((n, 3), dtype=np.float64)
        if self.n == 1:
            w[:, 0] = 1.0
            return idx, w
        dist, near = self.tree.query(q, k=2)
        dist = np.atleast_2d(dist).reshape(n, 2)
        near = np.atleast_2d(near).reshape(n, 2)
        simplex = (self.tri.find_simplex(q) if self.tri is not None else np.full(n, -1)).astype(np.int64)
        inside = (simplex >= 0) & (dist[:, 0] > SNAP)
        outside = ~inside
        if np.any(inside):
            idx[inside] = self.tri.simplices[simplex[inside]]
            w[inside] = _barycentric(self.tri, simplex[inside], q[inside])
        if np.any(outside):
            idx[outside, :2] = near[outside]
            w[outside, :2] = _inverse_distance(dist[outside])
        return idx, w


class Interpolator:
    """Weights over the configurations of ``sampling`` for arbitrary (wi, wo) queries.

    ``weights(wi, wo)`` returns ``(config_indices (N, m), weights (N, m))``:
    ``f(wi, wo) ~= sum_j weights[:, j] * f[config_indices[:, j]]``. ``m`` is 9 for
    (masked) product samplings and 5 for explicit ones; unused slots have
    weight 0 (and a valid index).
    """

    def __init__(self, sampling: AngularSampling):
        if sampling.n_configs < 1:
            raise UsageError("interpolation needs at least one configuration")
        self.sampling = sampling
        self.n_configs = sampling.n_configs
        light = sampling.light_dirs
        view = sampling.view_dirs
        self.points4 = np.concatenate([stereographic(light), stereographic(view)], axis=1)
        self._tree4 = None
        self.table = None
        if sampling.is_product:
            self.kind = "product"
            lt, lp = sampling.light_list()
            vt, vp = sampling.view_list()
            from .sampling import directions_from_angles
            self.light = PlanarInterpolator(directions_from_angles(lt, lp))
            self.view = PlanarInterpolator(directions_from_angles(vt, vp))
            nl, nv = sampling.n_lights, sampling.n_views
            self.table = (np.arange(nv)[None, :] * nl + np.arange(nl)[:, None]).astype(np.int64)  # [l, v]
            self.m = 9
            return
        lu, li = np.unique(np.round(stereographic(light), _DIR_DECIMALS), axis=0, return_inverse=True)
        vu, vi = np.unique(np.round(stereographic(view), _DIR_DECIMALS), axis=0, return_inverse=True)
        li, vi = li.reshape(-1), vi.reshape(-1)
        if len(lu) * len(vu) <= 2 * self.n_configs:
            self.kind = "masked_product"
            # first representative of each distinct direction
            first_l = np.full(len(lu), -1, dtype=np.int64)
            first_v = np.full(len(vu), -1, dtype=np.int64)
            order = np.arange(self.n_configs)[::-1]
            first_l[li[order]] = order
            first_v[vi[order]] = order
            self.light = PlanarInterpolator(light[first_l])
            self.view = PlanarInterpolator(view[first_v])
            table = np.full((len(lu), len(vu)), -1, dtype=np.int64)
            table[li[order], vi[order]] = order  # first configuration of each (l, v) pair wins
            self.table = table
            self.m = 9
            return
        self.kind = "explicit"
        self.m = 5
        self.tri4 = None
        if 6 <= self.n_configs <= MAX_DELAUNAY_4D:
            from scipy.spatial import Delaunay, QhullError  # noqa: PLC0415 (scipy: lazy, see the docstring)

            try:
                self.tri4 = Delaunay(self.points4)
            except (QhullError, ValueError):
                self.tri4 = None

    # -- helpers --------------------------------------------------------------------------------
    @property
    def tree4(self) -> cKDTree:
        if self._tree4 is None:
            from scipy.spatial import cKDTree  # noqa: PLC0415 (scipy: lazy, see the docstring)

            self._tree4 = cKDTree(self.points4)
        return self._tree4

    def _knn4(self, q4: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
        n = q4.shape[0]
        k = min(KNN_4D, self.n_configs)
        idx = np.zeros((n, m), dtype=np.int64)
        w = np.zeros((n, m), dtype=np.float64)
        if self.n_configs == 1:
            w[:, 0] = 1.0
            return idx, w
        dist, near = self.tree4.query(q4, k=k)
        dist = np.asarray(dist).reshape(n, k)
        near = np.asarray(near).reshape(n, k)
        idx[:, :k] = near
        w[:, :k] = _inverse_distance(dist)
        return idx, w

    def weights(self, wi: np.ndarray, wo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        wi = np.asarray(wi, dtype=np.float64).reshape(-1, 3)
        wo = np.asarray(wo, dtype=np.float64).reshape(-1, 3)
        if wi.shape[0] != wo.shape[0]:
            wi, wo = np.broadcast_arrays(wi, wo)
        n = wi.shape[0]
        if self.kind in ("product", "masked_product"):
            il, wl = self.light.weights(wi)
            iv, wv = self.view.weights(wo)
            idx = self.table[il[:, :, None], iv[:, None, :]].reshape(n, 9)
            w = (wl[:, :, None] * wv[:, None, :]).reshape(n, 9)
            missing = idx < 0
            if np.any(missing):
                w = np.where(missing, 0.0, w)
                idx = np.where(missing, 0, idx)
                total = w.sum(axis=1)
                empty = total <= 0.0
                w = w / np.where(empty, 1.0, total)[:, None]
                if np.any(empty):
                    q4 = np.concatenate([stereographic(wi[empty]), stereographic(wo[empty])], axis=1)
                    idx[empty], w[empty] = self._knn4(q4, 9)
            return idx, w
        q4 = np.concatenate([stereographic(wi), stereographic(wo)], axis=1)
        idx, w = self._knn4(q4, 5)
        if self.tri4 is not None:
            simplex = self.tri4.find_simplex(q4).astype(np.int64)
            snapped = w[:, 0] >= 1.0
            inside = (simplex >= 0) & ~snapped
            if np.any(inside):
                idx[inside] = self.tri4.simplices[simplex[inside]]
                w[inside] = _barycentric(self.tri4, simplex[inside], q4[inside])
        return idx, w

    def interpolate(self, values: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        """Interpolate per-configuration values (n_configs, ...) at (wi, wo): (N, ...)."""
        values = np.asarray(values)
        if values.shape[0] != self.n_configs:
            raise UsageError(f"interpolate: values have {values.shape[0]} rows, sampling has {self.n_configs}")
        idx, w = self.weights(wi, wo)
        return np.einsum("nm,nm...->n...", w, values[idx])
