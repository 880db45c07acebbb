"""Deformable tibiofemoral contact (medial and lateral compartments).

Each compartment is a femoral surface S_a (implicit, fixed in F) against a tibial plateau plane
(moving with the tibia, world normal n pointing out of the tibia toward the femur).

**Contact conditions** (Kim 1998, eqs. 1-2): at the contact point the tangents t_a of the femoral
surface are perpendicular to the tibial normal, t_a . n_b = 0, and to the vector between the two
surface points, t_a . R_ab = 0. With a plane as body B the second condition holds once the
tibial point is the projection of the femoral point, so the conditions reduce to
``n + mu grad f(x) = 0, f(x) = 0`` (the femoral outward normal is -n): four equations in x and
the multiplier mu, solved by Newton with projection onto the surface as a safeguard. The
penetration depth is delta = n . (p - x) (p a point of the plane).

**Force** (elastic layer of total thickness h on a rigid foundation; An et al. 1990, Blankevoort
et al. 1991): a local pressure law p(d) of the overlap d = delta - x^2/(2R1) - y^2/(2R2) acts over
the ellipse d > 0 (R1, R2 the relative principal radii; against a plane they are the femoral radii,
sqrt(R1 R2) = 1/sqrt(K_G) with K_G the femoral Gaussian curvature). With x = sqrt(2R1) r cos t,
y = sqrt(2R2) r sin t the area element is 2 sqrt(R1 R2) r dr dt and d = delta - r^2, so for any law

    F = 2 pi sqrt(R1 R2) Phi(delta),  Phi(delta) = int_0^delta p(s) ds,
    dF/ddelta = 2 pi sqrt(R1 R2) p(delta),  U = 2 pi sqrt(R1 R2) int_0^delta Phi(s) ds,

along n through the contact point (F = 0 when delta <= 0, lift-off; dU/ddelta = F). Two laws,
chosen per compartment (``ContactCompartment.layer_law``), K = (1-nu)E/((1+nu)(1-2nu)):

* ``"linear"`` (thin layer, An et al. 1990): p = K d / h, F = pi K delta^2 sqrt(R1 R2) / h,
  U = pi K sqrt(R1 R2) delta^3 / (3h). Defined for every depth, fair for delta/h up to about 0.25.
* ``"blankevoort1991"`` (Blankevoort et al. 1991): p = -K ln(1 - d/h),
  F = 2 pi K sqrt(R1 R2) [delta + (h - delta) ln(1 - delta/h)],
  U = pi K sqrt(R1 R2) [3 delta^2 / 2 - h delta - (h - delta)^2 ln(1 - delta/h)];
  equal to the linear law to first order in delta/h, stiffening to infinite stiffness as
  delta -> h. It is undefined for delta >= h (the layer is crushed): there ``evaluate`` raises
  :class:`ContactError` (compartment and depth ratio in the message), so that a Newton line search,
  which treats that error at a trial point as "shorten the step", never accepts such a point. The
  force stays bounded as delta -> h (F -> 2 pi K h sqrt(R1 R2), twice the linear law's value
  there): a load above that has no equilibrium with this law, and clipping the depth would hide it.

For a surface of constant curvature the generalized force is exactly -dU/dq.

The derivative of the force with respect to the tibial coordinates is exact: the motion of the
contact point follows from the implicit function theorem on the contact conditions, and that of
K_G from its closed-form gradient.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from .errors import ContactError
from .kinematics import BodyState, lu_solve_kernel, wrench_kernel
from .parameters import COMPARTMENTS, KneeParameters
from .surfaces import Plane, Quadric, QuadricStack
from .workspace import WarmStart

_PERIPHERY = {"medial": -1.0, "lateral": +1.0}
_MAX_STEP_M = 0.005
_TOL_NORMAL = 1e-12
_TOL_GAP_M = 1e-14
LAW_CODES = {"linear": 0, "blankevoort1991": 1}  # the kernel's per-compartment law switch
_SERIES_BELOW = 0.1  # blankevoort1991: power series in delta/h below this ratio (no cancellation)
_SERIES_TERMS = 18  # n = 2..17: truncation below 1e-18 relative at delta/h = 0.1


def paraboloid_contact_force(delta, aggregate_modulus, layer_thickness, R1, R2):
    """Linear thin layer: F = pi K delta^2 sqrt(R1 R2) / h for delta > 0, else 0 (N); the closed
    form of the paraboloidal pressure p = (K/h)(delta - x^2/2R1 - y^2/2R2) over its ellipse."""
    return _law_integral(0, 1, delta, aggregate_modulus, layer_thickness, R1, R2)


def paraboloid_contact_stiffness(delta, aggregate_modulus, layer_thickness, R1, R2):
    """Linear thin layer: dF/ddelta = 2 pi K delta sqrt(R1 R2) / h for delta > 0, else 0 (N/m)."""
    return _law_integral(0, 0, delta, aggregate_modulus, layer_thickness, R1, R2)


def paraboloid_contact_energy(delta, aggregate_modulus, layer_thickness, R1, R2):
    """Linear thin layer: U = pi K sqrt(R1 R2) delta^3 / (3 h) for delta > 0, else 0 (J); dU/ddelta = F."""
    return _law_integral(0, 2, delta, aggregate_modulus, layer_thickness, R1, R2)


def paraboloid_peak_pressure(delta, aggregate_modulus, layer_thickness):
    """Linear thin layer: p_max = K delta / h at the contact point (delta > 0, else 0; Pa)."""
    return _law_profile(0, 0, delta, aggregate_modulus, layer_thickness)


def blankevoort1991_contact_force(delta, aggregate_modulus, layer_thickness, R1, R2):
    """Nonlinear layer of Blankevoort et al. (1991), p = -K ln(1 - d/h), over the ellipse d > 0:
    F = 2 pi K sqrt(R1 R2) [delta + (h - delta) ln(1 - delta/h)] for 0 < delta < h, 0 for delta <= 0,
    NaN for delta >= h (crushed layer: undefined) (N). Series 2 pi K sqrt(R1 R2) h sum_{n>=2}
    x^n / (n (n-1)), x = delta/h, is used for x < 0.1 (the closed form cancels there); to leading
    order F = pi K delta^2 sqrt(R1 R2) / h (the linear law) + pi K sqrt(R1 R2) delta^3 / (3 h^2)."""
    return _law_integral(1, 1, delta, aggregate_modulus, layer_thickness, R1, R2)


def blankevoort1991_contact_stiffness(delta, aggregate_modulus, layer_thickness, R1, R2):
    """Blankevoort et al. (1991) layer: dF/ddelta = -2 pi K sqrt(R1 R2) ln(1 - delta/h) (N/m;
    0 for delta <= 0, NaN for delta >= h)."""
    return _law_integral(1, 0, delta, aggregate_modulus, layer_thickness, R1, R2)


def blankevoort1991_contact_energy(delta, aggregate_modulus, layer_thickness, R1, R2):
    """Blankevoort et al. (1991) layer: U = pi K sqrt(R1 R2) [3 delta^2/2 - h delta - (h - delta)^2
    ln(1 - delta/h)] (J; 0 for delta <= 0, NaN for delta >= h), the integral of F so that
    dU/ddelta = F; series 2 pi K sqrt(R1 R2) h^2 sum_{n>=2} x^(n+1) / ((n+1) n (n-1)) for x < 0.1.
    Tends to U = pi K sqrt(R1 R2) delta^3 / (3h) as delta/h -> 0."""
    return _law_integral(1, 2, delta, aggregate_modulus, layer_thickness, R1, R2)


def blankevoort1991_peak_pressure(delta, aggregate_modulus, layer_thickness):
    """Blankevoort et al. (1991) layer: p_max = -K ln(1 - delta/h) at the contact point (Pa;
    0 for delta <= 0, NaN for delta >= h)."""
    return _law_profile(1, 0, delta, aggregate_modulus, layer_thickness)


def paraboloid_contact_area(delta, R1, R2):
    """Area of the overlap ellipse d > 0, pi a1 a2 with a_i = sqrt(2 R_i delta): 2 pi delta sqrt(R1 R2)
    (m^2; 0 for delta <= 0). The same region for both layer laws."""
    delta = np.asarray(delta, float)
    return np.where(delta > 0, 2 * np.pi * delta * np.sqrt(np.multiply(R1, R2)), 0.0)


def _law_integral(law, which, delta, K, h, R1, R2):
    """2 pi sqrt(R1 R2) times :func:`_law_profile` (the force-law identities of the module docstring)."""
    return 2 * np.pi * np.sqrt(np.multiply(R1, R2)) * _law_profile(law, which, delta, K, h)


def _law_profile(law, which, delta, K, h):
    """p(delta) (which = 0), Phi(delta) = int_0^delta p (1) or int_0^delta Phi (2) of ``law``
    (0 linear, 1 blankevoort1991), broadcast over the arguments: the kernel's own algebra
    (:func:`_layer_law`)."""
    d, K, h = np.broadcast_arrays(*(np.asarray(v, float) for v in (delta, K, h)))
    return _layer_law_array(law, which, d.ravel(), K.ravel(), h.ravel()).reshape(d.shape)


@dataclass
class ContactState:
    """Per-compartment arrays, ordered as ``TibiofemoralContact.names``."""

    femur_points: np.ndarray  # (2, 3) contact point on the femoral surface, world
    tibia_points: np.ndarray  # (2, 3) its projection on the plateau, world
    normals: np.ndarray  # (2, 3) plateau normal (world), from tibia toward femur
    depth: np.ndarray  # (2,) m (negative = separated)
    depth_ratio: np.ndarray  # (2,) delta / h
    radii: np.ndarray  # (2, 2) principal radii R1 <= R2 (m)
    principal_directions: np.ndarray  # (2, 2, 3)
    force: np.ndarray  # (2,) N
    semi_axes: np.ndarray  # (2, 2) contact-ellipse semi-axes a_i = sqrt(2 R_i delta) (m)
    area: np.ndarray  # (2,) m^2
    peak_pressure: np.ndarray  # (2,) Pa
    energy: float
    forces_on_tibia: np.ndarray  # (2, 3)
    dforces_dq: np.ndarray | None  # (2, 3, nq)
    dpoints_dq: np.ndarray | None  # (2, 3, nq) motion of the femoral contact point


# the fields ``with_details`` fills in, before it does (shared, read-only)
_NAN_2, _NAN_2x2, _NAN_2x2x3 = np.full(2, np.nan), np.full((2, 2), np.nan), np.full((2, 2, 3), np.nan)
for _a in (_NAN_2, _NAN_2x2, _NAN_2x2x3):
    _a.setflags(write=False)


@functools.lru_cache(maxsize=64)
def _condyle_samples(center, semi_axes):
    """Surface points of a condyle ellipsoid (40 x 80 grid) with their outward unit normals (read-only)."""
    surface = Quadric.ellipsoid(center, semi_axes)
    v, _ = surface.tessellate(40, 80)
    g = surface.gradient(v)
    g = g / np.linalg.norm(g, axis=1, keepdims=True)
    v.setflags(write=False)
    g.setflags(write=False)
    return v, g


class TibiofemoralContact:
    """Medial and lateral elastic-layer contacts, built once from the knee parameters."""

    names = COMPARTMENTS

    def __init__(self, params: KneeParameters):
        self.femoral_surfaces = [Quadric.ellipsoid(params.condyles[c].center_m, params.condyles[c].semi_axes_m)
                                 for c in COMPARTMENTS]
        self.plateaus = [Plane.sloped(params.plateaus[c].centroid_m, params.plateaus[c].posterior_slope,
                                      params.plateaus[c].frontal_slope, _PERIPHERY[c]) for c in COMPARTMENTS]
        self.plane_points_body = np.array([p.point for p in self.plateaus])
        self.plane_normals_body = np.array([p.normal for p in self.plateaus])
        self.aggregate_modulus = np.array([params.contact[c].aggregate_modulus for c in COMPARTMENTS])
        self.layer_thickness = np.array([params.contact[c].layer_thickness for c in COMPARTMENTS])
        self.layer_laws = tuple(params.contact[c].layer_law for c in COMPARTMENTS)
        self._law_codes = np.array([LAW_CODES[law] for law in self.layer_laws], np.int64)
        # cold-start samples: surface points with their outward normals (shared by knees with the same
        # condyles: perturbing a ligament or a modulus does not re-tessellate)
        self._samples = [_condyle_samples(tuple(params.condyles[c].center_m), tuple(params.condyles[c].semi_axes_m))
                         for c in COMPARTMENTS]
        self._stack = QuadricStack(self.femoral_surfaces)  # both compartments at once
        self._sample_points = np.array([v for v, _ in self._samples])
        self._sample_normals = np.array([g for _, g in self._samples])

    # ------------------------------------------------------------------------------------------
    def workspace(self) -> WarmStart:
        """The warm starts of the two contact points (one per KneeData; none kept here)."""
        return WarmStart(2, 3)

    def find_contact_points(self, normals: np.ndarray, max_iter: int = 50, workspace: WarmStart | None = None):
        """Solve the contact conditions n + mu grad f(x) = 0, f(x) = 0 for both compartments.

        Newton on (x, mu) from the last solution in ``workspace`` (warm start; cold without one),
        each iterate projected back onto the surface; a compartment that fails is retried from the
        surface sample whose normal is closest to -n. Returns (x (2, 3), mu (2,), iterations).
        Raises ContactError. (Compiled: :func:`_tf_find`.)
        """
        st = self._stack
        ws = self.workspace() if workspace is None else workspace
        x, mu, it, ok, res, singular = _tf_find(np.ascontiguousarray(normals, dtype=float), ws.values, ws.known,
                                                self._sample_points, self._sample_normals, st.A, st.b, st.c,
                                                st.hessians, int(max_iter))
        self._check_found(x, it, ok, res, singular, ws)
        return x, mu, it

    def _check_found(self, x, it, ok, res, singular, ws):
        if singular:
            raise np.linalg.LinAlgError("Singular matrix")
        if not (ok[0] and ok[1]):
            i = int(np.flatnonzero(~ok)[0])
            raise ContactError(f"{self.names[i]} tibiofemoral contact point not found: Newton stopped after "
                               f"{it} iterations at x = [{' '.join(f'{v:.8g}' for v in x[i])}] m with residual "
                               f"{res[i]:.3e}")
        ws.values[...] = x
        ws.known[...] = True

    # ------------------------------------------------------------------------------------------
    def evaluate(self, tibia: BodyState, derivatives: bool = True, details: bool = True,
                 workspace: WarmStart | None = None) -> ContactState:
        """Contact state at the tibial pose; ``details`` adds principal radii and contact ellipses
        (not needed by the residual). ``workspace``: the warm starts to use and update (from
        :meth:`workspace`; without one the contact points are found cold)."""
        st = self._stack
        ws = self.workspace() if workspace is None else workspace
        (normals, planes, xs, mus, it, ok, res, singular, depth, dpos, F, U, f, df, dx, peak, crushed) = _tf_evaluate(
            tibia.rotation, tibia.translation, tibia.jacobian, self.plane_normals_body, self.plane_points_body,
            ws.values, ws.known, self._sample_points, self._sample_normals, st.A, st.b, st.c, st.hessians,
            st.hessian_adjugates, st.hessian_determinants, self.aggregate_modulus, self.layer_thickness,
            self._law_codes, derivatives, 50)
        self._check_found(xs, it, ok, res, singular, ws)
        if crushed >= 0:
            self._crushed(crushed, depth[crushed])
        if not derivatives:
            df = dx = None
        state = ContactState(xs, xs + depth[:, None] * normals, normals, depth, depth / self.layer_thickness,
                             _NAN_2x2, _NAN_2x2x3, F, _NAN_2x2, _NAN_2, peak, float(U), f, df, dx)
        return self.with_details(state) if details else state

    def kernel_parameters(self, workspace: WarmStart, body: int, nq: int = 12) -> "ContactParameters":
        """The constants and warm starts :func:`tf_into` reads (``body``: the tibia's row in a BodyStack)."""
        st = self._stack
        return ContactParameters(int(body), self.plane_normals_body, self.plane_points_body, workspace.values,
                                 workspace.known, self._sample_points, self._sample_normals, st.A, st.b, st.c,
                                 st.hessians, st.hessian_adjugates, st.hessian_determinants, self.aggregate_modulus,
                                 self.layer_thickness, self._law_codes, 50, np.zeros((2, 3)), np.zeros(2), np.zeros(2),
                                 np.zeros(2), np.zeros(1), np.zeros((2, 3)), np.zeros((2, 3, nq)), np.zeros((2, 3, nq)))

    def state_from(self, p: "ContactParameters", derivatives: bool) -> ContactState:
        """The :class:`ContactState` (no details) of the last :func:`tf_into` on ``p`` (copies)."""
        xs, normals, depth = p.warm.copy(), p.out_normals.copy(), p.out_depth.copy()
        return ContactState(xs, xs + depth[:, None] * normals, normals, depth, depth / self.layer_thickness,
                            _NAN_2x2, _NAN_2x2x3, p.out_force.copy(), _NAN_2x2, _NAN_2, p.out_peak.copy(),
                            float(p.out_energy[0]),
                            p.out_forces.copy(), p.out_dforces.copy() if derivatives else None,
                            p.out_dpoints.copy() if derivatives else None)

    def with_details(self, state: ContactState) -> ContactState:
        """``state`` with the principal radii and directions at its contact points and the contact
        ellipses (semi-axes a_i = sqrt(2 R_i delta), area pi a_1 a_2) filled in."""
        radii = np.empty((2, 2))
        dirs = np.empty((2, 2, 3))
        for i in range(2):
            k, d1, d2 = self._stack.principal_curvatures(state.femur_points[i], i)
            radii[i], dirs[i] = 1.0 / k, (d1, d2)
        semi = np.sqrt(2 * radii * np.maximum(state.depth, 0.0)[:, None])
        return dataclasses.replace(state, radii=radii, principal_directions=dirs, semi_axes=semi,
                                   area=np.pi * semi[:, 0] * semi[:, 1])

    def _crushed(self, i, depth):
        h = self.layer_thickness[i]
        raise ContactError(f"{self.names[i]} tibiofemoral cartilage layer crushed: depth {depth * 1e3:.4g} mm >= "
                           f"layer thickness {h * 1e3:.4g} mm (delta/h = {depth / h:.4f}); the {self.layer_laws[i]} "
                           f"law p = -K ln(1 - d/h) is undefined there (its force is bounded by "
                           f"2 pi K h sqrt(R1 R2): the load exceeds what the layer can carry)")


# ----------------------------------------------------------------------------------------------
# compiled kernels (numba; cached on disk): the per-compartment algebra of TibiofemoralContact
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)


