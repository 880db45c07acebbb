"""Patellar facets (:class:`FacetSurface`: second-order graphs over their tangent planes, flat or
curved) and the patellofemoral geometry: groove, facets, patellar ligament and stabilizers
(:class:`PatellofemoralGeometry`, read by :func:`load_patellofemoral`; file format in the
:mod:`knee3d.patellofemoral` docstring).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import numba
import numpy as np

from .toml_io import TomlTable, packaged_file, read_toml
from .trochlea import EXPONENTS, PolarQuarticSurface

# compiled kernels (numba; cached on disk), on scalars and small fixed-size arrays
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

FACETS = ("medial", "lateral")
DEFAULT_FILE = "patellofemoral.toml"  # second-order facets fitted to the patellar cartilage
FLAT_FILE = "patellofemoral-flat.toml"  # Kim's (1998) flat facets
_MAX_FACET_CURVATURE = 1000.0  # 1/m: a facet more curved than a 1 mm radius is a units mistake


# ----------------------------------------------------------------------------------------------
# curved facets: compiled kernel of the second-order facet
@_jit
def facet_into(pw, Ew, k, u, v, y, yu, n, nu):
    """The facet graph at (u, v), in world: y, y_u (3, 2), unit normal n and dn/du (3, 2), written in
    place; returns W = |m|. ``Ew`` columns (e_u, e_v, n0) (orthonormal, right-handed), ``pw`` the facet
    point, ``k`` = (k_uu, k_uv, k_vv):

        h = -(k_uu u^2 + 2 k_uv u v + k_vv v^2)/2,  y = p + u e_u + v e_v + h n0,
        y_u = e_u + h_u n0,  y_v = e_v + h_v n0,  m = y_u x y_v = -h_u e_u - h_v e_v + n0,
        n = m / W,  W = sqrt(1 + h_u^2 + h_v^2),  dn/du_c = (m_c - n (n . m_c)) / W,
        m_u = k_uu e_u + k_uv e_v,  m_v = k_uv e_u + k_vv e_v   (y_cd = -k_cd n0)."""
    h = -0.5 * (k[0] * u * u + 2.0 * k[1] * u * v + k[2] * v * v)
    hu = -(k[0] * u + k[1] * v)
    hv = -(k[1] * u + k[2] * v)
    W = math.sqrt(1.0 + hu * hu + hv * hv)
    nmu = 0.0
    nmv = 0.0
    for a in range(3):
        eu, ev, e3 = Ew[a, 0], Ew[a, 1], Ew[a, 2]
        y[a] = pw[a] + u * eu + v * ev + h * e3
        yu[a, 0] = eu + hu * e3
        yu[a, 1] = ev + hv * e3
        n[a] = (-hu * eu - hv * ev + e3) / W
    for a in range(3):
        nmu += n[a] * (k[0] * Ew[a, 0] + k[1] * Ew[a, 1])
        nmv += n[a] * (k[1] * Ew[a, 0] + k[2] * Ew[a, 1])
    for a in range(3):
        nu[a, 0] = (k[0] * Ew[a, 0] + k[1] * Ew[a, 1] - n[a] * nmu) / W
        nu[a, 1] = (k[1] * Ew[a, 0] + k[2] * Ew[a, 1] - n[a] * nmv) / W
    return W


@_jit
def in_convex_polygon(u, v, pu, pv):
    """(u, v) inside (or on) the counter-clockwise convex polygon (pu, pv)."""
    m = pu.shape[0]
    for i in range(m):
        j = (i + 1) % m
        if (pu[j] - pu[i]) * (v - pv[i]) - (pv[j] - pv[i]) * (u - pu[i]) < 0.0:
            return False
    return True


# ----------------------------------------------------------------------------------------------
# geometry records and loader
@dataclass(frozen=True)
class FacetSurface:
    """A patellar facet in P: a second-order graph over its tangent plane at the facet point p,

        y(u, v) = p + u e_u + v e_v + h(u, v) n0,   h = -(k_uu u^2 + 2 k_uv u v + k_vv v^2) / 2,

    n0 = ``normal`` (outward unit normal at p, from the patella toward the femur), e_u = ``u_axis``
    (unit, in the tangent plane; the files take it mediolateral, toward lateral), e_v = n0 x e_u
    (superior). ``curvatures_per_m`` = (k_uu, k_uv, k_vv) is the second fundamental form at p, convex
    positive (a facet bulging toward the femur); all zero is a plane. ``outline_u_m``/``outline_v_m``:
    the counter-clockwise convex hull, in (u, v), of the cartilage faces the facet was fitted to.
    """

    name: str
    point_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    u_axis: tuple[float, float, float]
    curvatures_per_m: tuple[float, float, float]
    outline_u_m: tuple[float, ...]
    outline_v_m: tuple[float, ...]

    @property
    def flat(self) -> bool:
        return not any(self.curvatures_per_m)

    @cached_property
    def frame(self) -> np.ndarray:
        """(3, 3) columns e_u, e_v, n0 in P."""
        n0, eu = np.asarray(self.normal, float), np.asarray(self.u_axis, float)
        return np.stack([eu, np.cross(n0, eu), n0], axis=1)

    @property
    def curvature_tensor(self) -> np.ndarray:
        """[[k_uu, k_uv], [k_uv, k_vv]] (1/m, convex positive)."""
        a, b, c = self.curvatures_per_m
        return np.array([[a, b], [b, c]])

    def principal_curvatures(self):
        """Principal curvatures k1 <= k2 (1/m) at the facet point and their unit directions in P."""
        k, V = np.linalg.eigh(self.curvature_tensor)
        d = self.frame[:, :2] @ V
        return k, d[:, 0], d[:, 1]

    def height(self, u, v):
        a, b, c = self.curvatures_per_m
        u, v = np.asarray(u, float), np.asarray(v, float)
        return -0.5 * (a * u * u + 2.0 * b * u * v + c * v * v)

    def point(self, u, v):
        """y(u, v) in P (..., 3)."""
        u, v = np.asarray(u, float), np.asarray(v, float)
        E = self.frame
        return (np.asarray(self.point_m) + u[..., None] * E[:, 0] + v[..., None] * E[:, 1]
                + self.height(u, v)[..., None] * E[:, 2])

    def point_derivatives(self, u, v):
        """y (..., 3) and the tangents [y_u, y_v] (..., 3, 2) in P: y_u = e_u + h_u n0, y_v = e_v + h_v n0."""
        a, b, c = self.curvatures_per_m
        u, v = np.asarray(u, float), np.asarray(v, float)
        E = self.frame
        hu, hv = -(a * u + b * v), -(b * u + c * v)
        t = np.stack([E[:, 0] + hu[..., None] * E[:, 2], E[:, 1] + hv[..., None] * E[:, 2]], axis=-1)
        return self.point(u, v), t

    def normal_at(self, u, v):
        """Outward unit normal (-h_u e_u - h_v e_v + n0) / W at (u, v), in P."""
        a, b, c = self.curvatures_per_m
        u, v = np.asarray(u, float), np.asarray(v, float)
        E = self.frame
        m = (a * u + b * v)[..., None] * E[:, 0] + (b * u + c * v)[..., None] * E[:, 1] + E[:, 2]
        return m / np.linalg.norm(m, axis=-1, keepdims=True)

    def coordinates(self, y):
        """(u, v) of the facet point whose tangent-plane projection is y (P): (y - p) . e_u, (y - p) . e_v."""
        d = np.asarray(y, float) - np.asarray(self.point_m)
        return d @ self.frame[:, 0], d @ self.frame[:, 1]

    def contains(self, u, v):
        """True where (u, v) lies inside the fitted outline."""
        pu, pv = np.asarray(self.outline_u_m), np.asarray(self.outline_v_m)
        u, v = np.asarray(u, float), np.asarray(v, float)
        du, dv = np.roll(pu, -1) - pu, np.roll(pv, -1) - pv
        side = du * (v[..., None] - pv) - dv * (u[..., None] - pu)
        return np.all(side >= 0.0, axis=-1)


@dataclass(frozen=True)
class PatellarLigament:
    """Patellar apex (P) to tibial tuberosity (T): means of the Lenhart 2015 PT strand
    attachments; ``slack_length_mean_m`` is the mean strand slack length and
    ``length_zero_pose_m`` the distance between the mean attachments at the zero pose."""

    patella_point_m: tuple[float, float, float]
    tibia_point_m: tuple[float, float, float]
    slack_length_mean_m: float
    length_zero_pose_m: float


@dataclass(frozen=True)
class PatellarStabilizer:
    """A lumped patellofemoral ligament (femur -> patella), Blankevoort (1991) law.

    stiffness: N per unit strain (sum of the strands); reference_strain at the zero pose
    (k-weighted strand mean); reference_length_m: length between the mean points there."""

    name: str
    femur_point_m: tuple[float, float, float]
    patella_point_m: tuple[float, float, float]
    stiffness: float
    reference_strain: float
    reference_length_m: float

    @property
    def slack_length_m(self) -> float:
        """L0 = L_ref / (1 + eps_ref)."""
        return self.reference_length_m / (1.0 + self.reference_strain)


@dataclass(frozen=True)
class PatellofemoralGeometry:
    """Everything of ``patellofemoral.toml``; ``grooves`` and ``facets`` ordered (medial, lateral)."""

    femoral_cartilage_thickness_m: float
    grooves: tuple[PolarQuarticSurface, PolarQuarticSurface]
    facets: tuple[FacetSurface, FacetSurface]
    patellar_ligament: PatellarLigament
    stabilizers: tuple[PatellarStabilizer, PatellarStabilizer]
    source: str

    def groove(self, name: str) -> PolarQuarticSurface:
        return self.grooves[FACETS.index(name)]

    def facet(self, name: str) -> FacetSurface:
        return self.facets[FACETS.index(name)]

    @property
    def interfacet_angle_rad(self) -> float:
        """Angle between the facets' tangent planes at their points (at the ridge for planes): pi - angle
        between the normals."""
        n1, n2 = (np.asarray(f.normal) for f in self.facets)
        return math.pi - math.acos(float(np.clip(n1 @ n2, -1, 1)))


def default_patellofemoral_path() -> Path:
    """The packaged default: second-order facets fitted to the patellar cartilage (docs/patellofemoral.md
    says why they are the default)."""
    return Path(str(resources.files("knee3d") / "data" / DEFAULT_FILE))


def flat_patellofemoral_path() -> Path:
    """The packaged geometry with Kim's (1998) flat facets (same groove, stabilizers and patellar
    ligament as the default)."""
    return Path(str(resources.files("knee3d") / "data" / FLAT_FILE))


def load_patellofemoral(path: str | Path | None = None) -> PatellofemoralGeometry:
    """Read and validate a patellofemoral geometry file (default: the packaged one).

    Raises ParameterError naming the field and the file for a missing or unknown key, a
    non-finite number, a list of the wrong length, a non-unit normal or facet axis, a facet axis
    off the tangent plane, an implausible facet curvature, a facet outline that is not a convex
    counter-clockwise polygon around the facet point, or an empty range."""
    path = packaged_file(path) if path is not None else default_patellofemoral_path()
    where = str(path)
    _, raw = read_toml(path, "patellofemoral file")
    top = TomlTable(raw, "patellofemoral", where)

    g = top.table("groove")
    thickness = g.number("femoral_cartilage_thickness_m")
    if not 0.0 <= thickness < 0.01:
        raise g.error("femoral_cartilage_thickness_m", f"must lie in [0, 0.01) m, got {thickness}")
    axis = g.vector("axis_point_m", 2)
    grooves = []
    for name in FACETS:
        t = g.table(name)
        theta_range = t.vector("theta_range_rad", 2)
        z_range = t.vector("z_range_m", 2)
        for key, r in (("theta_range_rad", theta_range), ("z_range_m", z_range)):
            if not r[0] < r[1]:
                raise t.error(key, f"must be increasing, got {list(r)}")
        st = t.vector("support_theta_rad", len(t.raw.get("support_theta_rad", ())) or 1)
        if len(st) < 2 or not all(a < b for a, b in zip(st[:-1], st[1:])):
            raise t.error("support_theta_rad", "must hold at least 2 increasing angles")
        zlo, zhi = t.vector("support_z_min_m", len(st)), t.vector("support_z_max_m", len(st))
        surf = PolarQuarticSurface(name, axis, t.number("theta_center_rad"), t.number("theta_scale_rad", positive=True),
                                   t.number("z_center_m"), t.number("z_scale_m", positive=True),
                                   t.vector("coefficients_m", len(EXPONENTS)), theta_range, z_range, st, zlo, zhi)
        t.number("rms_m")  # fit report, kept in the file for the reader
        t.number("max_abs_error_m")
        t.done()
        grooves.append(surf)
    g.done()

    f = top.table("facets")
    facets = []
    for name in FACETS:
        t = f.table(name)
        normal = t.vector("normal", 3)
        if abs(math.hypot(*normal) - 1.0) > 1e-6:
            raise t.error("normal", f"must be a unit vector, |n| = {math.hypot(*normal)}")
        u_axis = t.vector("u_axis", 3)
        if abs(math.hypot(*u_axis) - 1.0) > 1e-6:
            raise t.error("u_axis", f"must be a unit vector, |e_u| = {math.hypot(*u_axis)}")
        if abs(float(np.dot(u_axis, normal))) > 1e-6:
            raise t.error("u_axis", f"must lie in the tangent plane (normal to n), e_u . n = {np.dot(u_axis, normal):.3g}")
        curv = t.vector("curvatures_per_m", 3)
        if max(abs(c) for c in curv) > _MAX_FACET_CURVATURE:
            raise t.error("curvatures_per_m", f"must lie within +-{_MAX_FACET_CURVATURE:g} 1/m (radius >= "
                         f"{1e3 / _MAX_FACET_CURVATURE:g} mm), got {list(curv)}")
        m = len(t.raw.get("outline_u_m", ()))
        ou = t.vector("outline_u_m", max(m, 3))
        ov = t.vector("outline_v_m", len(ou))
        cr = [(ou[(i + 1) % m] - ou[i]) * (ov[(i + 2) % m] - ov[(i + 1) % m])
              - (ov[(i + 1) % m] - ov[i]) * (ou[(i + 2) % m] - ou[(i + 1) % m]) for i in range(m)]
        if min(cr) <= 0:
            raise t.error("outline_u_m", "outline must be a counter-clockwise convex polygon")
        facet = FacetSurface(name, t.vector("point_m", 3), normal, u_axis, curv, ou, ov)
        if not facet.contains(0.0, 0.0):
            raise t.error("outline_u_m", "outline must contain the facet point (u = v = 0)")
        t.number("rms_m")  # fit report, kept in the file for the reader
        t.number("max_abs_error_m")
        t.done()
        facets.append(facet)
    f.number("interfacet_angle_deg")
    f.done()

    t = top.table("patellar_ligament")
    lig = PatellarLigament(t.vector("patella_point_m", 3), t.vector("tibia_point_m", 3),
                           t.number("slack_length_mean_m", positive=True),
                           t.number("length_zero_pose_m", positive=True))
    t.done()

    s = top.table("stabilizers")
    stabs = []
    for name in ("mPFL", "lPFL"):
        t = s.table(name)
        stabs.append(PatellarStabilizer(name, t.vector("femur_point_m", 3), t.vector("patella_point_m", 3),
                                        t.number("stiffness", positive=True), t.number("reference_strain"),
                                        t.number("reference_length_m", positive=True)))
        if not stabs[-1].reference_strain > -1.0:
            raise t.error("reference_strain", f"must exceed -1, got {stabs[-1].reference_strain}")
        t.done()
    s.done()
    top.done()
    geo = PatellofemoralGeometry(thickness, tuple(grooves), tuple(facets), lig, tuple(stabs), where)
    angle = math.degrees(geo.interfacet_angle_rad)
    if abs(angle - raw["facets"]["interfacet_angle_deg"]) > 1e-3:
        raise f.error("interfacet_angle_deg", f"says {raw['facets']['interfacet_angle_deg']} deg but the normals "
                     f"make {angle:.4f} deg")
    return geo
