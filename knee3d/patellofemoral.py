"""Patellofemoral geometry and the rigid patellofemoral contact (a force-element module).

Geometry (packaged in ``knee3d/data/patellofemoral.toml``, fitted by
``docs/scripts/fit_patellofemoral.py`` to the Lenhart et al. 2015 meshes; see
``docs/patellofemoral.md``):

* **Femoral groove**, medial and lateral portions, each a fourth-order polynomial surface in
  cylindrical coordinates about an axis parallel to z_F through (x_c, y_c):

      rho = P4(theta, z),  rho = |(x - x_c, y - y_c)|,  theta = atan2(-(y - y_c), x - x_c),

  theta = 0 anterior, increasing toward distal (the sense of knee flexion), and
  P4 = sum_{i+j<=4} c_ij s^i w^j with s = (theta - theta_0)/theta_s, w = (z - z_0)/z_s. As an
  implicit surface f(x) = rho - P4(theta, z) (f > 0 outside the bone), with analytic value,
  gradient and Hessian; as a parametric surface x(theta, z) = (x_c + P4 cos theta,
  y_c - P4 sin theta, z). A polar graph covers the trochlea and the distal condyles in one
  single-valued patch, which a graph x = P(y, z) cannot.
* **Patellar facets**: two planes in P (point, outward unit normal pointing from the patella
  toward the femur) meeting at a ridge at 130 deg (Kim 1998).
* **Patellar ligament** (apex in P, tibial tuberosity in T) and two soft patellofemoral
  stabilizers (mPFL, lPFL, femur -> patella), lumped from the Lenhart 2015 strands.

Contact (rigid, unilateral): for each facet with world normal n and plane point p, the groove
point x is where the groove's outward normal is -n, i.e. the stationary point of n.x on the
groove. Kim's conditions (1998, eqs. 1-3) t_a . n_b = 0 (with t_a = dx/dtheta, dx/dz) are
solved by safeguarded Newton on (theta, z); t_a . R_ab = 0 holds by taking the facet point as
the projection y = x - g n. The gap is

    g = n . (x - p)      (negative = penetration),

its exact gradient (envelope theorem, n . dx = 0 on the surface) is
dg/dq = -J^T [n; x x n], so a normal force lambda >= 0 on the patella (-lambda n at x) has the
generalized force lambda dg/dq. The Hessian d2g/dq2 adds the motion of x from the implicit
function theorem on the contact conditions.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

import numpy as np

from .errors import ContactError, ParameterError
from .kinematics import KinematicState, cross

FACETS = ("medial", "lateral")
DEFAULT_FILE = "patellofemoral.toml"

# exponents (i of s = scaled theta, j of w = scaled z) of the 15 terms of P4, in file order:
# by total degree d = 0..4, then i = d..0
EXPONENTS = np.array([(i, d - i) for d in range(5) for i in range(d, -1, -1)])

_TOL_TANGENT = 1e-12  # |t . n| / |t| at convergence
_MAX_STEP_THETA = 0.15  # rad per Newton step
_MAX_STEP_Z = 0.004  # m per Newton step


# ----------------------------------------------------------------------------------------------
# surfaces
@dataclass(frozen=True)
class PolarQuarticSurface:
    """Groove portion rho = P4(theta, z) about the axis (x_c, y_c) parallel to z (see module doc).

    ``theta_range_rad`` and ``z_range_m`` bound the fitted data and ``support_*`` give its z
    extent in theta bins (the surface is defined beyond them, but only fitted inside).
    """

    name: str
    axis_point_m: tuple[float, float]
    theta_center_rad: float
    theta_scale_rad: float
    z_center_m: float
    z_scale_m: float
    coefficients_m: tuple[float, ...]
    theta_range_rad: tuple[float, float]
    z_range_m: tuple[float, float]
    support_theta_rad: tuple[float, ...]
    support_z_min_m: tuple[float, ...]
    support_z_max_m: tuple[float, ...]

    # -- the polynomial and its partial derivatives in (theta, z) -----------------------------
    def profile(self, theta, z):
        """P, (P_theta, P_z), (P_tt, P_tz, P_zz) at arrays theta, z (SI)."""
        theta, z = np.asarray(theta, float), np.asarray(z, float)
        s = (theta - self.theta_center_rad) / self.theta_scale_rad
        w = (z - self.z_center_m) / self.z_scale_m
        c = np.asarray(self.coefficients_m, float)
        pw_s = [np.ones_like(s), s, s * s, s**3, s**4]
        pw_w = [np.ones_like(w), w, w * w, w**3, w**4]
        zero = np.zeros_like(s)
        P = Ps = Pw = Pss = Psw = Pww = zero
        for (i, j), cij in zip(EXPONENTS, c):
            P = P + cij * pw_s[i] * pw_w[j]
            if i >= 1:
                Ps = Ps + cij * i * pw_s[i - 1] * pw_w[j]
            if j >= 1:
                Pw = Pw + cij * j * pw_s[i] * pw_w[j - 1]
            if i >= 2:
                Pss = Pss + cij * i * (i - 1) * pw_s[i - 2] * pw_w[j]
            if i >= 1 and j >= 1:
                Psw = Psw + cij * i * j * pw_s[i - 1] * pw_w[j - 1]
            if j >= 2:
                Pww = Pww + cij * j * (j - 1) * pw_s[i] * pw_w[j - 2]
        a, b = 1.0 / self.theta_scale_rad, 1.0 / self.z_scale_m
        return P, (Ps * a, Pw * b), (Pss * a * a, Psw * a * b, Pww * b * b)

    # -- cylindrical coordinates --------------------------------------------------------------
    def coordinates(self, x):
        """(theta, z, rho) of points x (..., 3)."""
        x = np.asarray(x, float)
        dx, dy = x[..., 0] - self.axis_point_m[0], x[..., 1] - self.axis_point_m[1]
        return np.arctan2(-dy, dx), x[..., 2], np.hypot(dx, dy)

    # -- implicit form f = rho - P4(theta, z) -------------------------------------------------
    def value(self, x):
        theta, z, rho = self.coordinates(x)
        return rho - self.profile(theta, z)[0]

    def gradient(self, x):
        """grad f = grad rho - P_theta grad theta - P_z e_z, with grad rho = (dx, dy, 0)/rho and
        grad theta = (dy, -dx, 0)/rho^2."""
        x = np.asarray(x, float)
        dx, dy = x[..., 0] - self.axis_point_m[0], x[..., 1] - self.axis_point_m[1]
        rho2 = dx * dx + dy * dy
        rho = np.sqrt(rho2)
        _, (Pt, Pz), _ = self.profile(np.arctan2(-dy, dx), x[..., 2])
        return np.stack([dx / rho - Pt * dy / rho2, dy / rho + Pt * dx / rho2, -Pz], axis=-1)

    def hessian(self, x):
        """H = H_rho - P_theta H_theta - P_tt gt gt^T - P_tz (gt e_z^T + e_z gt^T) - P_zz e_z e_z^T."""
        x = np.asarray(x, float)
        dx, dy = x[..., 0] - self.axis_point_m[0], x[..., 1] - self.axis_point_m[1]
        rho2 = dx * dx + dy * dy
        rho = np.sqrt(rho2)
        _, (Pt, _), (Ptt, Ptz, Pzz) = self.profile(np.arctan2(-dy, dx), x[..., 2])
        r3, r4 = rho2 * rho, rho2 * rho2
        gt = np.stack([dy / rho2, -dx / rho2, np.zeros_like(dx)], axis=-1)
        H = np.zeros(x.shape + (3,))
        H[..., 0, 0] = dy * dy / r3 - Pt * (-2 * dx * dy / r4)
        H[..., 0, 1] = H[..., 1, 0] = -dx * dy / r3 - Pt * ((dx * dx - dy * dy) / r4)
        H[..., 1, 1] = dx * dx / r3 - Pt * (2 * dx * dy / r4)
        H -= Ptt[..., None, None] * gt[..., :, None] * gt[..., None, :]
        H[..., :, 2] -= Ptz[..., None] * gt
        H[..., 2, :] -= Ptz[..., None] * gt
        H[..., 2, 2] -= Pzz
        return H

    def principal_curvatures(self, x):
        """Principal curvatures k1 <= k2 (1/m, convex > 0) and unit directions (Goldman 2005:
        eigen-pairs of P H P / |grad f| on the tangent plane) at one point x (3,)."""
        return _principal_curvatures(self.gradient(x), self.hessian(x))

    # -- parametric form ----------------------------------------------------------------------
    def point(self, theta, z):
        """x(theta, z) = (x_c + P cos theta, y_c - P sin theta, z)."""
        theta, z = np.asarray(theta, float), np.asarray(z, float)
        P = self.profile(theta, z)[0]
        return np.stack([self.axis_point_m[0] + P * np.cos(theta), self.axis_point_m[1] - P * np.sin(theta), z], -1)

    def point_derivatives(self, theta, z):
        """x, x_u (..., 3, 2) and x_uu (..., 3, 2, 2) with u = (theta, z); e = (cos, -sin, 0),
        e' = de/dtheta, e'' = -e: x_t = P_t e + P e', x_z = P_z e + e_z, x_tt = P_tt e + 2 P_t e' - P e,
        x_tz = P_tz e + P_z e', x_zz = P_zz e."""
        theta, z = np.asarray(theta, float), np.asarray(z, float)
        P, (Pt, Pz), (Ptt, Ptz, Pzz) = self.profile(theta, z)
        c, s = np.cos(theta), np.sin(theta)
        zero, one = np.zeros_like(c), np.ones_like(c)
        e = np.stack([c, -s, zero], -1)
        de = np.stack([-s, -c, zero], -1)
        ez = np.stack([zero, zero, one], -1)
        x = np.stack([self.axis_point_m[0] + P * c, self.axis_point_m[1] - P * s, z], -1)
        xu = np.stack([Pt[..., None] * e + P[..., None] * de, Pz[..., None] * e + ez], -1)
        xtt = (Ptt - P)[..., None] * e + 2 * Pt[..., None] * de
        xtz = Ptz[..., None] * e + Pz[..., None] * de
        xzz = Pzz[..., None] * e
        xuu = np.stack([np.stack([xtt, xtz], -1), np.stack([xtz, xzz], -1)], -1)
        return x, xu, xuu

    def contains(self, theta, z, margin_m: float = 0.0):
        """True where (theta, z) lies on the fitted data: theta in theta_range and z within the
        support's z extent (linear in theta between bin centres), widened by ``margin_m``."""
        theta, z = np.asarray(theta, float), np.asarray(z, float)
        t0, t1 = self.theta_range_rad
        lo = np.interp(theta, self.support_theta_rad, self.support_z_min_m)
        hi = np.interp(theta, self.support_theta_rad, self.support_z_max_m)
        return (theta >= t0) & (theta <= t1) & (z >= lo - margin_m) & (z <= hi + margin_m)