@_jit
def _quadric_value_gradient(A, b, c, x):
    """f = x^T A x + 2 b.x + c and grad f = 2 (A x + b) of one quadric."""
    s = 0.0
    for i in range(3):
        for j in range(3):
            s += x[i] * A[i, j] * x[j]
    val = s + 2.0 * (x[0] * b[0] + x[1] * b[1] + x[2] * b[2]) + c
    g = (2.0 * ((A[0, 0] * x[0] + A[0, 1] * x[1] + A[0, 2] * x[2]) + b[0]),
         2.0 * ((A[1, 0] * x[0] + A[1, 1] * x[1] + A[1, 2] * x[2]) + b[1]),
         2.0 * ((A[2, 0] * x[0] + A[2, 1] * x[1] + A[2, 2] * x[2]) + b[2]))
    return val, g


@_jit
def _tf_project(x, A, b, c, sweeps):
    """x <- x - f(x) grad f / |grad f|^2, ``sweeps`` times, per compartment (in place)."""
    for _ in range(sweeps):
        for i in range(x.shape[0]):
            val, g = _quadric_value_gradient(A[i], b[i], c[i], x[i])
            gg = g[0] * g[0] + g[1] * g[1] + g[2] * g[2]
            r = val / gg
            for a in range(3):
                x[i, a] = x[i, a] - r * g[a]
    return x


