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

**Force** (thin elastic layer of total thickness h on a rigid foundation; An et al. 1990,
Blankevoort et al. 1991): p = (K/h) d over the elliptic area where d = delta - x^2/(2R1) -
y^2/(2R2) > 0, K = (1-nu)E/((1+nu)(1-2nu)); integrated in closed form,

    F = pi K delta^2 sqrt(R1 R2) / h = pi K delta^2 / (h sqrt(K_G))

along n through the contact point (R1, R2 the relative principal radii; against a plane they are
the femoral radii, K_G the femoral Gaussian curvature). F = 0 when delta <= 0 (lift-off). The
stored energy U = pi K sqrt(R1 R2) delta^3 / (3h) gives dU/ddelta = F; for a surface of constant
curvature the generalized force is exactly -dU/dq.

The derivative of the force with respect to the tibial coordinates is exact: the motion of the
contact point follows from the implicit function theorem on the contact conditions, and that of
K_G from its closed-form gradient.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numba
import numpy as np

from .errors import ContactError
from .kinematics import BodyState, lu_solve_kernel
from .parameters import COMPARTMENTS, KneeParameters
from .surfaces import Plane, Quadric, QuadricStack

_PERIPHERY = {"medial": -1.0, "lateral": +1.0}
_MAX_STEP_M = 0.005
_TOL_NORMAL = 1e-12
_TOL_GAP_M = 1e-14


def paraboloid_contact_force(delta, aggregate_modulus, layer_thickness, R1, R2):
    """F = pi K delta^2 sqrt(R1 R2) / h for delta > 0, else 0 (closed form of the
    paraboloidal pressure p = (K/h)(delta - x^2/2R1 - y^2/2R2) over its ellipse)."""
    delta = np.asarray(delta, float)
    return np.where(delta > 0, np.pi * aggregate_modulus * delta**2 * np.sqrt(R1 * R2) / layer_thickness, 0.0)