def _principal_curvatures(g, H):
    gn = np.linalg.norm(g)
    n = g / gn
    helper = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1)
    T = np.stack([t1, np.cross(n, t1)], axis=1)
    k, v = np.linalg.eigh(T.T @ H @ T / gn)
    d = T @ v
    return k, d[:, 0], d[:, 1]


# ----------------------------------------------------------------------------------------------
# geometry records and loader
@dataclass(frozen=True)
class FacetPlane:
    """Patellar facet plane in P: point and outward unit normal (patella -> femur)."""

    name: str
    point_m: tuple[float, float, float]
    normal: tuple[float, float, float]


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
    facets: tuple[FacetPlane, FacetPlane]
    patellar_ligament: PatellarLigament
    stabilizers: tuple[PatellarStabilizer, PatellarStabilizer]
    source: str

    def groove(self, name: str) -> PolarQuarticSurface:
        return self.grooves[FACETS.index(name)]

    def facet(self, name: str) -> FacetPlane:
        return self.facets[FACETS.index(name)]

    @property
    def interfacet_angle_rad(self) -> float:
        """Angle between the facet planes at the ridge: pi - angle between the normals."""
        n1, n2 = (np.asarray(f.normal) for f in self.facets)
        return math.pi - math.acos(float(np.clip(n1 @ n2, -1, 1)))