@_jit
def _tf_newton(n, x, A, b, c, H, max_iter):
    """Newton on n + mu grad f(x) = 0, f(x) = 0 (x projected on the surface) for both compartments
    together (a compartment that converged is frozen; stops when all converged, at ``max_iter`` or
    when a multiplier turns non-positive). Returns (x, mu, iterations, ok, residual, singular)."""
    m = x.shape[0]
    x = _tf_project(x, A, b, c, 3)
    ok = np.zeros(m, np.bool_)
    res = np.full(m, np.inf)
    mu = np.zeros(m)
    M = np.empty((4, 4))
    rhs = np.empty((4, 1))
    g = np.empty((m, 3))
    val = np.empty(m)
    it = 0
    for it in range(max_iter + 1):
        stop_mu = False
        for i in range(m):
            v, gi = _quadric_value_gradient(A[i], b[i], c[i], x[i])
            g[i, 0], g[i, 1], g[i, 2] = gi
            val[i] = v
            gg = gi[0] * gi[0] + gi[1] * gi[1] + gi[2] * gi[2]
            mu[i] = -(n[i, 0] * gi[0] + n[i, 1] * gi[1] + n[i, 2] * gi[2]) / gg
            r0, r1, r2 = n[i, 0] + mu[i] * gi[0], n[i, 1] + mu[i] * gi[1], n[i, 2] + mu[i] * gi[2]
            res[i] = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            ok[i] = (mu[i] > 0) and (res[i] < _TOL_NORMAL) and (abs(v) / math.sqrt(gg) < _TOL_GAP_M)
            stop_mu = stop_mu or mu[i] <= 0
        if ok.all() or it == max_iter or stop_mu:
            break
        for i in range(m):
            if ok[i]:
                continue
            for a in range(3):
                for bb in range(3):
                    M[a, bb] = mu[i] * H[i, a, bb]
                M[a, 3] = g[i, a]
                M[3, a] = g[i, a]
                rhs[a, 0] = -(n[i, a] + mu[i] * g[i, a])
            M[3, 3] = 0.0
            rhs[3, 0] = -val[i]
            if not lu_solve_kernel(M, rhs):
                return x, mu, it, ok, res, True
            d0, d1, d2 = rhs[0, 0], rhs[1, 0], rhs[2, 0]
            norm = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            sc = min(1.0, _MAX_STEP_M / max(norm, 1e-300))
            x[i, 0] += d0 * sc
            x[i, 1] += d1 * sc
            x[i, 2] += d2 * sc
        x = _tf_project(x, A, b, c, 3)
    return x, mu, it, ok, res, False


