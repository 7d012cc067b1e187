"""MERL ``.binary`` isotropic BRDFs as spatially uniform BTFs (btf-formats.md section 3).

Layout (little-endian): ``i32 dims[3] = (90, 90, 180)`` (theta_h, theta_d,
phi_d bins), then ``f64[3 * 90 * 90 * 180]``, one plane per channel (R, G, B).
Index ``i = iphi_d + 180 * itheta_d + 180 * 90 * itheta_h`` with the
non-linear ``itheta_h = floor(sqrt(theta_h / (pi/2)) * 90)``, linear
``itheta_d = floor(theta_d / (pi/2) * 90)`` and ``iphi_d = floor(phi_d / pi * 180)``
after adding pi to a negative phi_d (reciprocity); indices are clamped.
Channels are scaled by 1/1500, 1.15/1500 and 1.66/1500.

Values are BRDF values (cosine NOT included). Negative entries mean "not
measured": they read as 0 and their count is reported in
``info.extra["unmeasured"]``. A light or view direction at or below the
horizon (theta >= 90 degrees) gives 0. Lookups are nearest-bin, as in MERL's
own reader (no interpolation).

The dataset is spatially uniform: every texel of the requested ``height`` x
``width`` grid holds the same ABRDF. The default sampling is ``DEFAULT_SAMPLING``
(``ubo2014:every=4``: every 4th UBO2014 dome direction for lights and views,
38 x 38 = 1,444 configurations), small enough to train on quickly.
"""

from __future__ import annotations

import os
import pathlib

import numpy as np

from ..core.dataset import Dataset, DatasetInfo
from ..core.errors import BTFFormatError
from ..core.sampling import AngularSampling, parse_spec

DIMS = (90, 90, 180)
N_BINS = DIMS[0] * DIMS[1] * DIMS[2]
FILE_SIZE = 12 + 8 * 3 * N_BINS
SCALE = (1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0)
DEFAULT_SAMPLING = "ubo2014:every=4"