def default_patellofemoral_path() -> Path:
    return Path(str(resources.files("knee3d") / "data" / DEFAULT_FILE))


class _Table:
    """Reads one TOML table, checking each key once; ``done`` rejects unknown keys."""

    def __init__(self, raw, name, where):
        if not isinstance(raw, dict):
            raise ParameterError(f"{where}: [{name}] must be a table")
        self.raw, self.name, self.where, self.used = raw, name, where, set()

    def _err(self, key, msg):
        return ParameterError(f"{self.where}: {self.name}.{key}: {msg}")

    def _get(self, key):
        if key not in self.raw:
            raise self._err(key, "missing")
        self.used.add(key)
        return self.raw[key]

    def number(self, key, positive=False):
        v = self._get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self._err(key, f"must be a number, got {v!r}")
        if not math.isfinite(v):
            raise self._err(key, f"must be finite, got {v}")
        if positive and not v > 0:
            raise self._err(key, f"must be positive, got {v}")
        return float(v)

    def vector(self, key, n):
        v = self._get(key)
        if not isinstance(v, list) or len(v) != n:
            raise self._err(key, f"must be a list of {n} numbers, got {v!r}")
        out = []
        for e in v:
            if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e):
                raise self._err(key, f"entries must be finite numbers, got {e!r}")
            out.append(float(e))
        return tuple(out)

    def table(self, key):
        return _Table(self._get(key), f"{self.name}.{key}", self.where)

    def done(self):
        extra = sorted(set(self.raw) - self.used)
        if extra:
            raise self._err(extra[0], "unknown key")