@_jit
def _tf_find(n, warm, has_warm, sample_points, sample_normals, A, b, c, H, max_iter):
    """TibiofemoralContact.find_contact_points: Newton from the warm starts (or, without one, the
    surface sample whose normal is closest to -n); compartments that fail are retried from that
    sample. Returns (x, mu, iterations, ok, residual, singular)."""
    m = n.shape[0]
    x0 = np.empty((m, 3))
    for i in range(m):
        if has_warm[i]:
            for a in range(3):
                x0[i, a] = warm[i, a]
        else:
            _tf_cold_start(sample_points[i], sample_normals[i], n[i], x0[i])
    x, mu, it, ok, res, singular = _tf_newton(n, x0.copy(), A, b, c, H, max_iter)
    if singular or ok.all():
        return x, mu, it, ok, res, singular
    x1 = x0.copy()
    for i in range(m):
        if not ok[i]:
            _tf_cold_start(sample_points[i], sample_normals[i], n[i], x1[i])
    x2, mu2, it2, ok2, res2, singular = _tf_newton(n, x1, A, b, c, H, max_iter)
    for i in range(m):
        if not ok[i]:
            for a in range(3):
                x[i, a] = x2[i, a]
            mu[i], res[i] = mu2[i], res2[i]
        ok[i] = ok[i] or ok2[i]
    return x, mu, it + it2, ok, res, singular


