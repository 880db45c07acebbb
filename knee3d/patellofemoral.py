"""Patellofemoral geometry and the rigid patellofemoral contact (a force-element module).

Geometry (packaged in ``knee3d/data/patellofemoral.toml``, the default with curved facets, and
``knee3d/data/patellofemoral-flat.toml``, the same with Kim's flat facets; fitted by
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
* **Patellar facets**, medial and lateral: second-order graphs in P over their tangent planes at the
  facet points, y(u, v) = p + u e_u + v e_v + h n0 with h = -(k_uu u^2 + 2 k_uv u v + k_vv v^2)/2
  (n0 the outward normal, patella -> femur); all curvatures zero is a plane. The default file holds the
  facets fitted to the Lenhart 2015 patellar cartilage; ``patellofemoral-flat.toml`` Kim's (1998) two
  planes meeting at a ridge at 130 deg.
* **Patellar ligament** (apex in P, tibial tuberosity in T) and two soft patellofemoral
  stabilizers (mPFL, lPFL, femur -> patella), lumped from the Lenhart 2015 strands.

Contact (rigid, unilateral), per facet: the groove point x(theta, z) and the facet point y(u, v) satisfy
Kim's conditions (1998, eqs. 1-2), the groove tangents normal to the facet normal n(y) and the facet
tangents normal to x - y:

    n(y) . x_theta = n(y) . x_z = 0,   y_u . (x - y) = y_v . (x - y) = 0,

so x - y = g n(y) along the common normal, with the gap

    g = n(y) . (x - y)      (negative = penetration).

For a plane the facet conditions are linear (y = x - g n) and Newton runs on (theta, z) only; a
curved facet's four conditions are solved by Newton on (theta, z, u, v). The pair is a stationary
point of g over both surfaces, so (envelope theorem) dg/dq = -J^T [n; x x n] and a normal force
lambda >= 0 on the patella (-lambda n at x or y) has the generalized force lambda dg/dq. The Hessian
d2g/dq2 adds the motion of x and of n(y) from the implicit function theorem on the contact conditions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from .errors import ContactError
from .kinematics import KinematicState, cross
from .workspace import WarmStart
from .patellar_facets import (DEFAULT_FILE, FACETS, FLAT_FILE, FacetSurface,  # noqa: F401  (re-exported)
                              PatellarLigament, PatellarStabilizer, PatellofemoralGeometry, facet_into,
                              in_convex_polygon, default_patellofemoral_path, flat_patellofemoral_path,
                              load_patellofemoral)
from .surfaces import eigh_2x2_kernel
from .trochlea import (EXPONENTS, PolarQuarticSurface, cross3, groove_curvatures,  # noqa: F401  (re-exported)
                       groove_shape, point_derivatives_into)

_TOL_TANGENT = 1e-12  # |t . n| / |t| at convergence
_MAX_STEP_THETA = 0.15  # rad per Newton step
_MAX_STEP_Z = 0.004  # m per Newton step


# ----------------------------------------------------------------------------------------------
# compiled kernels (numba; cached on disk): the contact-point Newton and the
# gap derivatives, on scalars and small fixed-size arrays (numpy's per-call overhead dominated here)
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)


@_jit
def _relative_hessian_2x2(n, xuu):
    """A = [n . x_uu] (symmetric 2x2) as (a00, a01, a11)."""
    a00 = n[0] * xuu[0, 0, 0] + n[1] * xuu[1, 0, 0] + n[2] * xuu[2, 0, 0]
    a01 = n[0] * xuu[0, 0, 1] + n[1] * xuu[1, 0, 1] + n[2] * xuu[2, 0, 1]
    a11 = n[0] * xuu[0, 1, 1] + n[1] * xuu[1, 1, 1] + n[2] * xuu[2, 1, 1]
    return a00, a01, a11


@_jit
def _min_eig_2x2(a00, a01, a11):
    """Smaller eigenvalue of [[a00, a01], [a01, a11]]."""
    m = 0.5 * (a00 + a11)
    d = 0.5 * (a00 - a11)
    return m - math.sqrt(d * d + a01 * a01)


@_jit
def _solve_2x2(a00, a01, a10, a11, b0, b1):
    """LU with partial pivoting (as LAPACK getrf/getrs); ok False for an exactly singular matrix."""
    if abs(a10) > abs(a00):
        a00, a01, a10, a11, b0, b1 = a10, a11, a00, a01, b1, b0
    if a00 == 0.0:
        return 0.0, 0.0, False
    l = a10 / a00
    u11 = a11 - l * a01
    if u11 == 0.0:
        return 0.0, 0.0, False
    x1 = (b1 - l * b0) / u11
    x0 = (b0 - a01 * x1) / a00
    return x0, x1, True


@_jit
def _groove_eval(par, n, u, x, xu, xuu):
    """phi = n . x, r = n . x_u (2), |x_u| per column (2), writing x, x_u, x_uu."""
    point_derivatives_into(par, u[0], u[1], x, xu, xuu)
    phi = x[0] * n[0] + x[1] * n[1] + x[2] * n[2]
    r0 = n[0] * xu[0, 0] + n[1] * xu[1, 0] + n[2] * xu[2, 0]
    r1 = n[0] * xu[0, 1] + n[1] * xu[1, 1] + n[2] * xu[2, 1]
    s0 = math.sqrt(xu[0, 0] * xu[0, 0] + xu[1, 0] * xu[1, 0] + xu[2, 0] * xu[2, 0])
    s1 = math.sqrt(xu[0, 1] * xu[0, 1] + xu[1, 1] * xu[1, 1] + xu[2, 1] * xu[2, 1])
    return phi, r0, r1, s0, s1


@_jit
def _outward_dot(xu, n):
    """(x_z x x_theta) / |x_z x x_theta| . n (see PatellofemoralContact._outward)."""
    m0 = xu[1, 1] * xu[2, 0] - xu[2, 1] * xu[1, 0]
    m1 = xu[2, 1] * xu[0, 0] - xu[0, 1] * xu[2, 0]
    m2 = xu[0, 1] * xu[1, 0] - xu[1, 1] * xu[0, 0]
    nm = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    return (m0 / nm) * n[0] + (m1 / nm) * n[1] + (m2 / nm) * n[2]


@_jit
def _pf_newton(par, n, u_start, max_iter, descent):
    """Newton on r(u) = [n . x_theta, n . x_z] = 0 (Kim eq. 1) for one facet from ``u_start``, step
    limited and backtracked on |r|^2 (scaled by |x_u|). With ``descent`` the Hessian A = [n . x_uu]
    is shifted to be positive definite and steps are backtracked on phi = n . x instead, so the
    iteration goes to a local deepest point (convex contact), not a saddle. Returns (u (2,), ok,
    iterations)."""
    u = u_start.copy()
    x = np.empty(3)
    xu = np.empty((3, 2))
    xuu = np.empty((3, 2, 2))
    x1 = np.empty(3)
    xu1 = np.empty((3, 2))
    xuu1 = np.empty((3, 2, 2))
    u1 = np.empty(2)
    phi, r0, r1, s0, s1 = _groove_eval(par, n, u, x, xu, xuu)
    for it in range(max_iter + 1):
        if abs(r0) / s0 < _TOL_TANGENT and abs(r1) / s1 < _TOL_TANGENT and _outward_dot(xu, n) < 0:
            return u, True, it
        if it == max_iter:
            break
        a00, a01, a11 = _relative_hessian_2x2(n, xuu)
        if descent:  # shift A to be positive definite: A = V max(w, floor) V^T, floor 1e-3 of max |w|
            w0, w1, v00, v10, v01, v11 = eigh_2x2_kernel(a00, a01, a11)
            floor = 1e-3 * max(max(abs(w0), abs(w1)), 1e-12)
            f0, f1 = max(w0, floor), max(w1, floor)
            a00 = (v00 * f0) * v00 + (v01 * f1) * v01
            a01 = (v00 * f0) * v10 + (v01 * f1) * v11
            a10 = (v10 * f0) * v00 + (v11 * f1) * v01
            a11 = (v10 * f0) * v10 + (v11 * f1) * v11
        else:
            a10 = a01
        du0, du1, ok = _solve_2x2(a00, a01, a10, a11, r0, r1)
        if not ok:
            return u, False, it
        du0, du1 = -du0, -du1
        lim = max(abs(du0) / _MAX_STEP_THETA, abs(du1) / _MAX_STEP_Z, 1.0)
        du0, du1 = du0 / lim, du1 / lim
        m0 = phi if descent else (r0 / s0) ** 2 + (r1 / s1) ** 2
        step = 1.0
        accepted = False
        for _ in range(30):
            u1[0] = u[0] + step * du0
            u1[1] = u[1] + step * du1
            phi1, q0, q1, t0, t1 = _groove_eval(par, n, u1, x1, xu1, xuu1)
            m1 = phi1 if descent else (q0 / t0) ** 2 + (q1 / t1) ** 2
            if m1 < m0 or (not descent and m0 < 1e-26) or (descent and abs(m1 - m0) < 1e-17):
                accepted = True
                break
            step *= 0.5
        if not accepted:
            return u, False, it
        u[0], u[1] = u1[0], u1[1]
        phi, r0, r1, s0, s1 = phi1, q0, q1, t0, t1
        x, x1 = x1, x  # the accepted iterate's derivatives (swap buffers)
        xu, xu1 = xu1, xu
        xuu, xuu1 = xuu1, xuu
    return u, False, max_iter


@_jit
def _is_convex(par, n, u):
    """Smallest eigenvalue of [n . x_uu] at u > 0 (a strict local deepest point)."""
    x = np.empty(3)
    xu = np.empty((3, 2))
    xuu = np.empty((3, 2, 2))
    point_derivatives_into(par, u[0], u[1], x, xu, xuu)
    a00, a01, a11 = _relative_hessian_2x2(n, xuu)
    return _min_eig_2x2(a00, a01, a11) > 0


@_jit
def _pf_find(par, n, warm, has_warm, sample_u, sample_x, max_iter):
    """The contact point of one facet (see PatellofemoralContact.find_contact_points): Newton from
    the warm start, else descent then Newton from the cold start; a convex solution preferred.
    Returns (u, found, iterations, last iterate)."""
    found = np.empty((3, 2))
    nf = 0
    total = 0
    last = warm.copy()
    for attempt in range(3):
        if attempt == 0 and not has_warm:
            continue
        if attempt == 0:
            u0 = warm.copy()
        else:  # the fitted-domain sample deepest into the facet's half-space (least n . x)
            best, kb = np.inf, 0
            for k in range(sample_x.shape[0]):
                v = sample_x[k, 0] * n[0] + sample_x[k, 1] * n[1] + sample_x[k, 2] * n[2]
                if v < best:
                    best, kb = v, k
            u0 = sample_u[kb].copy()
        u, ok, it = _pf_newton(par, n, u0, max_iter, attempt == 1)
        total += it
        last = u
        if ok:
            found[nf, 0], found[nf, 1] = u[0], u[1]
            nf += 1
            if _is_convex(par, n, u):
                break
    if nf == 0:
        return last, False, total, last
    for k in range(nf):
        if _is_convex(par, n, found[k]):
            return found[k].copy(), True, total, last
    return found[0].copy(), True, total, last


@_jit
def _interp(x, xp, fp):
    """np.interp for one point (xp increasing; clamped to the end values)."""
    n = xp.shape[0]
    if x <= xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    j = 0
    while xp[j + 1] <= x:
        j += 1
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    return slope * (x - xp[j]) + fp[j]


@_jit
def _within(theta, z, t0, t1, st, zlo, zhi):
    lo = _interp(theta, st, zlo)
    hi = _interp(theta, st, zhi)
    return theta >= t0 and theta <= t1 and z >= lo and z <= hi


@_jit
def _pf_gap_derivatives(n, x, xu, xuu, J, dJ, flat, dg, d2g, dxq):
    """dg/dq, d2g/dq2 and dx/dq of the flat facets (rows c with ``flat[c]`` of the outputs (2, nq),
    (2, nq, nq), (2, 3, nq), written in place; see PatellofemoralContact.evaluate)."""
    nq = J.shape[1]
    dn = np.empty((nq, 3))
    dxn = np.empty((nq, 3))
    for c in range(2):
        if not flat[c]:
            continue
        nc = (n[c, 0], n[c, 1], n[c, 2])
        xc = (x[c, 0], x[c, 1], x[c, 2])
        xn = cross3(xc, nc)
        for k in range(nq):
            dg[c, k] = -((nc[0] * J[0, k] + nc[1] * J[1, k] + nc[2] * J[2, k])
                         + (xn[0] * J[3, k] + xn[1] * J[4, k] + xn[2] * J[5, k]))
            w = (J[3, k], J[4, k], J[5, k])
            dn[k, 0], dn[k, 1], dn[k, 2] = cross3(w, nc)
        a00, a01, a11 = _relative_hessian_2x2(n[c], xuu[c])
        for j in range(nq):
            b0 = -(dn[j, 0] * xu[c, 0, 0] + dn[j, 1] * xu[c, 1, 0] + dn[j, 2] * xu[c, 2, 0])
            b1 = -(dn[j, 0] * xu[c, 0, 1] + dn[j, 1] * xu[c, 1, 1] + dn[j, 2] * xu[c, 2, 1])
            du0, du1, _ = _solve_2x2(a00, a01, a01, a11, b0, b1)
            for i in range(3):
                dxq[c, i, j] = xu[c, i, 0] * du0 + xu[c, i, 1] * du1
            p = cross3((dxq[c, 0, j], dxq[c, 1, j], dxq[c, 2, j]), nc)
            q = cross3(xc, (dn[j, 0], dn[j, 1], dn[j, 2]))
            dxn[j, 0], dxn[j, 1], dxn[j, 2] = p[0] + q[0], p[1] + q[1], p[2] + q[2]
        _gap_hessian_into(J, dJ, dn, nc, xn, dxn, d2g[c])


@_jit
def _gap_hessian_into(J, dJ, dn, nc, xn, dxn, out):
    """d2g/dq_k dq_j = -(dn_j . v_k + n . dv_k/dq_j + dw_k/dq_j . (x x n) + w_k . d(x x n)/dq_j) of one
    facet from the motion of its normal (dn (nq, 3)) and of x x n (dxn (nq, 3)), written into out (nq, nq)."""
    nq = J.shape[1]
    for k in range(nq):
        for j in range(nq):
            t1 = dn[j, 0] * J[0, k] + dn[j, 1] * J[1, k] + dn[j, 2] * J[2, k]
            t2 = nc[0] * dJ[0, k, j] + nc[1] * dJ[1, k, j] + nc[2] * dJ[2, k, j]
            t3 = xn[0] * dJ[3, k, j] + xn[1] * dJ[4, k, j] + xn[2] * dJ[5, k, j]
            t4 = J[3, k] * dxn[j, 0] + J[4, k] * dxn[j, 1] + J[5, k] * dxn[j, 2]
            out[k, j] = -(t1 + t2 + t3 + t4)


# curved facets: compiled kernels of the two-surface contact
@_jit
def _pair_residual(par, pw, Ew, k, s, x, xu, xuu, y, yu, n, nu, F, scale):
    """The contact conditions of a groove point x(theta, z) and a facet point y(u, v), s = (theta, z, u, v)
    (Kim 1998 eqs. 1-2): F = [n(y) . x_theta, n(y) . x_z, y_u . (x - y), y_v . (x - y)], written in
    place with the scales |x_theta|, |x_z|, |y_u|, |y_v|; the evaluated geometry too."""
    point_derivatives_into(par, s[0], s[1], x, xu, xuu)
    facet_into(pw, Ew, k, s[2], s[3], y, yu, n, nu)
    for a in range(2):
        F[a] = n[0] * xu[0, a] + n[1] * xu[1, a] + n[2] * xu[2, a]
        F[2 + a] = yu[0, a] * (x[0] - y[0]) + yu[1, a] * (x[1] - y[1]) + yu[2, a] * (x[2] - y[2])
        scale[a] = math.sqrt(xu[0, a] * xu[0, a] + xu[1, a] * xu[1, a] + xu[2, a] * xu[2, a])
        scale[2 + a] = math.sqrt(yu[0, a] * yu[0, a] + yu[1, a] * yu[1, a] + yu[2, a] * yu[2, a])


@_jit
def _pair_jacobian(Ew, k, x, xu, xuu, y, yu, n, nu, Js):
    """dF/ds (4, 4) of :func:`_pair_residual`, written in place:

        [[n . x_ab,       dn/du_d . x_a           ],
         [y_c . x_b,      y_cd . (x - y) - y_c . y_d]],   y_cd . (x - y) = -k_cd n0 . (x - y)."""
    n0d = Ew[0, 2] * (x[0] - y[0]) + Ew[1, 2] * (x[1] - y[1]) + Ew[2, 2] * (x[2] - y[2])
    kk = ((k[0], k[1]), (k[1], k[2]))
    for a in range(2):
        for b in range(2):
            Js[a, b] = n[0] * xuu[0, a, b] + n[1] * xuu[1, a, b] + n[2] * xuu[2, a, b]
            Js[a, 2 + b] = nu[0, b] * xu[0, a] + nu[1, b] * xu[1, a] + nu[2, b] * xu[2, a]
            Js[2 + a, b] = yu[0, a] * xu[0, b] + yu[1, a] * xu[1, b] + yu[2, a] * xu[2, b]
            Js[2 + a, 2 + b] = -kk[a][b] * n0d - (yu[0, a] * yu[0, b] + yu[1, a] * yu[1, b] + yu[2, a] * yu[2, b])


@_jit
def _lu4(A, piv):
    """In-place LU with partial pivoting of a (4, 4) matrix (as LAPACK getrf); False if exactly singular."""
    for c in range(4):
        p = c
        for r in range(c + 1, 4):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        piv[c] = p
        if A[p, c] == 0.0:
            return False
        if p != c:
            for j in range(4):
                A[c, j], A[p, j] = A[p, j], A[c, j]
        for r in range(c + 1, 4):
            A[r, c] /= A[c, c]
            for j in range(c + 1, 4):
                A[r, j] -= A[r, c] * A[c, j]
    return True


@_jit
def _lu4_solve(LU, piv, b):
    """Solve LU x = b in place (b (4,)) with the factors of :func:`_lu4`."""
    for c in range(4):
        p = piv[c]
        if p != c:
            b[c], b[p] = b[p], b[c]
    for r in range(1, 4):
        for j in range(r):
            b[r] -= LU[r, j] * b[j]
    for r in range(3, -1, -1):
        for j in range(r + 1, 4):
            b[r] -= LU[r, j] * b[j]
        b[r] /= LU[r, r]


_TOL_FACET_M = 1e-15  # |y_c . (x - y)| / |y_c| at convergence, plus _TOL_TANGENT |x - y|
_MAX_STEP_UV = 0.004  # m per Newton step on the facet
_MERIT_LENGTH_M = 0.01  # length that makes the facet conditions (m) comparable to the groove's (rad)


@_jit
def _pair_converged(F, scale, x, y, xu, n):
    sep = math.sqrt((x[0] - y[0]) ** 2 + (x[1] - y[1]) ** 2 + (x[2] - y[2]) ** 2)
    tol = _TOL_FACET_M + _TOL_TANGENT * sep
    return (abs(F[0]) / scale[0] < _TOL_TANGENT and abs(F[1]) / scale[1] < _TOL_TANGENT
            and abs(F[2]) / scale[2] < tol and abs(F[3]) / scale[3] < tol and _outward_dot(xu, n) < 0)


@_jit
def _pair_merit(F, scale):
    return ((F[0] / scale[0]) ** 2 + (F[1] / scale[1]) ** 2
            + ((F[2] / scale[2]) ** 2 + (F[3] / scale[3]) ** 2) / (_MERIT_LENGTH_M * _MERIT_LENGTH_M))


@_jit
def _pf_newton4(par, pw, Ew, k, s_start, max_iter):
    """Newton on the four contact conditions F(s) = 0 of :func:`_pair_residual` from ``s_start``, steps
    limited (0.15 rad, 4 mm on the groove, 4 mm on the facet) and backtracked on the scaled |F|^2.
    Returns (s (4,), ok, iterations)."""
    s = s_start.copy()
    s1 = np.empty(4)
    x, xu, xuu = np.empty(3), np.empty((3, 2)), np.empty((3, 2, 2))
    y, yu, n, nu = np.empty(3), np.empty((3, 2)), np.empty(3), np.empty((3, 2))
    F, sc, F1, sc1 = np.empty(4), np.empty(4), np.empty(4), np.empty(4)
    Js = np.empty((4, 4))
    piv = np.empty(4, np.int64)
    ds = np.empty(4)
    _pair_residual(par, pw, Ew, k, s, x, xu, xuu, y, yu, n, nu, F, sc)
    for it in range(max_iter + 1):
        if _pair_converged(F, sc, x, y, xu, n):
            return s, True, it
        if it == max_iter:
            break
        _pair_jacobian(Ew, k, x, xu, xuu, y, yu, n, nu, Js)
        if not _lu4(Js, piv):
            return s, False, it
        for a in range(4):
            ds[a] = -F[a]
        _lu4_solve(Js, piv, ds)
        lim = max(abs(ds[0]) / _MAX_STEP_THETA, abs(ds[1]) / _MAX_STEP_Z, abs(ds[2]) / _MAX_STEP_UV,
                  abs(ds[3]) / _MAX_STEP_UV, 1.0)
        m0 = _pair_merit(F, sc)
        step = 1.0 / lim
        accepted = False
        for _ in range(30):
            for a in range(4):
                s1[a] = s[a] + step * ds[a]
            _pair_residual(par, pw, Ew, k, s1, x, xu, xuu, y, yu, n, nu, F1, sc1)
            if _pair_merit(F1, sc1) < m0 or m0 < 1e-28:
                accepted = True
                break
            step *= 0.5
        if not accepted:
            return s, False, it
        for a in range(4):
            s[a] = s1[a]
            F[a], sc[a] = F1[a], sc1[a]
    return s, False, max_iter


@_jit
def _relative_curvatures(par, x, yu, k, W):
    """Principal curvatures k1 <= k2 (1/m) and unit directions of the groove relative to the curved facet at
    a contact pair: the sum of the two second fundamental forms (each convex positive) on the groove's
    tangent basis T. The facet's, II_f = [-n . y_cd] = [k_cd] / W on (u, v), is carried to T by
    M = T^T [y_u y_v]: K_f = M^-T II_f M^-1."""
    s00, s01, s11, T = groove_shape(par, x)
    m00 = T[0, 0] * yu[0, 0] + T[1, 0] * yu[1, 0] + T[2, 0] * yu[2, 0]
    m01 = T[0, 0] * yu[0, 1] + T[1, 0] * yu[1, 1] + T[2, 0] * yu[2, 1]
    m10 = T[0, 1] * yu[0, 0] + T[1, 1] * yu[1, 0] + T[2, 1] * yu[2, 0]
    m11 = T[0, 1] * yu[0, 1] + T[1, 1] * yu[1, 1] + T[2, 1] * yu[2, 1]
    det = m00 * m11 - m01 * m10
    i00, i01, i10, i11 = m11 / det, -m01 / det, -m10 / det, m00 / det  # M^-1
    b00, b01, b11 = k[0] / W, k[1] / W, k[2] / W
    # K_f = (M^-1)^T II (M^-1)
    q00 = b00 * i00 + b01 * i10
    q01 = b00 * i01 + b01 * i11
    q10 = b01 * i00 + b11 * i10
    q11 = b01 * i01 + b11 * i11
    f00 = i00 * q00 + i10 * q10
    f01 = i00 * q01 + i10 * q11
    f11 = i01 * q01 + i11 * q11
    w0, w1, v00, v10, v01, v11 = eigh_2x2_kernel(s00 + f00, s01 + f01, s11 + f11)
    kr = np.empty(2)
    kr[0], kr[1] = w0, w1
    d1 = np.empty(3)
    d2 = np.empty(3)
    for i in range(3):
        d1[i] = T[i, 0] * v00 + T[i, 1] * v10
        d2[i] = T[i, 0] * v01 + T[i, 1] * v11
    return kr, d1, d2


@_jit
def _pair_is_convex(par, pw, Ew, k, s):
    """k1 > 0 of :func:`_relative_curvatures` at s: a strict local deepest pair (unique contact)."""
    x, xu, xuu = np.empty(3), np.empty((3, 2)), np.empty((3, 2, 2))
    y, yu, n, nu = np.empty(3), np.empty((3, 2)), np.empty(3), np.empty((3, 2))
    point_derivatives_into(par, s[0], s[1], x, xu, xuu)
    W = facet_into(pw, Ew, k, s[2], s[3], y, yu, n, nu)
    kr, _, _ = _relative_curvatures(par, x, yu, k, W)
    return kr[0] > 0


_HOMOTOPY_STEPS = 4  # curvature continuation of the last cold start: k scaled by 1/4, 2/4, 3/4, 1


@_jit
def _pf_find_curved(par, pw, Ew, k, warm, has_warm, sample_u, sample_x, max_iter):
    """The contact pair of one curved facet, s = (theta, z, u, v): Newton from the warm start; if that
    fails or lands on a non-convex pair, a cold start: the groove point for the facet normal at its
    point (u = v = 0) by the plane machinery (:func:`_pf_find` without warm start: deepest sample,
    descent, Newton), the facet point where that groove point projects on the facet's tangent plane,
    then Newton on the four conditions; if that fails too, the same start continued in the curvature
    (k/4, k/2, 3k/4, k). A convex pair is preferred. Returns (s, found, iterations, last iterate)."""
    found = np.empty((3, 4))
    nf = 0
    total = 0
    last = warm.copy()
    s0 = np.empty(4)
    kh = np.empty(3)
    for attempt in range(3):
        if attempt == 0 and not has_warm:
            continue
        if attempt == 0:
            s, ok, it = _pf_newton4(par, pw, Ew, k, warm, max_iter)
        elif attempt == 1:
            n0 = np.empty(3)
            for a in range(3):
                n0[a] = Ew[a, 2]
            ug, okg, it, _ = _pf_find(par, n0, warm[:2].copy(), False, sample_u, sample_x, max_iter)
            total += it
            if not okg:
                break
            x, xu, xuu = np.empty(3), np.empty((3, 2)), np.empty((3, 2, 2))
            point_derivatives_into(par, ug[0], ug[1], x, xu, xuu)
            s0[0], s0[1] = ug[0], ug[1]
            s0[2] = Ew[0, 0] * (x[0] - pw[0]) + Ew[1, 0] * (x[1] - pw[1]) + Ew[2, 0] * (x[2] - pw[2])
            s0[3] = Ew[0, 1] * (x[0] - pw[0]) + Ew[1, 1] * (x[1] - pw[1]) + Ew[2, 1] * (x[2] - pw[2])
            s, ok, it = _pf_newton4(par, pw, Ew, k, s0, max_iter)
        else:
            s, ok, it = s0.copy(), True, 0
            for step in range(1, _HOMOTOPY_STEPS + 1):
                for a in range(3):
                    kh[a] = k[a] * step / _HOMOTOPY_STEPS
                s, ok, i2 = _pf_newton4(par, pw, Ew, kh, s, max_iter)
                it += i2
                if not ok:
                    break
        total += it
        last = s
        if ok:
            for a in range(4):
                found[nf, a] = s[a]
            nf += 1
            if _pair_is_convex(par, pw, Ew, k, s):
                break
    if nf == 0:
        return last, False, total, last
    for j in range(nf):
        if _pair_is_convex(par, pw, Ew, k, found[j]):
            return found[j].copy(), True, total, last
    return found[0].copy(), True, total, last


@_jit
def _pf_gap_derivatives_curved(par, pw, Ew, k, s, J, dJ, c, dg, d2g, dxq):
    """dg/dq, d2g/dq2 and dx/dq of facet ``c`` (rows of the outputs) for a curved facet at the pair s:

        dg_k = -(n . v_k + w_k . (x x n))     (envelope theorem: the pair is stationary for g, x - y || n),
        d2g/dq_k dq_j = -(dn_j . v_k + n . dv_k/dq_j + dw_k/dq_j . (x x n) + w_k . (dx_j x n + x x dn_j)),
        dx_j = x_a dtheta_a/dq_j,  dn_j = w_j x n + n_u du/dq_j,
        dF/ds ds/dq_j = -dF/dq_j  (implicit function theorem on the four conditions, the facet moving
        rigidly: dn = w_j x n, dy = v_j + w_j x y, dy_c = w_j x y_c at fixed s)."""
    nq = J.shape[1]
    x, xu, xuu = np.empty(3), np.empty((3, 2)), np.empty((3, 2, 2))
    y, yu, n, nu = np.empty(3), np.empty((3, 2)), np.empty(3), np.empty((3, 2))
    F, sc = np.empty(4), np.empty(4)
    _pair_residual(par, pw, Ew, k, s, x, xu, xuu, y, yu, n, nu, F, sc)
    Js = np.empty((4, 4))
    piv = np.empty(4, np.int64)
    _pair_jacobian(Ew, k, x, xu, xuu, y, yu, n, nu, Js)
    _lu4(Js, piv)
    nc = (n[0], n[1], n[2])
    xc = (x[0], x[1], x[2])
    yc = (y[0], y[1], y[2])
    r = (x[0] - y[0], x[1] - y[1], x[2] - y[2])
    xn = cross3(xc, nc)
    dn = np.empty((nq, 3))
    dxn = np.empty((nq, 3))
    b = np.empty(4)
    for k_ in range(nq):
        dg[c, k_] = -((nc[0] * J[0, k_] + nc[1] * J[1, k_] + nc[2] * J[2, k_])
                      + (xn[0] * J[3, k_] + xn[1] * J[4, k_] + xn[2] * J[5, k_]))
    for j in range(nq):
        w = (J[3, j], J[4, j], J[5, j])
        vj = (J[0, j], J[1, j], J[2, j])
        wn = cross3(w, nc)
        wy = cross3(w, yc)
        dy = (vj[0] + wy[0], vj[1] + wy[1], vj[2] + wy[2])
        for a in range(2):
            b[a] = -(wn[0] * xu[0, a] + wn[1] * xu[1, a] + wn[2] * xu[2, a])
            wyc = cross3(w, (yu[0, a], yu[1, a], yu[2, a]))
            b[2 + a] = -((wyc[0] * r[0] + wyc[1] * r[1] + wyc[2] * r[2])
                         - (yu[0, a] * dy[0] + yu[1, a] * dy[1] + yu[2, a] * dy[2]))
        _lu4_solve(Js, piv, b)
        for i in range(3):
            dxq[c, i, j] = xu[i, 0] * b[0] + xu[i, 1] * b[1]
            dn[j, i] = wn[i] + nu[i, 0] * b[2] + nu[i, 1] * b[3]
        p = cross3((dxq[c, 0, j], dxq[c, 1, j], dxq[c, 2, j]), nc)
        q = cross3(xc, (dn[j, 0], dn[j, 1], dn[j, 2]))
        dxn[j, 0], dxn[j, 1], dxn[j, 2] = p[0] + q[0], p[1] + q[1], p[2] + q[2]
    _gap_hessian_into(J, dJ, dn, nc, xn, dxn, d2g[c])


# ----------------------------------------------------------------------------------------------
# contact
@dataclass
class PatellofemoralContactState:
    """Per-facet arrays ordered (medial, lateral)."""

    groove_points: np.ndarray  # (2, 3) contact point on the groove, world (F)
    facet_points: np.ndarray  # (2, 3) contact point on the facet, world (for a plane: x's projection on it)
    normals: np.ndarray  # (2, 3) facet normal at the facet point, world, patella -> femur
    gap: np.ndarray  # (2,) m, n . (x_groove - y_facet); negative = penetration
    surface_coordinates: np.ndarray  # (2, 2) (theta rad, z m) of the groove point
    within_fit: np.ndarray  # (2,) bool: groove point inside the fitted (theta, z) domain
    curvatures: np.ndarray  # (2, 2) principal curvatures k1 <= k2 of the groove relative to the facet (1/m)
    principal_directions: np.ndarray  # (2, 2, 3)
    convex: np.ndarray  # (2,) bool: k1 > 0, the contact point is a strict deepest point
    iterations: int
    dgap_dq: np.ndarray | None  # (2, nq)
    d2gap_dq2: np.ndarray | None  # (2, nq, nq)
    dgroove_points_dq: np.ndarray | None  # (2, 3, nq)
    facet_coordinates: np.ndarray  # (2, 2) (u, v) m of the facet point
    facet_within_fit: np.ndarray  # (2,) bool: facet point inside the facet's fitted outline


class PatellofemoralContact:
    """Rigid unilateral contact of the two patellar facets with the two groove portions.

    A flat facet's conditions on the facet point are linear and solved in closed form (the projection of
    the groove point); ``closed_form_flat=False`` solves flat facets as curved ones (four unknowns; tests)."""

    names = FACETS

    def __init__(self, geometry: PatellofemoralGeometry, cold_start_grid: tuple[int, int] = (61, 21),
                 closed_form_flat: bool = True):
        self.geometry = geometry
        self.grooves = geometry.grooves
        self.facet_points_body = np.array([f.point_m for f in geometry.facets])
        self.facet_normals_body = np.array([f.normal for f in geometry.facets])
        self.facet_frames_body = np.array([f.frame for f in geometry.facets])
        self.facet_curvatures = np.array([f.curvatures_per_m for f in geometry.facets], float)
        self._flat = np.array([f.flat and closed_form_flat for f in geometry.facets])
        self._samples = []
        for s in self.grooves:
            th = np.linspace(*s.theta_range_rad, cold_start_grid[0])
            z = np.linspace(*s.z_range_m, cold_start_grid[1])
            T, Z = np.meshgrid(th, z, indexing="ij")
            T, Z = T.ravel(), Z.ravel()
            keep = s.contains(T, Z)
            x, xu, _ = s.point_derivatives(T[keep], Z[keep])
            self._samples.append((np.stack([T[keep], Z[keep]], 1), x, self._outward(xu)))
        # constants of the compiled kernels (both grooves packed; samples and support rows by offsets)
        self._par = [s.kernel_parameters for s in self.grooves]
        self._par2 = np.array(self._par)
        self._sample_u = np.concatenate([u for u, _, _ in self._samples])
        self._sample_x = np.concatenate([x for _, x, _ in self._samples])
        self._sample_off = np.cumsum([0] + [len(u) for u, _, _ in self._samples]).astype(np.int64)
        self._support_theta = np.concatenate([np.array(s.support_theta_rad, float) for s in self.grooves])
        self._support_lo = np.concatenate([np.array(s.support_z_min_m, float) for s in self.grooves])
        self._support_hi = np.concatenate([np.array(s.support_z_max_m, float) for s in self.grooves])
        self._support_off = np.cumsum([0] + [len(s.support_theta_rad) for s in self.grooves]).astype(np.int64)
        self._theta_range = np.array([s.theta_range_rad for s in self.grooves], float)
        self._outline_u = np.concatenate([np.array(f.outline_u_m, float) for f in geometry.facets])
        self._outline_v = np.concatenate([np.array(f.outline_v_m, float) for f in geometry.facets])
        self._outline_off = np.cumsum([0] + [len(f.outline_u_m) for f in geometry.facets]).astype(np.int64)

    def workspace(self) -> WarmStart:
        """The warm starts (theta, z, u, v) of the two facets' contact pairs (one per KneeData)."""
        return WarmStart(2, 4)

    @staticmethod
    def _outward(xu):
        """Outward unit normal x_z x x_theta (theta grows distally, so this points away from the axis)."""
        m = cross(xu[..., 1], xu[..., 0])
        return m / np.linalg.norm(m, axis=-1, keepdims=True)

    def find_contact_points(self, normals: np.ndarray, max_iter: int = 40, workspace: WarmStart | None = None):
        """Groove points (theta, z) whose outward normal is -n, per facet normal n (the contact of a
        plane with normal n): Newton from the warm start; if that fails or lands on a non-convex
        point, descent from the cold start (the deepest fitted sample), then Newton from it; a convex
        solution is preferred. Raises ContactError if none converges. (Compiled: :func:`_pf_find`,
        :func:`_pf_newton`.) The warm start's facet coordinates are kept."""
        us, total = [], 0
        normals = np.asarray(normals, float)
        ws = self.workspace() if workspace is None else workspace
        for i in range(2):
            n = np.ascontiguousarray(normals[i])
            warm = ws.get(i)
            has_warm = warm is not None
            u_s, x_s, _ = self._samples[i]
            u, ok, it, last = _pf_find(self._par[i], n, np.array(warm[:2], float) if has_warm else np.zeros(2),
                                       has_warm, u_s, x_s, max_iter)
            total += it
            if not ok:
                raise ContactError(f"{self.names[i]} patellofemoral contact point not found for facet normal "
                                   f"{_vec(n)}: Newton stopped at (theta, z) = {_vec(last)} after {total} iterations")
            us.append(u)
        for i, u in enumerate(us):
            ws.set(i, np.concatenate([u, ws.values[i, 2:] if ws.known[i] else np.zeros(2)]))
        return np.array(us), total

    def evaluate(self, state: KinematicState, derivatives: bool = True,
                 workspace: WarmStart | None = None) -> PatellofemoralContactState:
        """Contact points, gaps and (exact) gap derivatives at the patellar pose of ``state``.

        Unknowns per facet s = (theta, z) of the groove point x and (u, v) of the facet point y;
        conditions (Kim 1998 eqs. 1-2) n(y) . x_theta = n(y) . x_z = 0 and y_u . (x - y) = y_v . (x - y) = 0,
        so x - y = g n(y) with the gap g = n(y) . (x - y) (a plane: y = x - g n, n constant).
        dg_k = -(n . v_k + w_k . (x x n)) (envelope theorem: the pair is a stationary point of g);
        d2g/dq_k dq_j = -(dn_j . v_k + n . dv_k/dq_j + dw_k/dq_j . (x x n)
                          + w_k . (dx_j x n + x x dn_j)), dn_j = w_j x n + n_u du_j,
        dx_j = x_u dtheta_j with (dtheta_j, du_j) from the implicit function theorem on the four
        conditions (for a plane: [n . x_uu] dtheta_j = -[(w_j x n) . x_u])."""
        body = state.patella
        dJ = body.jacobian_derivative
        if derivatives and dJ is None:
            raise ContactError("patellofemoral d2g/dq2 needs the patella's jacobian_derivative "
                               "(compute the state with derivatives=True, patella=True)")
        ws = self.workspace() if workspace is None else workspace
        has_warm, warm = ws.known.copy(), ws.values.copy()  # (kept as they were if a facet fails)
        (n, y, s, found, iters, last, x, gap, within, curv, dirs, dg, d2g, dx, fwithin) = _pf_state(
            body.rotation, body.translation, body.jacobian, dJ if derivatives else _NO_DJ, derivatives,
            self.facet_frames_body, self.facet_points_body, self.facet_curvatures, self._flat, self._par2, warm,
            has_warm, self._sample_u, self._sample_x, self._sample_off, self._theta_range, self._support_theta,
            self._support_lo, self._support_hi, self._support_off, self._outline_u, self._outline_v,
            self._outline_off, 40)
        for i in range(2):
            if not found[i]:
                raise ContactError(f"{self.names[i]} patellofemoral contact point not found for facet normal "
                                   f"{_vec(n[i])}: Newton stopped at (theta, z, u, v) = {_vec(last[i])} after "
                                   f"{iters[:i + 1].sum()} iterations")
        ws.values[...] = s
        ws.known[...] = True
        if not derivatives:
            dg = d2g = dx = None
        return PatellofemoralContactState(x, y, n, gap, s[:, :2].copy(), within, curv, dirs, curv[:, 0] > 0,
                                          int(iters.sum()), dg, d2g, dx, s[:, 2:].copy(), fwithin)


    def kernel_parameters(self, workspace: WarmStart, body: int, nq: int = 12) -> "FacetParameters":
        """The constants and warm starts :func:`pf_gaps_into` reads (``body``: the patella's row in a
        BodyStack) and its outputs: gaps (2,), dg/dq (2, nq), d2g/dq2 (2, nq, nq)."""
        return FacetParameters(int(body), self.facet_frames_body, self.facet_points_body, self.facet_curvatures,
                               np.asarray(self._flat, bool), self._par2, workspace.values, workspace.known,
                               self._sample_u, self._sample_x, self._sample_off, self._theta_range,
                               self._support_theta, self._support_lo, self._support_hi, self._support_off,
                               self._outline_u, self._outline_v, self._outline_off, 40, np.zeros(2),
                               np.zeros((2, nq)), np.zeros((2, nq, nq)), np.zeros((3, 2, 3)), np.zeros((2, 2)),
                               np.zeros((2, 2, 3)), np.zeros((2, 2), bool), np.zeros(1, np.int64),
                               np.zeros((2, 3, nq)))

    def state_from(self, p: "FacetParameters", derivatives: bool) -> PatellofemoralContactState:
        """The :class:`PatellofemoralContactState` of the last :func:`pf_gaps_into` on ``p`` (copies)."""
        x, y, n = (p.out_points[i].copy() for i in range(3))
        s, curv = p.warm.copy(), p.out_curvatures.copy()
        return PatellofemoralContactState(x, y, n, p.gap.copy(), s[:, :2].copy(), p.out_within[0].copy(), curv,
                                          p.out_directions.copy(), curv[:, 0] > 0, int(p.out_iterations[0]),
                                          p.dgap.copy() if derivatives else None,
                                          p.d2gap.copy() if derivatives else None,
                                          p.out_dpoints.copy() if derivatives else None, s[:, 2:].copy(),
                                          p.out_within[1].copy())

