"""Angular sampling: which (light, view) direction pairs a BTF holds.

Angles are stored in radians; directions are unit vectors in the tangent frame,
``(cos(phi) sin(theta), sin(phi) sin(theta), cos(theta))``.

A sampling is either a *product* of a light list and a view list (configuration
index ``v * n_lights + l``, the Bonn layout) or an explicit list of
configurations (irregular gonioreflectometer captures).
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

from .errors import UsageError

# UBO2014 dome 1: (theta in degrees, number of azimuths, azimuth offset in degrees).
UBO2014_RINGS: tuple[tuple[float, int, float], ...] = (
    (0.0, 1, 0.0),
    (11.0, 6, 15.0),
    (23.5, 12, 0.0),
    (30.0, 12, 15.0),
    (37.5, 12, 0.0),
    (45.0, 18, 0.0),
    (52.5, 18, 7.5),
    (60.0, 24, 0.0),
    (67.5, 24, 7.5),
    (75.0, 24, 0.0),
)


def directions_from_angles(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    theta = np.asarray(theta, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
    s = np.sin(theta)
    return np.stack([np.cos(phi) * s, np.sin(phi) * s, np.cos(theta)], axis=-1)


def angles_from_directions(dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dirs = np.asarray(dirs, dtype=np.float64)
    theta = np.arccos(np.clip(dirs[..., 2], -1.0, 1.0))
    phi = np.arctan2(dirs[..., 1], dirs[..., 0])
    return theta, phi


def wrap_phi(phi: np.ndarray) -> np.ndarray:
    """Wrap azimuths to (-pi, pi]."""
    phi = np.asarray(phi, dtype=np.float64)
    wrapped = np.mod(phi + np.pi, 2 * np.pi) - np.pi
    return np.where(wrapped == -np.pi, np.pi, wrapped)


def ubo2014_angles() -> tuple[np.ndarray, np.ndarray]:
    """The 151 UBO2014 dome-1 directions (theta, phi) in radians, generated from the ring table.

    Azimuths run from the ring offset in steps of 360/n and are wrapped to
    [-180, 180) degrees, matching the order of the published direction list.
    """
    thetas, phis = [], []
    for theta_deg, count, offset in UBO2014_RINGS:
        for j in range(count):
            phi_deg = offset + j * 360.0 / count
            phi_deg = (phi_deg + 180.0) % 360.0 - 180.0
            thetas.append(theta_deg)
            phis.append(phi_deg)
    return np.radians(thetas), np.radians(phis)


@dataclasses.dataclass(frozen=True)
class AngularSampling:
    """Configurations of a BTF: per configuration a light and a view direction.

    ``light_theta`` .. ``view_phi`` have one entry per configuration.
    ``n_lights``/``n_views`` are set when the sampling is a product (Bonn order,
    index ``v * n_lights + l``); then ``light_list``/``view_list`` hold the lists.
    """

    light_theta: np.ndarray
    light_phi: np.ndarray
    view_theta: np.ndarray
    view_phi: np.ndarray
    n_lights: int | None = None
    n_views: int | None = None
    name: str = "explicit"

    def __post_init__(self) -> None:
        arrays = [np.asarray(a, dtype=np.float64).reshape(-1) for a in
                  (self.light_theta, self.light_phi, self.view_theta, self.view_phi)]
        n = arrays[0].size
        if any(a.size != n for a in arrays):
            raise UsageError("angular sampling: the four angle arrays differ in length")
        for a in arrays:
            a.setflags(write=False)
        object.__setattr__(self, "light_theta", arrays[0])
        object.__setattr__(self, "light_phi", arrays[1])
        object.__setattr__(self, "view_theta", arrays[2])
        object.__setattr__(self, "view_phi", arrays[3])
        if (self.n_lights is None) != (self.n_views is None):
            raise UsageError("angular sampling: n_lights and n_views go together")
        if self.n_lights is not None and self.n_lights * self.n_views != n:
            raise UsageError("angular sampling: n_lights * n_views != number of configurations")

    # -- construction -------------------------------------------------------------------
    @classmethod
    def product(cls, light_theta, light_phi, view_theta, view_phi, name: str = "product") -> AngularSampling:
        """All pairs of a light list and a view list, index ``v * n_lights + l``."""
        lt = np.asarray(light_theta, dtype=np.float64).reshape(-1)
        lp = np.asarray(light_phi, dtype=np.float64).reshape(-1)
        vt = np.asarray(view_theta, dtype=np.float64).reshape(-1)
        vp = np.asarray(view_phi, dtype=np.float64).reshape(-1)
        if lt.size != lp.size or vt.size != vp.size:
            raise UsageError("angular sampling: theta and phi lists differ in length")
        nl, nv = lt.size, vt.size
        return cls(np.tile(lt, nv), np.tile(lp, nv), np.repeat(vt, nl), np.repeat(vp, nl),
                   n_lights=nl, n_views=nv, name=name)

    @classmethod
    def explicit_degrees(cls, rows, name: str = "explicit") -> AngularSampling:
        """From rows of (theta_l, phi_l, theta_v, phi_v) in degrees."""
        a = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
        return cls(*np.radians(a).T, name=name)

    @classmethod
    def ubo2014(cls) -> AngularSampling:
        """UBO2014 151 x 151 (22,801 configurations)."""
        t, p = ubo2014_angles()
        return cls.product(t, p, t, p, name="ubo2014")

    @classmethod
    def sparse_irregular(cls, n: int = 1508, seed: int = 0, max_theta_deg: float = 80.0) -> AngularSampling:
        """An irregular capture like the seed paper's gonioreflectometer (about 1,500 pairs).

        Light and view are drawn independently, uniformly in solid angle over the
        hemisphere up to ``max_theta_deg``, with a fixed seed.
        """
        rng = np.random.default_rng(seed)
        cmax = np.cos(np.radians(max_theta_deg))
        ct = rng.uniform(cmax, 1.0, size=(2, n))
        ph = rng.uniform(-np.pi, np.pi, size=(2, n))
        th = np.arccos(ct)
        return cls(th[0], ph[0], th[1], ph[1], name=f"sparse{n}")

    # -- queries --------------------------------------------------------------------------
    @property
    def n_configs(self) -> int:
        return int(self.light_theta.size)

    @property
    def is_product(self) -> bool:
        return self.n_lights is not None

    @property
    def light_dirs(self) -> np.ndarray:
        return directions_from_angles(self.light_theta, self.light_phi)

    @property
    def view_dirs(self) -> np.ndarray:
        return directions_from_angles(self.view_theta, self.view_phi)

    def light_list(self) -> tuple[np.ndarray, np.ndarray]:
        """(theta, phi) of the distinct lights of a product sampling."""
        self._require_product()
        return self.light_theta[: self.n_lights], self.light_phi[: self.n_lights]

    def view_list(self) -> tuple[np.ndarray, np.ndarray]:
        """(theta, phi) of the distinct views of a product sampling."""
        self._require_product()
        return self.view_theta[:: self.n_lights], self.view_phi[:: self.n_lights]

    def _require_product(self) -> None:
        if not self.is_product:
            raise UsageError(f"angular sampling '{self.name}' is not a product of light and view lists")

    def subset(self, indices) -> AngularSampling:
        """The configurations at ``indices`` (an explicit sampling, order kept)."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_configs):
            raise UsageError(f"angular sampling subset: index out of range 0..{self.n_configs - 1}")
        return AngularSampling(self.light_theta[idx], self.light_phi[idx], self.view_theta[idx],
                               self.view_phi[idx], name=f"{self.name}[subset {idx.size}]")

    def degrees(self) -> np.ndarray:
        """(n_configs, 4) array of (theta_l, phi_l, theta_v, phi_v) in degrees."""
        return np.degrees(np.stack([self.light_theta, self.light_phi, self.view_theta, self.view_phi], axis=1))

    def to_json(self) -> dict:
        if self.is_product:
            lt, lp = self.light_list()
            vt, vp = self.view_list()
            return {"kind": "product", "name": self.name,
                    "lights_deg": np.degrees(np.stack([lt, lp], 1)).round(6).tolist(),
                    "views_deg": np.degrees(np.stack([vt, vp], 1)).round(6).tolist()}
        return {"kind": "explicit", "name": self.name, "configs_deg": self.degrees().round(6).tolist()}

    @classmethod
    def from_json(cls, d: dict) -> AngularSampling:
        try:
            if d["kind"] == "product":
                lights = np.radians(np.asarray(d["lights_deg"], dtype=np.float64).reshape(-1, 2))
                views = np.radians(np.asarray(d["views_deg"], dtype=np.float64).reshape(-1, 2))
                return cls.product(lights[:, 0], lights[:, 1], views[:, 0], views[:, 1], name=d.get("name", "product"))
            if d["kind"] == "explicit":
                return cls.explicit_degrees(d["configs_deg"], name=d.get("name", "explicit"))
        except (KeyError, TypeError, ValueError) as exc:
            raise UsageError(f"angular sampling JSON is malformed: {exc}") from None
        raise UsageError(f"angular sampling JSON: unknown kind {d.get('kind')!r}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, AngularSampling):
            return NotImplemented
        return (self.n_configs == other.n_configs and self.n_lights == other.n_lights
                and all(np.allclose(a, b, atol=1e-6) for a, b in
                        ((self.light_theta, other.light_theta), (self.view_theta, other.view_theta),
                         (np.cos(self.light_phi), np.cos(other.light_phi)),
                         (np.sin(self.light_phi), np.sin(other.light_phi)),
                         (np.cos(self.view_phi), np.cos(other.view_phi)),
                         (np.sin(self.view_phi), np.sin(other.view_phi)))))

    __hash__ = None  # type: ignore[assignment]


_SPEC_HELP = ("sampling spec: 'ubo2014', 'ubo2014:every=N' (every N-th light and view direction), "
              "'sparse[:N[:SEED]]', 'grid:NL,NV' (product of two Fibonacci-like hemisphere lists), "
              "or 'list:FILE.csv' (rows theta_l,phi_l,theta_v,phi_v in degrees)")


def hemisphere_spiral(n: int, max_theta_deg: float = 80.0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` well-spread directions (golden-angle spiral, equal solid angle) up to ``max_theta_deg``."""
    if n < 1:
        raise UsageError("sampling: a direction list needs at least one direction")
    i = np.arange(n) + 0.5
    cmax = np.cos(np.radians(max_theta_deg))
    cos_t = 1.0 - (1.0 - cmax) * i / n
    phi = wrap_phi(i * np.pi * (3.0 - np.sqrt(5.0)))
    return np.arccos(cos_t), phi


def parse_spec(spec: str) -> AngularSampling:
    """Parse a CLI sampling spec (see ``_SPEC_HELP``)."""
    spec = spec.strip()
    if spec == "ubo2014":
        return AngularSampling.ubo2014()
    m = re.fullmatch(r"ubo2014:every=(\d+)", spec)
    if m:
        step = int(m.group(1))
        if step < 1:
            raise UsageError(f"sampling spec {spec!r}: every must be >= 1")
        t, p = ubo2014_angles()
        return AngularSampling.product(t[::step], p[::step], t[::step], p[::step], name=spec)
    m = re.fullmatch(r"sparse(?::(\d+))?(?::(\d+))?", spec)
    if m:
        n = int(m.group(1) or 1508)
        if n < 1:
            raise UsageError(f"sampling spec {spec!r}: need at least one configuration")
        return AngularSampling.sparse_irregular(n, seed=int(m.group(2) or 0))
    m = re.fullmatch(r"grid:(\d+),(\d+)", spec)
    if m:
        lt, lp = hemisphere_spiral(int(m.group(1)))
        vt, vp = hemisphere_spiral(int(m.group(2)))
        return AngularSampling.product(lt, lp, vt, vp, name=spec)
    m = re.fullmatch(r"list:(.+)", spec)
    if m:
        path = m.group(1)
        try:
            rows = np.loadtxt(path, delimiter=",", ndmin=2, comments="#")
        except (OSError, ValueError) as exc:
            raise UsageError(f"{path}: cannot read configuration list: {exc}") from None
        if rows.shape[1] != 4:
            raise UsageError(f"{path}: expected 4 columns theta_l,phi_l,theta_v,phi_v, got {rows.shape[1]}")
        return AngularSampling.explicit_degrees(rows, name=f"list:{path}")
    raise UsageError(f"unknown {_SPEC_HELP}; got {spec!r}")