@_jit
def _tf_cold_start(points, normals, n, out):
    """The sample point whose outward normal is closest to -n (first maximum of normal . (-n))."""
    best, kb = -np.inf, 0
    for k in range(points.shape[0]):
        v = normals[k, 0] * (-n[0]) + normals[k, 1] * (-n[1]) + normals[k, 2] * (-n[2])
        if v > best:
            best, kb = v, k
    for a in range(3):
        out[a] = points[kb, a]


@_jit
def _tf_evaluate(R, t, J, normals_body, points_body, warm, has_warm, sample_points, sample_normals, A, b, c, H, adjH,
                 detH, modulus, thickness, law, derivatives, max_iter):
    """TibiofemoralContact.evaluate in one kernel (frame, contact points, forces, derivatives).
    The last two outputs are the peak pressures and the first crushed compartment (-1: none)."""
    normals, planes = _tf_frame(R, t, normals_body, points_body)
    xs, mus, it, ok, res, singular = _tf_find(normals, warm, has_warm, sample_points, sample_normals, A, b, c, H,
                                              max_iter)
    if singular or not ok.all():
        z2 = np.zeros(2)
        z3 = np.zeros((2, 3, J.shape[1]))
        return (normals, planes, xs, mus, it, ok, res, singular, z2, z2, z2, 0.0, np.zeros((2, 3)), z3, z3, z2,
                -1)
    depth, dpos, F, U, f, df, dx, peak, crushed, singular = _tf_forces(J, normals, planes, xs, mus, A, b, H, adjH,
                                                                       detH, modulus, thickness, law, derivatives)
    return normals, planes, xs, mus, it, ok, res, singular, depth, dpos, F, U, f, df, dx, peak, crushed