_NO_DJ = np.zeros((6, 12, 12))


def _vec(x) -> str:
    """A short vector for messages (numpy's array printing costs ~0.1 ms, and the solvers' line
    searches raise these errors often)."""
    return "[" + " ".join(f"{v:.8g}" for v in x) + "]"


@_jit
def _pf_state(R, t, J, dJ, derivatives, frames_body, points_body, curvatures, flat, par2, warm, has_warm, sample_u,
              sample_x, sample_off, theta_range, support_theta, support_lo, support_hi, support_off, outline_u,
              outline_v, outline_off, max_iter):
    """PatellofemoralContact.evaluate in one kernel: facet frames and points in F, contact pairs (warm
    start, then cold starts; flat facets by the plane kernels, curved ones by the four-unknown ones),
    groove point derivatives, gaps, fitted-domain flags, principal relative curvatures and (with
    ``derivatives``) the gap derivatives."""
    Ew = np.empty((2, 3, 3))
    n = np.empty((2, 3))
    p = np.empty((2, 3))
    for i in range(2):
        for a in range(3):
            for b in range(3):
                Ew[i, a, b] = frames_body[i, 0, b] * R[a, 0] + frames_body[i, 1, b] * R[a, 1] + \
                    frames_body[i, 2, b] * R[a, 2]
            n[i, a] = Ew[i, a, 2]
            p[i, a] = (points_body[i, 0] * R[a, 0] + points_body[i, 1] * R[a, 1] + points_body[i, 2] * R[a, 2]) + t[a]
    s = np.zeros((2, 4))
    last = np.zeros((2, 4))
    found = np.zeros(2, np.bool_)
    iters = np.zeros(2, np.int64)
    x = np.zeros((2, 3))
    y = np.zeros((2, 3))
    xu = np.zeros((2, 3, 2))
    xuu = np.zeros((2, 3, 2, 2))
    gap = np.zeros(2)
    within = np.zeros(2, np.bool_)
    fwithin = np.zeros(2, np.bool_)
    curv = np.zeros((2, 2))
    dirs = np.zeros((2, 2, 3))
    nq = J.shape[1]
    dg, d2g, dx = np.zeros((2, nq)), np.zeros((2, nq, nq)), np.zeros((2, 3, nq))
    yu = np.empty((3, 2))
    nu = np.empty((3, 2))
    for i in range(2):
        lo, hi = sample_off[i], sample_off[i + 1]
        if flat[i]:
            ui, ok, it, li = _pf_find(par2[i], n[i], warm[i, :2].copy(), has_warm[i], sample_u[lo:hi],
                                      sample_x[lo:hi], max_iter)
            last[i, 0], last[i, 1] = li[0], li[1]
        else:
            ui, ok, it, li = _pf_find_curved(par2[i], p[i], Ew[i], curvatures[i], warm[i], has_warm[i],
                                             sample_u[lo:hi], sample_x[lo:hi], max_iter)
            for a in range(4):
                last[i, a] = li[a]
        iters[i] = it
        if not ok:
            return n, y, s, found, iters, last, x, gap, within, curv, dirs, dg, d2g, dx, fwithin
        found[i] = True
        s[i, 0], s[i, 1] = ui[0], ui[1]
        point_derivatives_into(par2[i], ui[0], ui[1], x[i], xu[i], xuu[i])
        if flat[i]:
            gap[i] = n[i, 0] * (x[i, 0] - p[i, 0]) + n[i, 1] * (x[i, 1] - p[i, 1]) + n[i, 2] * (x[i, 2] - p[i, 2])
            for a in range(3):
                y[i, a] = x[i, a] - gap[i] * n[i, a]
            for c in range(2):
                s[i, 2 + c] = Ew[i, 0, c] * (y[i, 0] - p[i, 0]) + Ew[i, 1, c] * (y[i, 1] - p[i, 1]) + \
                    Ew[i, 2, c] * (y[i, 2] - p[i, 2])
            k, d1, d2 = groove_curvatures(par2[i], x[i])
        else:
            s[i, 2], s[i, 3] = ui[2], ui[3]
            W = facet_into(p[i], Ew[i], curvatures[i], ui[2], ui[3], y[i], yu, n[i], nu)
            gap[i] = n[i, 0] * (x[i, 0] - y[i, 0]) + n[i, 1] * (x[i, 1] - y[i, 1]) + n[i, 2] * (x[i, 2] - y[i, 2])
            k, d1, d2 = _relative_curvatures(par2[i], x[i], yu, curvatures[i], W)
            if derivatives:
                _pf_gap_derivatives_curved(par2[i], p[i], Ew[i], curvatures[i], ui, J, dJ, i, dg, d2g, dx)
        so, se = support_off[i], support_off[i + 1]
        within[i] = _within(ui[0], ui[1], theta_range[i, 0], theta_range[i, 1], support_theta[so:se],
                            support_lo[so:se], support_hi[so:se])
        oo, oe = outline_off[i], outline_off[i + 1]
        fwithin[i] = in_convex_polygon(s[i, 2], s[i, 3], outline_u[oo:oe], outline_v[oo:oe])
        for a in range(3):
            dirs[i, 0, a] = d1[a]
            dirs[i, 1, a] = d2[a]
        curv[i, 0], curv[i, 1] = k[0], k[1]
    if derivatives:
        _pf_gap_derivatives(n, x, xu, xuu, J, dJ, flat, dg, d2g, dx)
    return n, y, s, found, iters, last, x, gap, within, curv, dirs, dg, d2g, dx, fwithin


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
    ws = contact.workspace()  # warm starts along this construction only
    for it in range(max_iter):
        st = kinematics.compute(q)
        cs = contact.evaluate(st, workspace=ws)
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