def _rotate(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (N, 3) about unit ``axis`` (3,) by ``angle`` (N,) (Rodrigues)."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    dot = (v @ axis)[:, None]
    return v * c + axis[None, :] * dot * (1.0 - c) + np.cross(axis[None, :], v) * s


def half_diff_angles(wi: np.ndarray, wo: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rusinkiewicz (theta_h, theta_d, phi_d) of direction pairs (N, 3) in the tangent frame (z = normal)."""
    wi = np.asarray(wi, dtype=np.float64).reshape(-1, 3)
    wo = np.asarray(wo, dtype=np.float64).reshape(-1, 3)
    h = wi + wo
    norm = np.linalg.norm(h, axis=1, keepdims=True)
    h = h / np.where(norm > 0, norm, 1.0)
    theta_h = np.arccos(np.clip(h[:, 2], -1.0, 1.0))
    phi_h = np.arctan2(h[:, 1], h[:, 0])
    d = _rotate(wi, np.array([0.0, 0.0, 1.0]), -phi_h)
    d = _rotate(d, np.array([0.0, 1.0, 0.0]), -theta_h)
    theta_d = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
    phi_d = np.arctan2(d[:, 1], d[:, 0])
    return theta_h, theta_d, phi_d


def merl_index(theta_h: np.ndarray, theta_d: np.ndarray, phi_d: np.ndarray) -> np.ndarray:
    """Flat MERL table index of half/difference angles (radians), clamped to the table."""
    th = np.asarray(theta_h, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ith = np.floor(np.sqrt(np.clip(th, 0.0, None) / (np.pi / 2)) * DIMS[0])
    ith = np.where(th > 0, ith, 0)
    itd = np.floor(np.asarray(theta_d, dtype=np.float64) / (np.pi / 2) * DIMS[1])
    pd = np.asarray(phi_d, dtype=np.float64)
    pd = np.where(pd < 0, pd + np.pi, pd)
    ipd = np.floor(pd / np.pi * DIMS[2])
    ith = np.clip(ith, 0, DIMS[0] - 1).astype(np.int64)
    itd = np.clip(itd, 0, DIMS[1] - 1).astype(np.int64)
    ipd = np.clip(ipd, 0, DIMS[2] - 1).astype(np.int64)
    return ipd + DIMS[2] * itd + DIMS[2] * DIMS[1] * ith


def merl_lookup(table: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """BRDF values (N, 3) of a scaled table (3, N_BINS) at light ``wi`` and view ``wo`` (N, 3).

    Pairs with either direction at or below the horizon give 0.
    """
    wi = np.asarray(wi, dtype=np.float64).reshape(-1, 3)
    wo = np.asarray(wo, dtype=np.float64).reshape(-1, 3)
    idx = merl_index(*half_diff_angles(wi, wo))
    out = table[:, idx].T.astype(np.float32)
    below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
    out[below] = 0.0
    return out


def load_merl_table(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """The scaled table float32 (3, N_BINS) with unmeasured entries set to 0, and their count."""
    p = pathlib.Path(path)
    try:
        size = p.stat().st_size
    except FileNotFoundError:
        raise BTFFormatError(p, "no such MERL file") from None
    except OSError as exc:
        raise BTFFormatError(p, f"cannot read: {exc.strerror or exc}") from None
    if size < 12:
        raise BTFFormatError(p, f"file is {size} bytes, too short for a MERL header (expected {FILE_SIZE})")
    try:
        with open(p, "rb") as f:
            dims = tuple(int(d) for d in np.frombuffer(f.read(12), dtype="<i4"))
            if dims != DIMS:
                raise BTFFormatError(p, f"MERL dims are {dims}, expected {DIMS} (not a MERL isotropic BRDF?)")
            if size != FILE_SIZE:
                raise BTFFormatError(p, f"file is {size} bytes, expected exactly {FILE_SIZE} for dims {DIMS} "
                                        "(truncated or padded)")
            raw = np.fromfile(f, dtype="<f8", count=3 * N_BINS)
    except OSError as exc:
        raise BTFFormatError(p, f"cannot read: {exc.strerror or exc}") from None
    if raw.size != 3 * N_BINS:
        raise BTFFormatError(p, f"truncated: read {raw.size} of {3 * N_BINS} values")
    raw = raw.reshape(3, N_BINS)
    bad = int(np.count_nonzero(~np.isfinite(raw)))
    if bad:
        raise BTFFormatError(p, f"table holds {bad} non-finite values (NaN or Inf)")
    negative = raw < 0
    n_unmeasured = int(np.count_nonzero(negative))
    table = np.where(negative, 0.0, raw) * np.asarray(SCALE)[:, None]
    return table.astype(np.float32), n_unmeasured


class MerlDataset(Dataset):
    """A spatially uniform BTF from a MERL BRDF table: every texel the same ABRDF."""

    def __init__(self, table: np.ndarray, height: int, width: int, sampling: AngularSampling,
                 info: DatasetInfo):
        super().__init__(height, width, sampling, info)
        self.table = table
        self._abrdf: np.ndarray | None = None

    def brdf(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        """BRDF values at arbitrary direction pairs (N, 3) -> (N, 3)."""
        return merl_lookup(self.table, wi, wo)

    def _config_values(self) -> np.ndarray:
        if self._abrdf is None:
            self._abrdf = merl_lookup(self.table, self.sampling.light_dirs, self.sampling.view_dirs)
            self._abrdf.setflags(write=False)
        return self._abrdf

    def _gather(self, ty, tx, configs):
        cfg = np.asarray(configs, dtype=np.int64).reshape(-1)
        return self._config_values()[cfg]

    def _block(self, y, x, h, w, configs):
        vals = self._config_values()[np.asarray(configs, dtype=np.int64).reshape(-1)]
        return np.broadcast_to(vals[None, None], (h, w, vals.shape[0], 3))


def read_merl(path: str | os.PathLike, height: int = 1, width: int = 1,
              sampling: AngularSampling | str | None = None, **_ignored) -> MerlDataset:
    """Open a MERL ``.binary`` BRDF as an ``height`` x ``width`` uniform BTF at ``sampling``.

    ``sampling`` is an ``AngularSampling``, a sampling spec string
    (``sampling.parse_spec``) or None for ``DEFAULT_SAMPLING``.
    """
    p = pathlib.Path(path)
    table, n_unmeasured = load_merl_table(p)
    if sampling is None:
        sampling = parse_spec(DEFAULT_SAMPLING)
    elif isinstance(sampling, str):
        sampling = parse_spec(sampling)
    elif not isinstance(sampling, AngularSampling):
        raise BTFFormatError(p, f"sampling must be an AngularSampling or a spec string, got {type(sampling).__name__}")
    info = DatasetInfo(cosine_included=False, texel_size_mm=None, source=f"MERL BRDF {p}",
                       extra={"format": "MERL binary", "unmeasured": n_unmeasured,
                              "unmeasured_fraction": n_unmeasured / (3 * N_BINS), "merl_dims": list(DIMS)})
    return MerlDataset(table, height, width, sampling, info)