@_jit
def _tf_frame(R, t, normals_body, points_body):
    """Plateau normals n = R n_b and points p = R p_b + t in the world frame."""
    m = normals_body.shape[0]
    n = np.empty((m, 3))
    p = np.empty((m, 3))
    for i in range(m):
        for a in range(3):
            n[i, a] = normals_body[i, 0] * R[a, 0] + normals_body[i, 1] * R[a, 1] + normals_body[i, 2] * R[a, 2]
            p[i, a] = (points_body[i, 0] * R[a, 0] + points_body[i, 1] * R[a, 1] + points_body[i, 2] * R[a, 2]) + t[a]
    return n, p


@_jit
def _layer_law(law, K, h, delta):
    """(p(delta), Phi(delta) = int_0^delta p, Psi(delta) = int_0^delta Phi) of the layer law ``law``
    (0: linear p = K d/h; 1: Blankevoort 1991 p = -K ln(1 - d/h)); zeros for delta <= 0, NaN for
    delta >= h with law 1. F = 2 pi sqrt(R1 R2) Phi, dF/ddelta = 2 pi sqrt(R1 R2) p and
    U = 2 pi sqrt(R1 R2) Psi (module docstring)."""
    if delta <= 0.0:
        return 0.0, 0.0, 0.0
    x = delta / h
    if law == 0:
        return K * x, 0.5 * K * delta * x, K * delta * delta * x / 6.0
    if x >= 1.0:
        return np.nan, np.nan, np.nan
    L = math.log1p(-x)
    if x >= _SERIES_BELOW:
        e = h - delta
        return -K * L, K * (delta + e * L), K * (0.75 * delta * delta - 0.5 * h * delta - 0.5 * e * e * L)
    # delta + (h - delta) ln(1 - x) = h sum_{n>=2} x^n/(n(n-1)); its integral h^2 sum x^(n+1)/((n+1)n(n-1))
    s1 = 0.0
    s2 = 0.0
    for n in range(_SERIES_TERMS - 1, 1, -1):  # Horner, smallest terms first
        s1 = (s1 + 1.0 / (n * (n - 1))) * x
        s2 = (s2 + 1.0 / ((n + 1) * n * (n - 1))) * x
    return -K * L, K * h * x * s1, K * h * h * x * x * s2