class FacetParameters(NamedTuple):
    """What :func:`pf_gaps_into` reads (the arrays of :meth:`PatellofemoralContact.evaluate`, the warm
    starts ``warm``/``known`` updated) and writes (``gap``, ``dgap``, ``d2gap``)."""

    body: int
    frames_body: np.ndarray
    points_body: np.ndarray
    curvatures: np.ndarray
    flat: np.ndarray
    par2: np.ndarray
    warm: np.ndarray
    known: np.ndarray
    sample_u: np.ndarray
    sample_x: np.ndarray
    sample_off: np.ndarray
    theta_range: np.ndarray
    support_theta: np.ndarray
    support_lo: np.ndarray
    support_hi: np.ndarray
    support_off: np.ndarray
    outline_u: np.ndarray
    outline_v: np.ndarray
    outline_off: np.ndarray
    max_iter: int
    gap: np.ndarray
    dgap: np.ndarray
    d2gap: np.ndarray
    # outputs of the last evaluation: groove points, facet points, normals (3, 2, 3); relative
    # curvatures (2, 2) and directions (2, 2, 3); within the groove's and the facet's fits (2, 2);
    # the inner iterations; d(groove point)/dq (2, 3, nq)
    out_points: np.ndarray
    out_curvatures: np.ndarray
    out_directions: np.ndarray
    out_within: np.ndarray
    out_iterations: np.ndarray
    out_dpoints: np.ndarray