def load_patellofemoral(path: str | Path | None = None) -> PatellofemoralGeometry:
    """Read and validate a patellofemoral geometry file (default: the packaged one).

    Raises ParameterError naming the field and the file for a missing or unknown key, a
    non-finite number, a list of the wrong length, a non-unit normal or an empty range."""
    path = Path(path) if path is not None else default_patellofemoral_path()
    where = str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ParameterError(f"{where}: cannot read patellofemoral file ({exc.strerror})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{where}: not valid TOML: {exc}") from None
    top = _Table(raw, "", where)
    top.name = "patellofemoral"

    g = top.table("groove")
    thickness = g.number("femoral_cartilage_thickness_m")
    if not 0.0 <= thickness < 0.01:
        raise g._err("femoral_cartilage_thickness_m", f"must lie in [0, 0.01) m, got {thickness}")
    axis = g.vector("axis_point_m", 2)
    grooves = []
    for name in FACETS:
        t = g.table(name)
        theta_range = t.vector("theta_range_rad", 2)
        z_range = t.vector("z_range_m", 2)
        for key, r in (("theta_range_rad", theta_range), ("z_range_m", z_range)):
            if not r[0] < r[1]:
                raise t._err(key, f"must be increasing, got {list(r)}")
        st = t.vector("support_theta_rad", len(t.raw.get("support_theta_rad", ())) or 1)
        if len(st) < 2 or not all(a < b for a, b in zip(st[:-1], st[1:])):
            raise t._err("support_theta_rad", "must hold at least 2 increasing angles")
        zlo, zhi = t.vector("support_z_min_m", len(st)), t.vector("support_z_max_m", len(st))
        surf = PolarQuarticSurface(name, axis, t.number("theta_center_rad"), t.number("theta_scale_rad", True),
                                   t.number("z_center_m"), t.number("z_scale_m", True),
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
            raise t._err("normal", f"must be a unit vector, |n| = {math.hypot(*normal)}")
        facets.append(FacetPlane(name, t.vector("point_m", 3), normal))
        t.done()
    f.number("interfacet_angle_deg")
    f.done()

    t = top.table("patellar_ligament")
    lig = PatellarLigament(t.vector("patella_point_m", 3), t.vector("tibia_point_m", 3),
                           t.number("slack_length_mean_m", True), t.number("length_zero_pose_m", True))
    t.done()

    s = top.table("stabilizers")
    stabs = []
    for name in ("mPFL", "lPFL"):
        t = s.table(name)
        stabs.append(PatellarStabilizer(name, t.vector("femur_point_m", 3), t.vector("patella_point_m", 3),
                                        t.number("stiffness", True), t.number("reference_strain"),
                                        t.number("reference_length_m", True)))
        if not stabs[-1].reference_strain > -1.0:
            raise t._err("reference_strain", f"must exceed -1, got {stabs[-1].reference_strain}")
        t.done()
    s.done()
    top.done()
    geo = PatellofemoralGeometry(thickness, tuple(grooves), tuple(facets), lig, tuple(stabs), where)
    angle = math.degrees(geo.interfacet_angle_rad)
    if abs(angle - raw["facets"]["interfacet_angle_deg"]) > 1e-3:
        raise f._err("interfacet_angle_deg", f"says {raw['facets']['interfacet_angle_deg']} deg but the normals "
                     f"make {angle:.4f} deg")
    return geo


# ----------------------------------------------------------------------------------------------
# contact
@dataclass
class PatellofemoralContactState:
    """Per-facet arrays ordered (medial, lateral)."""

    groove_points: np.ndarray  # (2, 3) contact point on the groove, world (F)
    facet_points: np.ndarray  # (2, 3) its projection on the facet plane, world
    normals: np.ndarray  # (2, 3) facet normal, world, patella -> femur
    gap: np.ndarray  # (2,) m, n . (x_groove - p_facet); negative = penetration
    surface_coordinates: np.ndarray  # (2, 2) (theta rad, z m) of the groove point
    within_fit: np.ndarray  # (2,) bool: groove point inside the fitted (theta, z) domain
    curvatures: np.ndarray  # (2, 2) principal curvatures k1 <= k2 of the groove relative to the facet (1/m)
    principal_directions: np.ndarray  # (2, 2, 3)
    convex: np.ndarray  # (2,) bool: k1 > 0, the contact point is a strict deepest point
    iterations: int
    dgap_dq: np.ndarray | None  # (2, nq)
    d2gap_dq2: np.ndarray | None  # (2, nq, nq)
    dgroove_points_dq: np.ndarray | None  # (2, 3, nq)


class PatellofemoralContact:
    """Rigid unilateral contact of the two patellar facets with the two groove portions."""

    names = FACETS

    def __init__(self, geometry: PatellofemoralGeometry, cold_start_grid: tuple[int, int] = (61, 21)):
        self.geometry = geometry
        self.grooves = geometry.grooves
        self.facet_points_body = np.array([f.point_m for f in geometry.facets])
        self.facet_normals_body = np.array([f.normal for f in geometry.facets])
        self._samples = []
        for s in self.grooves:
            th = np.linspace(*s.theta_range_rad, cold_start_grid[0])
            z = np.linspace(*s.z_range_m, cold_start_grid[1])
            T, Z = np.meshgrid(th, z, indexing="ij")
            T, Z = T.ravel(), Z.ravel()
            keep = s.contains(T, Z)
            x, xu, _ = s.point_derivatives(T[keep], Z[keep])
            self._samples.append((np.stack([T[keep], Z[keep]], 1), x, self._outward(xu)))
        self._warm: list[np.ndarray | None] = [None, None]

    def reset(self):
        """Forget the warm start."""
        self._warm = [None, None]

    @staticmethod
    def _outward(xu):
        """Outward unit normal x_z x x_theta (theta grows distally, so this points away from the axis)."""
        m = cross(xu[..., 1], xu[..., 0])
        return m / np.linalg.norm(m, axis=-1, keepdims=True)

    def _cold_start(self, i, n):
        """The fitted-domain sample deepest into the facet's half-space (least n . x)."""
        u, x, _ = self._samples[i]
        return u[np.argmin(x @ n)].copy()

    def _relative_hessian(self, i, n, u):
        """Eigenvalues of [n . x_uu] (positive definite <=> a strict local deepest point)."""
        _, _, xuu = self.grooves[i].point_derivatives(u[0], u[1])
        return np.linalg.eigvalsh(np.einsum("i,iab->ab", n, xuu))

    def _newton(self, i, n, u, max_iter, descent=False):
        """Newton on r(u) = [n . x_theta, n . x_z] = 0 (Kim eq. 1), step limited and backtracked
        on |r|^2 (scaled by |x_u|). With ``descent`` the Hessian A = [n . x_uu] is shifted to be
        positive definite and steps are backtracked on phi = n . x instead, so the iteration
        goes to a local deepest point (convex contact), not a saddle. Returns (u, ok, iterations)."""
        s = self.grooves[i]

        def evalu(u):
            x, xu, xuu = s.point_derivatives(u[0], u[1])
            return x @ n, n @ xu, np.linalg.norm(xu, axis=0), xu, xuu

        phi, r, scale, xu, xuu = evalu(u)
        for it in range(max_iter + 1):
            if np.all(np.abs(r) / scale < _TOL_TANGENT) and self._outward(xu) @ n < 0:
                return u, True, it
            if it == max_iter:
                break
            A = np.einsum("i,iab->ab", n, xuu)
            if descent:
                w, V = np.linalg.eigh(A)
                floor = 1e-3 * max(abs(w).max(), 1e-12)
                A = (V * np.maximum(w, floor)) @ V.T
            try:
                du = -np.linalg.solve(A, r)
            except np.linalg.LinAlgError:
                return u, False, it
            du /= max(abs(du[0]) / _MAX_STEP_THETA, abs(du[1]) / _MAX_STEP_Z, 1.0)
            m0 = phi if descent else np.sum((r / scale) ** 2)
            step = 1.0
            for _ in range(30):
                u1 = u + step * du
                phi1, r1, scale1, xu1, xuu1 = evalu(u1)
                m1 = phi1 if descent else np.sum((r1 / scale1) ** 2)
                if m1 < m0 or (not descent and m0 < 1e-26) or (descent and abs(m1 - m0) < 1e-17):
                    break
                step *= 0.5
            else:
                return u, False, it
            u, phi, r, scale, xu, xuu = u1, phi1, r1, scale1, xu1, xuu1
        return u, False, max_iter

    def find_contact_points(self, normals: np.ndarray, max_iter: int = 40):
        """Groove points (theta, z) whose outward normal is -n, per facet: Newton from the warm
        start; if that fails or lands on a non-convex point, descent from the cold start (the
        deepest fitted sample), then Newton from it; a convex solution is preferred. Raises
        ContactError if none converges."""
        us, total = [], 0
        for i in range(2):
            n = normals[i]
            found = []
            starts = ([(self._warm[i], False)] if self._warm[i] is not None else []) + [(None, True), (None, False)]
            last = None
            for u0, descent in starts:
                u0 = self._cold_start(i, n) if u0 is None else u0
                u, ok, it = self._newton(i, n, np.array(u0, float), max_iter, descent)
                total += it
                last = u
                if ok:
                    found.append(u)
                    if self._relative_hessian(i, n, u)[0] > 0:
                        break
            if not found:
                raise ContactError(f"{self.names[i]} patellofemoral contact point not found for facet normal {n}: "
                                   f"Newton stopped at (theta, z) = {last} after {total} iterations")
            convex = [u for u in found if self._relative_hessian(i, n, u)[0] > 0]
            us.append(convex[0] if convex else found[0])
        self._warm = [u.copy() for u in us]
        return np.array(us), total

    def evaluate(self, state: KinematicState, derivatives: bool = True) -> PatellofemoralContactState:
        """Contact points, gaps and (exact) gap derivatives at the patellar pose of ``state``.

        dg_k = -(n . v_k + w_k . (x x n)) (envelope theorem);
        d2g/dq_k dq_j = -(dn_j . v_k + n . dv_k/dq_j + dw_k/dq_j . (x x n)
                          + w_k . (dx_j x n + x x dn_j)), dn_j = w_j x n,
        dx_j = x_u du_j with [n . x_uu] du_j = -[dn_j . x_u] (implicit function theorem)."""
        body = state.patella
        R = body.rotation
        n = self.facet_normals_body @ R.T
        p = body.points_to_world(self.facet_points_body)
        u, iters = self.find_contact_points(n)
        x = np.empty((2, 3))
        xu = np.empty((2, 3, 2))
        xuu = np.empty((2, 3, 2, 2))
        for i, s in enumerate(self.grooves):
            x[i], xu[i], xuu[i] = s.point_derivatives(u[i, 0], u[i, 1])
        gap = np.einsum("ij,ij->i", n, x - p)
        within = np.array([s.contains(*u[i]) for i, s in enumerate(self.grooves)])
        curv = np.empty((2, 2))
        dirs = np.empty((2, 2, 3))
        for i, s in enumerate(self.grooves):
            k, d1, d2 = s.principal_curvatures(x[i])
            curv[i], dirs[i] = k, (d1, d2)
        dg = d2g = dx = None
        if derivatives:
            J = body.jacobian
            nq = J.shape[1]
            Jv, Jw = J[:3], J[3:]
            xn = cross(x, n)  # (2, 3)
            dg = -(n @ Jv + xn @ Jw)
            if body.jacobian_derivative is None:
                raise ContactError("patellofemoral d2g/dq2 needs the patella's jacobian_derivative "
                                   "(compute the state with derivatives=True, patella=True)")
            dJ = body.jacobian_derivative  # (6, nq, nq): [:, k, j] = dJ_k/dq_j
            dn = cross(Jw.T[None, :, :], n[:, None, :])  # (2, nq, 3): dn_j
            A = np.einsum("ci,ciab->cab", n, xuu)
            b = -np.einsum("cji,cia->caj", dn, xu)  # (2, 2, nq)
            du = np.linalg.solve(A, b)
            dx = np.einsum("cia,caj->cij", xu, du)  # (2, 3, nq)
            t1 = np.einsum("cji,ik->ckj", dn, Jv)  # dn_j . v_k
            t2 = np.einsum("ci,ikj->ckj", n, dJ[:3])  # n . dv_k/dq_j
            t3 = np.einsum("ci,ikj->ckj", xn, dJ[3:])  # dw_k/dq_j . (x x n)
            dxn = cross(dx.transpose(0, 2, 1), n[:, None, :]) + cross(x[:, None, :], dn)  # (2, nq, 3)
            t4 = np.einsum("ik,cji->ckj", Jw, dxn)
            d2g = -(t1 + t2 + t3 + t4)
        return PatellofemoralContactState(x, x - gap[:, None] * n, n, gap, u, within, curv, dirs, curv[:, 0] > 0,
                                          iters, dg, d2g, dx)


# ----------------------------------------------------------------------------------------------
# a plausible patellar pose (initial guesses, tests)
def seat_patella(contact: PatellofemoralContact, kinematics, q, flexion_ratio: float = 0.7,
                 ligament_length_m: float | None = None, tol_m: float = 1e-12, max_iter: int = 50):
    """Patellar translation q[6:9] at which both facets touch the groove (g = 0) and the patellar
    ligament has length ``ligament_length_m`` (default: its zero-pose length), with the tibia as in
    ``q``, patellar flexion q[9] = ``flexion_ratio`` * q[3] and q[10], q[11] as given.

    Newton on the three translations with the exact dg/dq and dL/dq. Returns (q, state) with the
    seated q and its PatellofemoralContactState. Raises ContactError if it does not converge.
    A kinematic construction (no forces), e.g. for initial guesses and tests.
    """
    geo = contact.geometry
    lig = geo.patellar_ligament
    L_target = lig.length_zero_pose_m if ligament_length_m is None else float(ligament_length_m)
    q = np.array(q, float)
    beta = flexion_ratio * q[3]
    q[9] = beta
    if not np.any(q[6:9]):
        c, s = math.cos(beta), math.sin(beta)  # Lenhart's default offset carried round by the flexion
        d = np.array([0.053, 0.005, 0.004])
        q[6:9] = (c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2])
    a_body = np.array(lig.patella_point_m)
    b_body = np.array(lig.tibia_point_m)
    res = np.inf
    for it in range(max_iter):
        st = kinematics.compute(q)
        cs = contact.evaluate(st)
        a = st.patella.points_to_world(a_body[None])[0]
        b = st.tibia.points_to_world(b_body[None])[0]
        L = float(np.linalg.norm(a - b))
        r = np.array([cs.gap[0], cs.gap[1], L - L_target])
        res = float(np.abs(r).max())
        if res < tol_m:
            return q, cs
        Jv, Jw = st.patella.jacobian[:3, 6:9], st.patella.jacobian[3:, 6:9]
        da = Jv + cross(Jw.T, a[None]).T
        M = np.vstack([cs.dgap_dq[:, 6:9], ((a - b) / L) @ da])
        step = np.linalg.solve(M, -r)
        nrm = np.linalg.norm(step)
        q[6:9] += step * min(1.0, 0.005 / max(nrm, 1e-300))
    raise ContactError(f"seat_patella: no seated patella at knee flexion {math.degrees(q[3]):.1f} deg "
                       f"after {max_iter} iterations (residual {res:.3e} m)")