@_jit
def _layer_law_array(law, which, delta, K, h):
    """Component ``which`` of :func:`_layer_law` elementwise (the module-level law functions)."""
    out = np.empty(delta.shape[0])
    for k in range(delta.shape[0]):
        out[k] = _layer_law(law, K[k], h[k], delta[k])[which]
    return out


@_jit
def _tf_forces(J, normals, planes, xs, mus, A, b, H, adjH, detH, modulus, thickness, law, derivatives):
    """Depth delta = n.(p - x), force F = 2 pi Phi(delta) / sqrt(K_G) of each compartment's layer law
    (:func:`_layer_law`), energy, peak pressure, forces on the tibia and (with ``derivatives``)
    df/dq and dx/dq (implicit function theorem on the contact conditions; d K_G / dx in closed form
    for a constant Hessian). ``crushed``: the first compartment whose law is undefined at its depth
    (-1: none); the forces are then not computed."""
    m, nq = xs.shape[0], J.shape[1]
    depth = np.empty(m)
    dpos = np.empty(m)
    F = np.empty(m)
    peak = np.empty(m)
    f = np.empty((m, 3))
    U = 0.0
    df = np.zeros((m, 3, nq))
    dx = np.zeros((m, 3, nq))
    M = np.empty((4, 4))
    rhs = np.empty((4, nq))
    dn = np.empty((3, nq))
    for i in range(m):
        ni, xi, pi = normals[i], xs[i], planes[i]
        depth[i] = ni[0] * (pi[0] - xi[0]) + ni[1] * (pi[1] - xi[1]) + ni[2] * (pi[2] - xi[2])
    for i in range(m):
        if law[i] != 0 and depth[i] >= thickness[i]:
            return depth, dpos, F, U, f, df, dx, peak, i, False
    for i in range(m):
        ni, xi, pi = normals[i], xs[i], planes[i]
        _, g = _quadric_value_gradient(A[i], b[i], 0.0, xi)
        gg = g[0] * g[0] + g[1] * g[1] + g[2] * g[2]
        N = 0.0
        for a in range(3):
            for c in range(3):
                N += g[a] * adjH[i, a, c] * g[c]
        KG = N / gg ** 2
        dpos[i] = depth[i] if depth[i] > 0 else 0.0
        sq = math.sqrt(KG)
        p, Phi, Psi = _layer_law(law[i], modulus[i], thickness[i], depth[i])
        peak[i] = p
        F[i] = 2.0 * math.pi * Phi / sq
        U += 2.0 * math.pi * Psi / sq
        for a in range(3):
            f[i, a] = -F[i] * ni[a]
        if not derivatives:
            continue
        for k in range(nq):
            w = (J[3, k], J[4, k], J[5, k])
            dn[0, k] = w[1] * ni[2] - w[2] * ni[1]
            dn[1, k] = w[2] * ni[0] - w[0] * ni[2]
            dn[2, k] = w[0] * ni[1] - w[1] * ni[0]
        for a in range(3):
            for c in range(3):
                M[a, c] = mus[i] * H[i, a, c]
            M[a, 3] = g[a]
            M[3, a] = g[a]
        M[3, 3] = 0.0
        for k in range(nq):
            for a in range(3):
                rhs[a, k] = -dn[a, k]
            rhs[3, k] = 0.0
        if not lu_solve_kernel(M, rhs):  # implicit function theorem on the contact conditions
            return depth, dpos, F, U, f, df, dx, peak, -1, True
        for a in range(3):
            for k in range(nq):
                dx[i, a, k] = rhs[a, k]
        D = gg ** 2
        Hg = (H[i, 0, 0] * g[0] + H[i, 0, 1] * g[1] + H[i, 0, 2] * g[2],
              H[i, 1, 0] * g[0] + H[i, 1, 1] * g[1] + H[i, 1, 2] * g[2],
              H[i, 2, 0] * g[0] + H[i, 2, 1] * g[1] + H[i, 2, 2] * g[2])
        gK = ((2 * detH[i] * g[0] * D - (N * 4 * gg) * Hg[0]) / D ** 2,
              (2 * detH[i] * g[1] * D - (N * 4 * gg) * Hg[1]) / D ** 2,
              (2 * detH[i] * g[2] * D - (N * 4 * gg) * Hg[2]) / D ** 2)
        c1 = 2.0 * math.pi * p / sq  # dF/ddelta
        c2 = math.pi * Phi * KG ** -1.5  # -dF/dK_G
        r = (pi[0] - xi[0], pi[1] - xi[1], pi[2] - xi[2])
        for k in range(nq):
            w = (J[3, k], J[4, k], J[5, k])
            dp = (J[0, k] + (w[1] * pi[2] - w[2] * pi[1]), J[1, k] + (w[2] * pi[0] - w[0] * pi[2]),
                  J[2, k] + (w[0] * pi[1] - w[1] * pi[0]))
            dd = ((r[0] * dn[0, k] + r[1] * dn[1, k] + r[2] * dn[2, k])
                  + (ni[0] * dp[0] + ni[1] * dp[1] + ni[2] * dp[2])
                  - (ni[0] * dx[i, 0, k] + ni[1] * dx[i, 1, k] + ni[2] * dx[i, 2, k]))
            dK = gK[0] * dx[i, 0, k] + gK[1] * dx[i, 1, k] + gK[2] * dx[i, 2, k]
            dF = c1 * dd - c2 * dK
            for a in range(3):
                df[i, a, k] = -(ni[a] * dF + F[i] * dn[a, k])
    return depth, dpos, F, U, f, df, dx, peak, -1, False