def paraboloid_contact_energy(delta, aggregate_modulus, layer_thickness, R1, R2):
    """U = pi K sqrt(R1 R2) delta^3 / (3 h) for delta > 0 (J)."""
    delta = np.asarray(delta, float)
    return np.where(delta > 0, np.pi * aggregate_modulus * delta**3 * np.sqrt(R1 * R2) / (3 * layer_thickness), 0.0)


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
        self.coefficient = np.pi * self.aggregate_modulus / self.layer_thickness
        # cold-start samples: surface points with their outward normals (shared by knees with the same
        # condyles: perturbing a ligament or a modulus does not re-tessellate)
        self._samples = [_condyle_samples(tuple(params.condyles[c].center_m), tuple(params.condyles[c].semi_axes_m))
                         for c in COMPARTMENTS]
        self._warm = [None, None]
        self._stack = QuadricStack(self.femoral_surfaces)  # both compartments at once
        self._sample_points = np.array([v for v, _ in self._samples])
        self._sample_normals = np.array([g for _, g in self._samples])

    # ------------------------------------------------------------------------------------------
    def find_contact_points(self, normals: np.ndarray, max_iter: int = 50):
        """Solve the contact conditions n + mu grad f(x) = 0, f(x) = 0 for both compartments.

        Newton on (x, mu) from the last solution (warm start), each iterate projected back onto
        the surface; a compartment that fails is retried from the surface sample whose normal
        is closest to -n. Returns (x (2, 3), mu (2,), iterations). Raises ContactError.
        (Compiled: :func:`_tf_find`.)
        """
        st = self._stack
        warm, has_warm = self._warm_arrays()
        x, mu, it, ok, res, singular = _tf_find(np.ascontiguousarray(normals, dtype=float), warm, has_warm,
                                                self._sample_points, self._sample_normals, st.A, st.b, st.c,
                                                st.hessian(), int(max_iter))
        self._check_found(x, it, ok, res, singular)
        return x, mu, it

    def _warm_arrays(self):
        has = np.array([w is not None for w in self._warm])
        return np.array([w if w is not None else (0.0, 0.0, 0.0) for w in self._warm], float), has

    def _check_found(self, x, it, ok, res, singular):
        if singular:
            raise np.linalg.LinAlgError("Singular matrix")
        if not (ok[0] and ok[1]):
            i = int(np.flatnonzero(~ok)[0])
            raise ContactError(f"{self.names[i]} tibiofemoral contact point not found: Newton stopped after "
                               f"{it} iterations at x = [{' '.join(f'{v:.8g}' for v in x[i])}] m with residual "
                               f"{res[i]:.3e}")
        self._warm = [x[0].copy(), x[1].copy()]

    # ------------------------------------------------------------------------------------------
    def evaluate(self, tibia: BodyState, derivatives: bool = True, details: bool = True) -> ContactState:
        """Contact state at the tibial pose; ``details`` adds principal radii and contact ellipses
        (not needed by the residual)."""
        st = self._stack
        warm, has_warm = self._warm_arrays()
        (normals, planes, xs, mus, it, ok, res, singular, depth, dpos, F, U, f, df, dx) = _tf_evaluate(
            tibia.rotation, tibia.translation, tibia.jacobian, self.plane_normals_body, self.plane_points_body, warm,
            has_warm, self._sample_points, self._sample_normals, st.A, st.b, st.c, st._H, st._adjH, st._detH,
            self.coefficient, derivatives, 50)
        self._check_found(xs, it, ok, res, singular)
        if not derivatives:
            df = dx = None
        radii = np.full((2, 2), np.nan)
        dirs = np.full((2, 2, 3), np.nan)
        if details:
            for i in range(2):
                k, d1, d2 = self._stack.principal_curvatures(xs[i], i)
                radii[i], dirs[i] = 1.0 / k, (d1, d2)
            semi = np.sqrt(2 * radii * dpos[:, None])
            area = np.pi * semi[:, 0] * semi[:, 1]
        else:  # (radii unknown)
            semi, area = np.full((2, 2), np.nan), np.full(2, np.nan)
        h = self.layer_thickness
        return ContactState(xs, xs + depth[:, None] * normals, normals, depth, depth / h, radii, dirs, F, semi, area,
                            self.aggregate_modulus * dpos / h, float(U), f, df, dx)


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
                 detH, coef, derivatives, max_iter):
    """TibiofemoralContact.evaluate in one kernel (frame, contact points, forces, derivatives)."""
    normals, planes = _tf_frame(R, t, normals_body, points_body)
    xs, mus, it, ok, res, singular = _tf_find(normals, warm, has_warm, sample_points, sample_normals, A, b, c, H,
                                              max_iter)
    if singular or not ok.all():
        z2 = np.zeros(2)
        z3 = np.zeros((2, 3, J.shape[1]))
        return normals, planes, xs, mus, it, ok, res, singular, z2, z2, z2, 0.0, np.zeros((2, 3)), z3, z3
    depth, dpos, F, U, f, df, dx, singular = _tf_forces(J, normals, planes, xs, mus, A, b, H, adjH, detH, coef,
                                                        derivatives)
    return normals, planes, xs, mus, it, ok, res, singular, depth, dpos, F, U, f, df, dx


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
def _tf_forces(J, normals, planes, xs, mus, A, b, H, adjH, detH, coef, derivatives):
    """Depth delta = n.(p - x), force F = c delta^2 / sqrt(K_G) (delta > 0), energy, forces on the
    tibia and (with ``derivatives``) df/dq and dx/dq (implicit function theorem on the contact
    conditions; d K_G / dx in closed form for a constant Hessian)."""
    m, nq = xs.shape[0], J.shape[1]
    depth = np.empty(m)
    dpos = np.empty(m)
    F = np.empty(m)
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
        _, g = _quadric_value_gradient(A[i], b[i], 0.0, xi)
        gg = g[0] * g[0] + g[1] * g[1] + g[2] * g[2]
        N = 0.0
        for a in range(3):
            for c in range(3):
                N += g[a] * adjH[i, a, c] * g[c]
        KG = N / gg ** 2
        dpos[i] = depth[i] if depth[i] > 0 else 0.0
        sq = math.sqrt(KG)
        ci = coef[i]
        F[i] = ci * dpos[i] ** 2 / sq
        U += ci * dpos[i] ** 3.0 / (3 * sq)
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
            return depth, dpos, F, U, f, df, dx, True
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
        c1 = 2 * ci * dpos[i] / sq
        c2 = 0.5 * ci * dpos[i] ** 2 * KG ** -1.5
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
    return depth, dpos, F, U, f, df, dx, False