@_jit
def pf_gaps_into(p, bodies, derivatives):
    """The facets' gaps g (2,) and dg/dq (2, nq) (with ``derivatives`` also d2g/dq2; without, dg/dq
    by the envelope theorem -J^T [n; x x n]) into ``p.gap``, ``p.dgap``, ``p.d2gap``, the warm starts
    updated. Returns 0, or 1 when a contact pair is not found (nothing committed: the caller
    evaluates by :meth:`PatellofemoralContact.evaluate`, which raises)."""
    bi = p.body
    R, t, J, dJ = bodies.rotation[bi], bodies.translation[bi], bodies.jacobian[bi], bodies.jacobian_derivative[bi]
    (n, y, s, found, iters, last, x, gap, within, curv, dirs, dg, d2g, dx, fwithin) = _pf_state(
        R, t, J, dJ, derivatives, p.frames_body, p.points_body, p.curvatures, p.flat, p.par2, p.warm.copy(),
        p.known.copy(), p.sample_u, p.sample_x, p.sample_off, p.theta_range, p.support_theta, p.support_lo,
        p.support_hi, p.support_off, p.outline_u, p.outline_v, p.outline_off, p.max_iter)
    if not (found[0] and found[1]):
        return 1
    p.warm[:] = s
    p.known[:] = True
    p.out_points[0] = x
    p.out_points[1] = y
    p.out_points[2] = n
    p.out_curvatures[:] = curv
    p.out_directions[:] = dirs
    p.out_within[0] = within
    p.out_within[1] = fwithin
    p.out_iterations[0] = iters[0] + iters[1]
    if derivatives:
        p.out_dpoints[:] = dx
    nq = J.shape[1]
    for i in range(2):
        p.gap[i] = gap[i]
        if derivatives:
            for k in range(nq):
                p.dgap[i, k] = dg[i, k]
                for j in range(nq):
                    p.d2gap[i, k, j] = d2g[i, k, j]
        else:
            c0 = x[i, 1] * n[i, 2] - x[i, 2] * n[i, 1]
            c1 = x[i, 2] * n[i, 0] - x[i, 0] * n[i, 2]
            c2 = x[i, 0] * n[i, 1] - x[i, 1] * n[i, 0]
            for k in range(nq):
                p.dgap[i, k] = -(n[i, 0] * J[0, k] + n[i, 1] * J[1, k] + n[i, 2] * J[2, k]
                                 + c0 * J[3, k] + c1 * J[4, k] + c2 * J[5, k])
    return 0