class ContactParameters(NamedTuple):
    """What :func:`tf_into` reads: the tibia's row in the BodyStack, the plateaus, the warm starts
    (``warm``, ``known``: a :class:`~knee3d.workspace.WarmStart`'s arrays, updated), the cold-start
    samples, the condyles' quadrics and the layers."""

    body: int
    normals_body: np.ndarray
    points_body: np.ndarray
    warm: np.ndarray
    known: np.ndarray
    sample_points: np.ndarray
    sample_normals: np.ndarray
    A: np.ndarray
    b: np.ndarray
    c: np.ndarray
    H: np.ndarray
    adjH: np.ndarray
    detH: np.ndarray
    modulus: np.ndarray
    thickness: np.ndarray
    law: np.ndarray
    max_iter: int
    # outputs of the last evaluation: plateau normals (2, 3), depth, force, peak pressure (2), energy (1),
    # the forces on the tibia (2, 3), their q-derivatives and those of the contact points (2, 3, nq)
    out_normals: np.ndarray
    out_depth: np.ndarray
    out_force: np.ndarray
    out_peak: np.ndarray
    out_energy: np.ndarray
    out_forces: np.ndarray
    out_dforces: np.ndarray
    out_dpoints: np.ndarray


@_jit
def tf_into(p, bodies, tau, dtau, derivatives):
    """:meth:`TibiofemoralContact.evaluate` (no details) and the contact forces' generalized force
    tau = J^T [sum f; sum x x f] (with ``derivatives`` its exact q-derivative) added into ``tau``, ``dtau``.
    Returns 0, or 1 when a contact point is not found or its system is singular, 2 when a layer is
    crushed (nothing added or committed: the caller evaluates by the class, which raises)."""
    bi = p.body
    R, t, J, dJ = bodies.rotation[bi], bodies.translation[bi], bodies.jacobian[bi], bodies.jacobian_derivative[bi]
    (normals, planes, xs, mus, it, ok, res, singular, depth, dpos, F, U, f, df, dx, peak, crushed) = _tf_evaluate(
        R, t, J, p.normals_body, p.points_body, p.warm, p.known, p.sample_points, p.sample_normals, p.A, p.b, p.c, p.H,
        p.adjH, p.detH, p.modulus, p.thickness, p.law, derivatives, p.max_iter)
    if singular or not (ok[0] and ok[1]):
        return 1
    if crushed >= 0:
        return 2
    p.warm[:] = xs
    p.known[:] = True
    p.out_normals[:] = normals
    p.out_depth[:] = depth
    p.out_force[:] = F
    p.out_peak[:] = peak
    p.out_energy[0] = U
    p.out_forces[:] = f
    if derivatives:
        p.out_dforces[:] = df
        p.out_dpoints[:] = dx
    nq = J.shape[1]
    tt, dt = wrench_kernel(J, dJ, xs, f, df, dx, np.zeros(3), np.zeros((3, nq)), derivatives)
    for k in range(nq):
        tau[k] += tt[k]
    if derivatives:
        for k in range(nq):
            for j in range(nq):
                dtau[k, j] += dt[k, j]
    return 0
