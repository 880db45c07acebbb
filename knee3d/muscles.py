"""Musculotendon paths (with wrapping), moment arms and the isometric Hill equation.

Paths (Lenhart et al. 2015 geometry, ``muscle_parameters``): each muscle is a chain of fixed
points on the femur (F), tibia (T) or patella (P); a segment may wrap over a cylinder or an
ellipsoid fixed to a body. For every muscle the musculotendon length L_MT(q), its gradient dL/dq
(the moment arm about coordinate q_k is r_k = -dL/dq_k, "tendon excursion") and its Hessian
d2L/dq2 are computed analytically; nothing here uses finite differences.

* straight segment: l = |x_b - x_a|, dl = e.(dx_b - dx_a), e the unit vector;
* cylinder (axis z, radius R): the shortest path is tangent line + geodesic helix + tangent line.
  Unrolling the cylinder gives the closed form l = sqrt(H^2 + Z^2), H = l_1 + R*theta + l_2
  (in the cross-section: l_i = sqrt(rho_i^2 - R^2) tangent lengths, theta the wrapped arc angle),
  Z = z_2 - z_1; its gradient and Hessian are derived in closed form (docs/muscles.md);
* ellipsoid: the geodesic is approximated by the shortest "equal-chord" path: N+1 vertices on
  the surface with L = |p1 - y_0| + sqrt(N sum |y_{k+1} - y_k|^2) + |y_N - p2| minimized over the
  vertices (Cauchy-Schwarz makes the minimizer an equally spaced inscribed polygon of the
  geodesic; error O(1/N^2)). L is the exact value of a smooth minimization, so by the envelope
  theorem dL/dp = unit tangents, and d2L/dp2 = F_pp - F_py F_yy^-1 F_yp (exact for that L).
  Solved per wrapped segment by Newton from the warm start plus a first-order predictor, with a
  damped-Newton fallback (docs/muscles.md, section 2). The vertex Hessian is block tridiagonal
  (2x2 blocks) minus a rank-one term: it is factored in O(N) (band Cholesky + Sherman-Morrison),
  which is also the positive-definiteness test.

The Hill model is :class:`HillModel` (Zajac 1989; Thelen 2003 curves; linear tendon).

Speed: the per-point and per-segment algebra runs in numba kernels (``@_jit``, cached on disk
under ``__pycache__``: the first use in a fresh checkout compiles them, later processes load
them); the Python layer keeps the warm starts, the fallbacks and the error messages.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from .errors import Knee3dError
from .kinematics import NQ, KinematicState, lu_solve_kernel
from .muscle_curves import active_force_length_curve, bezier_value, fiber_force_length_curve
from .muscle_parameters import HillConstants, MuscleSet

# compiled kernels: cached on disk (first use in a fresh checkout compiles them once); IEEE division
# semantics (inf/nan, as numpy) instead of Python's ZeroDivisionError
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

_EPS = float(np.finfo(float).eps)
PENALTY = 1.0e4  # m; guard of the ellipsoid path's end segments (inactive at solutions)
BODY_INDEX = {"femur": 0, "tibia": 1, "patella": 2}


class MuscleSolveError(Knee3dError, RuntimeError):
    """The isometric Hill equation (or a wrap-path minimization) did not converge."""


# ----------------------------------------------------------------------------------------------
# Lenhart 2015 coordinates -> knee3d q

def lenhart_pose_to_q(knee_flex_rad: float, pf_flex_rad: float, *, knee_add_rad: float = 0.0,
                      knee_rot_rad: float = 0.0, knee_translation_m=(0.0, 0.0, 0.0),
                      pf_rot_rad: float = 0.0, pf_tilt_rad: float = 0.0,
                      pf_translation_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """knee3d q (12,) from the coordinates of Lenhart's ``knee_r`` and ``pf_r`` CustomJoints.

    Both joints have parent femur_distal_r (= F) and apply, as knee3d, translations along the
    parent's axes (knee_tx/ty/tz, pf_tx/ty/tz) and the body-fixed rotations Rz(-flex) Rx(.) Ry(.)
    (knee_add about x, knee_rot about y; pf_rot about x, pf_tilt about y). So the map is the
    identity: q = (knee_t, knee_flex, knee_add, knee_rot, pf_t, pf_flex, pf_rot, pf_tilt).
    The patella does not move with knee flexion in that model (its joint hangs from the femur).
    Lenhart's default pf translation is (0.053, 0.005, 0.004) m; the OpenSim reference table
    (``tests/fixtures``) sets every coordinate other than the flexions to 0, i.e. translation 0.
    """
    q = np.zeros(NQ)
    q[0:3] = knee_translation_m
    q[3:6] = (knee_flex_rad, knee_add_rad, knee_rot_rad)
    q[6:9] = pf_translation_m
    q[9:12] = (pf_flex_rad, pf_rot_rad, pf_tilt_rad)
    return q


def rotation_xyz(angles) -> np.ndarray:
    """Body-fixed X-Y-Z rotation Rx(a) Ry(b) Rz(c) (OpenSim ``xyz_body_rotation``)."""
    a, b, c = angles
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rzm = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rx @ ry @ rzm


# ----------------------------------------------------------------------------------------------
# small-vector helpers of the compiled kernels

@_jit
def _cross3(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


# ----------------------------------------------------------------------------------------------
# point kinematics (compiled)

@_jit
def _path_points(local, body, Rt, tt, Jt, dJt, Rp, tp, Jp, dJp, second_order):
    """World positions x (m,3), dx/dq (m,3,n) and d2x/dq2 (m,3,n,n) of body-fixed points.

    x = R p + t, dx_k = v_k + omega_k x x, d2x/dq_k dq_j = dv_k/dq_j + domega_k/dq_j x x +
    omega_k x dx/dq_j (dJ[:, k, j] = dJ_k/dq_j); femur points (body 0) do not move. Only the
    columns of the point's own chain are computed (the others are structurally zero).
    """
    m = local.shape[0]
    n = Jt.shape[1]
    x = np.empty((m, 3))
    dx = np.zeros((m, 3, n))
    d2x = np.zeros((m, 3, n, n)) if second_order else np.zeros((1, 3, n, n))
    for i in range(m):
        b = body[i]
        p = local[i]
        if b == 0:
            x[i, 0], x[i, 1], x[i, 2] = p[0], p[1], p[2]
            continue
        R, t, J, dJ = (Rt, tt, Jt, dJt) if b == 1 else (Rp, tp, Jp, dJp)
        c0 = 0 if b == 1 else 6  # the chain's columns (tibia 0-5, patella 6-11)
        for a in range(3):
            x[i, a] = (p[0] * R[a, 0] + p[1] * R[a, 1] + p[2] * R[a, 2]) + t[a]
        xi = (x[i, 0], x[i, 1], x[i, 2])
        for k in range(c0, c0 + 6):
            w = (J[3, k], J[4, k], J[5, k])
            c = _cross3(w, xi)
            for a in range(3):
                dx[i, a, k] = J[a, k] + c[a]
        if second_order:
            for k in range(c0, c0 + 6):
                w = (J[3, k], J[4, k], J[5, k])
                for j in range(c0, c0 + 6):
                    dw = (dJ[3, k, j], dJ[4, k, j], dJ[5, k, j])
                    c1 = _cross3(dw, xi)
                    c2 = _cross3(w, (dx[i, 0, j], dx[i, 1, j], dx[i, 2, j]))
                    for a in range(3):
                        d2x[i, a, k, j] = (dJ[a, k, j] + c1[a]) + c2[a]
    return x, dx, d2x


@_jit
def _straight_segments(x, dx, d2x, sa, sb, sm, lo, hi, L, dL, d2L, second_order):
    """Add the straight segments a->b: l = |x_b - x_a|, dl = e . D (D = dx_b - dx_a),
    d2l = (D - e dl)^T D / l + e . (d2x_b - d2x_a), to the muscles' L, dL, d2L; columns outside
    [lo, hi) (the chains the two points move with) are structurally zero and skipped."""
    n = dx.shape[2]
    D = np.empty((3, n))
    PD = np.empty((3, n))
    dls = np.empty(n)
    for s in range(sa.shape[0]):
        a, b, mu = sa[s], sb[s], sm[s]
        c0, c1 = lo[s], hi[s]
        d0, d1, d2 = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
        ls = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        e = (d0 / ls, d1 / ls, d2 / ls)
        for k in range(c0, c1):
            for c in range(3):
                D[c, k] = dx[b, c, k] - dx[a, c, k]
            dls[k] = e[0] * D[0, k] + e[1] * D[1, k] + e[2] * D[2, k]
        L[mu] += ls
        for k in range(c0, c1):
            dL[mu, k] += dls[k]
        if second_order:
            for k in range(c0, c1):
                for c in range(3):
                    PD[c, k] = D[c, k] - e[c] * dls[k]
            for k in range(c0, c1):
                for j in range(c0, c1):
                    h = (PD[0, k] * D[0, j] + PD[1, k] * D[1, j] + PD[2, k] * D[2, j]) / ls
                    h += (e[0] * (d2x[b, 0, k, j] - d2x[a, 0, k, j]) + e[1] * (d2x[b, 1, k, j] - d2x[a, 1, k, j])
                          + e[2] * (d2x[b, 2, k, j] - d2x[a, 2, k, j]))
                    d2L[mu, k, j] += h


@_jit
def _wrap_coordinates(x, dx, d2x, ends, wbody, R0, c0, lo, hi, Rt, tt, Jt, dJt, Rp, tp, Jp, dJp,
                      second_order):
    """Coordinates u = R0^T (R_W^T (x - t_W) - c0) of the wrap segments' end points in their wrap
    frames (fixed to body W; femur = world), and du/dq, d2u/dq2: with P_k = v_k + omega_k x x (the
    velocity of W's point at x), du_k = R0^T R_W^T (dx_k - P_k) and d2u_kj = R0^T R_W^T
    (-omega_j x (dx_k - P_k) + d2x_kj - dv_k/dq_j - domega_k/dq_j x x - omega_k x dx_j).
    Returns u (nw,2,3), U (nw,2,3,n), d2U (nw,2,3,n,n); columns outside the wrap's [lo, hi) (the
    chains its end points and W move with) are structurally zero and skipped."""
    nw = ends.shape[0]
    n = dx.shape[2]
    u = np.empty((nw, 2, 3))
    U = np.zeros((nw, 2, 3, n))
    d2U = np.zeros((nw, 2, 3, n, n)) if second_order else np.zeros((1, 2, 3, n, n))
    M = np.empty((3, 3))
    A = np.empty((3, n))
    inner = np.empty((3, n, n))
    for w in range(nw):
        Rw = R0[w]
        wb = wbody[w]
        k0, k1 = lo[w], hi[w]
        for e in range(2):
            i = ends[w, e]
            xi = (x[i, 0], x[i, 1], x[i, 2])
            if wb == 0:
                for b in range(3):
                    u[w, e, b] = ((xi[0] - c0[w, 0]) * Rw[0, b] + (xi[1] - c0[w, 1]) * Rw[1, b]
                                  + (xi[2] - c0[w, 2]) * Rw[2, b])
                for b in range(3):
                    for k in range(k0, k1):
                        U[w, e, b, k] = Rw[0, b] * dx[i, 0, k] + Rw[1, b] * dx[i, 1, k] + Rw[2, b] * dx[i, 2, k]
                if second_order:
                    for b in range(3):
                        for k in range(k0, k1):
                            for j in range(k0, k1):
                                d2U[w, e, b, k, j] = (Rw[0, b] * d2x[i, 0, k, j] + Rw[1, b] * d2x[i, 1, k, j]
                                                      + Rw[2, b] * d2x[i, 2, k, j])
                continue
            RW, tW, J, dJ = (Rt, tt, Jt, dJt) if wb == 1 else (Rp, tp, Jp, dJp)
            for a in range(3):
                for b in range(3):
                    M[a, b] = RW[a, 0] * Rw[0, b] + RW[a, 1] * Rw[1, b] + RW[a, 2] * Rw[2, b]
            for b in range(3):
                u[w, e, b] = (((xi[0] - tW[0]) * M[0, b] + (xi[1] - tW[1]) * M[1, b] + (xi[2] - tW[2]) * M[2, b])
                              - (c0[w, 0] * Rw[0, b] + c0[w, 1] * Rw[1, b] + c0[w, 2] * Rw[2, b]))
            for k in range(k0, k1):
                c = _cross3((J[3, k], J[4, k], J[5, k]), xi)
                for a in range(3):
                    A[a, k] = dx[i, a, k] - (J[a, k] + c[a])
            for b in range(3):
                for k in range(k0, k1):
                    U[w, e, b, k] = M[0, b] * A[0, k] + M[1, b] * A[1, k] + M[2, b] * A[2, k]
            if second_order:
                for k in range(k0, k1):
                    wk = (J[3, k], J[4, k], J[5, k])
                    for j in range(k0, k1):
                        wj = (J[3, j], J[4, j], J[5, j])
                        c1 = _cross3(wj, (A[0, k], A[1, k], A[2, k]))
                        c2 = _cross3((dJ[3, k, j], dJ[4, k, j], dJ[5, k, j]), xi)
                        c3 = _cross3(wk, (dx[i, 0, j], dx[i, 1, j], dx[i, 2, j]))
                        for a in range(3):
                            inner[a, k, j] = ((((-c1[a]) + d2x[i, a, k, j]) - dJ[a, k, j]) - c2[a]) - c3[a]
                for b in range(3):
                    for k in range(k0, k1):
                        for j in range(k0, k1):
                            d2U[w, e, b, k, j] = (M[0, b] * inner[0, k, j] + M[1, b] * inner[1, k, j]
                                                  + M[2, b] * inner[2, k, j])
    return u, U, d2U


@_jit
def _add_wraps(L, dL, d2L, wm, lo, hi, lw, gw, hw, U, d2U, second_order):
    """Add the wrapped segments: l, dl = g . U, d2l = U^T h U + g . d2U (U = du/dq of the 6 end
    coordinates; only the columns [lo, hi) of each wrap are non-zero)."""
    nw = wm.shape[0]
    n = U.shape[3]
    Uf = np.empty((6, n))
    HU = np.empty((6, n))
    for w in range(nw):
        mu = wm[w]
        k0, k1 = lo[w], hi[w]
        for e in range(2):
            for b in range(3):
                for k in range(k0, k1):
                    Uf[3 * e + b, k] = U[w, e, b, k]
        L[mu] += lw[w]
        for k in range(k0, k1):
            s = 0.0
            for a in range(6):
                s += gw[w, a] * Uf[a, k]
            dL[mu, k] += s
        if second_order:
            for a in range(6):
                for j in range(k0, k1):
                    s = 0.0
                    for b in range(6):
                        s += hw[w, a, b] * Uf[b, j]
                    HU[a, j] = s
            for k in range(k0, k1):
                for j in range(k0, k1):
                    s = 0.0
                    for a in range(6):
                        s += Uf[a, k] * HU[a, j]
                    t = 0.0
                    for e in range(2):
                        for b in range(3):
                            t += gw[w, 3 * e + b] * d2U[w, e, b, k, j]
                    d2L[mu, k, j] += s + t


# ----------------------------------------------------------------------------------------------
# wrapping surfaces: length f(p1, p2) with gradient (6,) and Hessian (6, 6) in the local frame

@_jit
def _straight_kernel(p1, p2, g, H):
    """l = |p2 - p1|, g = (-e, e), H = [[P, -P], [-P, P]] with P = (I - e e^T) / l."""
    d0, d1, d2 = p2[0] - p1[0], p2[1] - p1[1], p2[2] - p1[2]
    l = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    e = (d0 / l, d1 / l, d2 / l)
    for a in range(3):
        g[a] = -e[a]
        g[3 + a] = e[a]
        for b in range(3):
            P = ((1.0 if a == b else 0.0) - e[a] * e[b]) / l
            H[a, b] = P
            H[3 + a, 3 + b] = P
            H[a, 3 + b] = -P
            H[3 + a, b] = -P
    return l


def _straight(p1, p2):
    g = np.empty(6)
    H = np.empty((6, 6))
    l = _straight_kernel(np.asarray(p1, float), np.asarray(p2, float), g, H)
    return l, g, H


_QUADRANTS = {"all": (0, 1.0), "x": (1, 1.0), "+x": (1, 1.0), "-x": (1, -1.0), "y": (2, 1.0), "+y": (2, 1.0),
              "-y": (2, -1.0)}  # (0: none, 1: x, 2: y; sign)


@_jit
def _cylinder_kernel(p1, p2, R, q_axis, q_sign, length, g, hess, tangents):
    """Shortest path around a cylinder (see :func:`cylinder_wrap`); writes g (6,), hess (6,6) and
    the tangent points (2,3); returns (l, active). ``q_axis``: 0 none, 1 x, 2 y; ``length`` <= 0:
    unbounded."""
    rho0, rho1 = math.hypot(p1[0], p1[1]), math.hypot(p2[0], p2[1])
    if rho0 <= R or rho1 <= R:  # an end point inside the cylinder: OpenSim does not wrap either
        return _straight_kernel(p1, p2, g, hess), False
    phi0, phi1 = math.atan2(p1[1], p1[0]), math.atan2(p2[1], p2[0])
    al0, al1 = math.acos(R / rho0), math.acos(R / rho1)
    two_pi = 2 * np.pi
    c_s = np.empty(2)
    c_dphi = np.empty(2)
    c_theta = np.empty(2)
    c_mid = np.empty(2)
    for c in range(2):
        s = 1.0 if c == 0 else -1.0
        dphi = (s * (phi1 - phi0)) % two_pi
        theta = dphi - al0 - al1
        c_s[c], c_dphi[c], c_theta[c], c_mid[c] = s, dphi, theta, phi0 + s * (al0 + 0.5 * theta)
    short = 0 if c_dphi[0] <= c_dphi[1] else 1
    if q_axis == 0:
        pick = short
        if c_theta[pick] <= 0.0:
            return _straight_kernel(p1, p2, g, hess), False
    else:
        ux, uy = (q_sign, 0.0) if q_axis == 1 else (0.0, q_sign)
        pick = -1
        for c in range(2):
            if math.cos(c_mid[c]) * ux + math.sin(c_mid[c]) * uy > 0.0:
                if pick < 0 or c_dphi[c] < c_dphi[pick]:
                    pick = c
        if pick < 0:
            pick = short
        if pick == short and c_theta[pick] <= 0.0:
            return _straight_kernel(p1, p2, g, hess), False
    s, theta = c_s[pick], c_theta[pick]
    lt0, lt1 = math.sqrt(rho0 ** 2 - R ** 2), math.sqrt(rho1 ** 2 - R ** 2)
    H = lt0 + lt1 + R * theta
    Z = p2[2] - p1[2]
    L = math.hypot(H, Z)
    a1, a2 = phi0 + s * al0, phi1 - s * al1
    z1 = p1[2] + Z * lt0 / H
    z2 = p1[2] + Z * (lt0 + R * theta) / H
    tangents[0, 0], tangents[0, 1], tangents[0, 2] = R * math.cos(a1), R * math.sin(a1), z1
    tangents[1, 0], tangents[1, 1], tangents[1, 2] = R * math.cos(a2), R * math.sin(a2), z2
    if length > 0 and abs(z1) > 0.5 * length and abs(z2) > 0.5 * length:
        return _straight_kernel(p1, p2, g, hess), False
    # gradient/Hessian of H (separable: h(rho_1) + h(rho_2) + R s (phi_2 - phi_1))
    gH = np.zeros(6)
    HH = np.zeros((6, 6))
    for i in range(2):
        p = p1 if i == 0 else p2
        sg = -1.0 if i == 0 else 1.0
        r = rho0 if i == 0 else rho1
        lt = lt0 if i == 0 else lt1
        x, y = p[0], p[1]
        rh = (x / r, y / r)
        r2 = r ** 2
        r4 = r ** 4
        dph = (-y / r2, x / r2)
        d2ph = ((2 * x * y / r4, (y * y - x * x) / r4), ((y * y - x * x) / r4, -2 * x * y / r4))
        h1 = lt / r
        h2 = R * R / (lt * r * r)
        o = 3 * i
        for a in range(2):
            gH[o + a] = h1 * rh[a] + sg * R * s * dph[a]
            for b in range(2):
                HH[o + a, o + b] = (h2 * (rh[a] * rh[b]) + h1 * ((1.0 if a == b else 0.0) - rh[a] * rh[b]) / r
                                    + sg * R * s * d2ph[a][b])
    gZ = (0.0, 0.0, -1.0, 0.0, 0.0, 1.0)
    for a in range(6):
        g[a] = (H * gH[a] + Z * gZ[a]) / L
    for a in range(6):
        for b in range(6):
            hess[a, b] = (gH[a] * gH[b] + H * HH[a, b] + gZ[a] * gZ[b] - g[a] * g[b]) / L
    return L, True


def cylinder_wrap(p1, p2, radius: float, quadrant: str = "all", length: float | None = None):
    """Shortest path from p1 to p2 (local frame, axis z) around a cylinder of radius R.

    Returns (l, grad (6,), hess (6,6), active, tangent points (2,3) or None). Inactive (straight
    line) when the cross-section segment misses the circle, or, for a quadrant constraint, when
    it also passes on the allowed side; with a quadrant the path goes round the allowed side (as
    OpenSim's WrapCylinder). Active: l = sqrt(H^2 + Z^2), H = l1 + l2 + R theta.
    """
    g = np.empty(6)
    H = np.empty((6, 6))
    tangents = np.empty((2, 3))
    axis, sign = _QUADRANTS[quadrant]
    l, active = _cylinder_kernel(np.asarray(p1, float), np.asarray(p2, float), float(radius), axis, sign,
                                 -1.0 if length is None else float(length), g, H, tangents)
    return l, g, H, active, (tangents if active else None)


@_jit
def _hits_ellipsoid(p1, p2, dims):
    """Does the segment p1-p2 cross the ellipsoid (both end points outside)?"""
    a = (p1[0] / dims[0], p1[1] / dims[1], p1[2] / dims[2])
    b = (p2[0] / dims[0], p2[1] / dims[1], p2[2] / dims[2])
    d = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
    A = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    B = 2 * (a[0] * d[0] + a[1] * d[1] + a[2] * d[2])
    C = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]) - 1.0
    if C <= 0.0 or (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]) - 1.0 <= 0.0:
        return False  # an end point inside: no wrap (as OpenSim)
    disc = B * B - 4 * A * C
    if disc <= 0.0:
        return False
    t = (-B - math.sqrt(disc)) / (2 * A)
    return 0.0 < t < 1.0


def _segment_hits_ellipsoid(p1, p2, dims) -> bool:
    return bool(_hits_ellipsoid(np.asarray(p1, float), np.asarray(p2, float), np.asarray(dims, float)))


@_jit
def _local_wraps(u, kind, radius, q_axis, q_sign, length, dims, lw, gw, hw, active, tangents, ellipsoid):
    """Cylinder wraps and straight segments of every wrap segment in its local frame; flags the
    ellipsoid segments that are crossed (``ellipsoid``) for the batched vertex solve."""
    for j in range(u.shape[0]):
        p1, p2 = u[j, 0], u[j, 1]
        ellipsoid[j] = False
        if kind[j] == 0:
            lw[j], active[j] = _cylinder_kernel(p1, p2, radius[j], q_axis[j], q_sign[j], length[j], gw[j], hw[j],
                                                tangents[j])
        elif _hits_ellipsoid(p1, p2, dims[j]):
            ellipsoid[j] = True
        else:
            lw[j] = _straight_kernel(p1, p2, gw[j], hw[j])
            active[j] = False


@_jit
def _ell_model_into(th, p1, p2, D, W, N, y, Jy, Y2, FY, gS, g, e1, e2, pen_m, pen_dm):
    """One problem of :func:`_ellipsoid_model` (without the Hessian: :func:`_ell_hessian_into`),
    written into the given arrays: surface points y (N+1,3), chart derivatives Jy = (y_u, y_v)
    (N+1,3,2), Y2 = (y_uu, y_uv, y_vv) (N+1,3,3), F_y (N+1,3), gS = dS/dy, g = dF/dth (2(N+1)),
    unit end tangents e1, e2, and the end guards' max(0, -c) and dm (pen_m (2,), pen_dm (2,3)).
    Returns (F, l1, l2, G, gfloor)."""
    N1 = th.shape[0]
    ymax = 0.0
    for k in range(N1):
        u, w = th[k, 0], th[k, 1]
        cu, su, cv, sv = math.cos(u), math.sin(u), math.cos(w), math.sin(w)
        S = (cu * cv, su * cv, sv)
        Su = (-su * cv, cu * cv, 0.0)
        Sv = (-cu * sv, -su * sv, cv)
        Suu = (-cu * cv, -su * cv, 0.0)
        Suv = (su * sv, -cu * sv, 0.0)
        Svv = (-cu * cv, -su * cv, -sv)
        for i in range(3):  # y = D S: D has one non-zero per row (a scaled permutation)
            y[k, i] = D[i, 0] * S[0] + D[i, 1] * S[1] + D[i, 2] * S[2]
            Jy[k, i, 0] = D[i, 0] * Su[0] + D[i, 1] * Su[1] + D[i, 2] * Su[2]
            Jy[k, i, 1] = D[i, 0] * Sv[0] + D[i, 1] * Sv[1] + D[i, 2] * Sv[2]
            Y2[k, i, 0] = D[i, 0] * Suu[0] + D[i, 1] * Suu[1] + D[i, 2] * Suu[2]
            Y2[k, i, 1] = D[i, 0] * Suv[0] + D[i, 1] * Suv[1] + D[i, 2] * Suv[2]
            Y2[k, i, 2] = D[i, 0] * Svv[0] + D[i, 1] * Svv[1] + D[i, 2] * Svv[2]
            ymax = max(ymax, abs(y[k, i]))
    d1 = (p1[0] - y[0, 0], p1[1] - y[0, 1], p1[2] - y[0, 2])
    d2 = (p2[0] - y[N1 - 1, 0], p2[1] - y[N1 - 1, 1], p2[2] - y[N1 - 1, 2])
    l1 = math.sqrt(d1[0] * d1[0] + d1[1] * d1[1] + d1[2] * d1[2])
    l2 = math.sqrt(d2[0] * d2[0] + d2[1] * d2[1] + d2[2] * d2[2])
    ss = 0.0
    for k in range(N1 - 1):
        for i in range(3):
            dyi = y[k + 1, i] - y[k, i]
            ss += dyi * dyi
    G = math.sqrt(N * ss)
    F = l1 + G + l2
    cN = N / (2.0 * G)
    for k in range(N1):
        for i in range(3):
            lap = 0.0
            if k < N1 - 1:
                lap = -(y[k + 1, i] - y[k, i])
            if k > 0:
                lap += y[k, i] - y[k - 1, i]
            gS[k, i] = 2.0 * lap
            FY[k, i] = cN * gS[k, i]
    for i in range(3):
        e1[i] = d1[i] / l1
        e2[i] = d2[i] / l2
        FY[0, i] -= e1[i]
        FY[N1 - 1, i] -= e2[i]
    # guard (zero at the wrapped solution): the end segments must not enter the body,
    # c = (p - y).W y >= 0 with W = diag(dims^-2); penalty kappa max(0, -c)^3 (C2)
    for end in range(2):
        j = 0 if end == 0 else N1 - 1
        p = p1 if end == 0 else p2
        c = 0.0
        for i in range(3):
            c += (p[i] - y[j, i]) * (W[i] * y[j, i])
        mneg = max(-c, 0.0)
        pen_m[end] = mneg
        if mneg > 0.0:
            for i in range(3):
                pen_dm[end, i] = -(W[i] * p[i] - 2.0 * W[i] * y[j, i])
            F = F + PENALTY * mneg ** 3.0
            for i in range(3):
                FY[j, i] += (3.0 * PENALTY * mneg ** 2) * pen_dm[end, i]
    gmax_abs_D = 0.0
    for i in range(3):
        for j in range(3):
            gmax_abs_D = max(gmax_abs_D, abs(D[i, j]))
    for k in range(N1):
        for b in range(2):
            g[2 * k + b] = FY[k, 0] * Jy[k, 0, b] + FY[k, 1] * Jy[k, 1, b] + FY[k, 2] * Jy[k, 2, b]
    # round-off level of g: F_y carries (N/G) Lap y, a difference of O(|y|) terms, times dy/dth
    gfloor = 64.0 * _EPS * (N / G) * ymax * gmax_abs_D
    return F, l1, l2, G, gfloor


@_jit
def _ell_hessian_into(N, G, l1, l2, W, Jy, Y2, FY, gS, e1, e2, pen_m, pen_dm, Hd, Ho, v):
    """The Hessian of :func:`_ell_model_into`'s F in its structured form: diagonal 2x2 blocks Hd
    (N+1,2,2), upper off-diagonal blocks Ho (N,2,2) (block (k, k+1)) and the rank-one part
    -cr v v^T; returns cr."""
    N1 = Jy.shape[0]
    a = N / G
    P1m = np.empty((3, 3))
    P2m = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            P1m[i, j] = ((1.0 if i == j else 0.0) - e1[i] * e1[j]) / l1
            P2m[i, j] = ((1.0 if i == j else 0.0) - e2[i] * e2[j]) / l2
    for k in range(N1):
        lapd = 1.0 if (k == 0 or k == N1 - 1) else 2.0
        for i in range(2):
            for j in range(2):
                Hd[k, i, j] = a * lapd * (Jy[k, 0, i] * Jy[k, 0, j] + Jy[k, 1, i] * Jy[k, 1, j]
                                          + Jy[k, 2, i] * Jy[k, 2, j])
        fyy = FY[k, 0] * Y2[k, 0, 0] + FY[k, 1] * Y2[k, 1, 0] + FY[k, 2] * Y2[k, 2, 0]
        fyv = FY[k, 0] * Y2[k, 0, 1] + FY[k, 1] * Y2[k, 1, 1] + FY[k, 2] * Y2[k, 2, 1]
        fvv = FY[k, 0] * Y2[k, 0, 2] + FY[k, 1] * Y2[k, 1, 2] + FY[k, 2] * Y2[k, 2, 2]
        Hd[k, 0, 0] += fyy
        Hd[k, 0, 1] += fyv
        Hd[k, 1, 0] += fyv
        Hd[k, 1, 1] += fvv
    M = np.empty((3, 3))
    for end in range(2):
        j = 0 if end == 0 else N1 - 1
        for blk in range(2):
            if blk == 0:
                for r in range(3):
                    for c in range(3):
                        M[r, c] = P1m[r, c] if end == 0 else P2m[r, c]
            else:
                mneg = pen_m[end]
                if mneg <= 0.0:
                    continue
                for r in range(3):
                    for c in range(3):
                        M[r, c] = PENALTY * (6.0 * mneg * pen_dm[end, r] * pen_dm[end, c]
                                             + 6.0 * mneg ** 2 * (W[r] * (1.0 if r == c else 0.0)))
            for r in range(2):
                for c in range(2):
                    s = 0.0
                    for i in range(3):
                        t = Jy[j, 0, r] * M[0, i] + Jy[j, 1, r] * M[1, i] + Jy[j, 2, r] * M[2, i]
                        s += t * Jy[j, i, c]
                    Hd[j, r, c] += s
    for k in range(N1 - 1):
        for i in range(2):
            for j in range(2):
                Ho[k, i, j] = -a * (Jy[k, 0, i] * Jy[k + 1, 0, j] + Jy[k, 1, i] * Jy[k + 1, 1, j]
                                    + Jy[k, 2, i] * Jy[k + 1, 2, j])
    for k in range(N1):
        for i in range(2):
            v[2 * k + i] = gS[k, 0] * Jy[k, 0, i] + gS[k, 1] * Jy[k, 1, i] + gS[k, 2] * Jy[k, 2, i]
    return N * N / (4.0 * G ** 3.0)


@_jit
def _band_cholesky(Hd, Ho, Lb):
    """Cholesky factor of the block-tridiagonal part T of the Hessian (2x2 blocks, half bandwidth 3)
    in band storage Lb[i, d] = L[i, i - d]; False if T is not positive definite."""
    N1 = Hd.shape[0]
    n = 2 * N1
    # T in band storage first: rows 2k, 2k+1 hold Hd[k] and the block (k, k-1) = Ho[k-1]^T
    for k in range(N1):
        i = 2 * k
        Lb[i, 0] = Hd[k, 0, 0]
        Lb[i + 1, 0] = Hd[k, 1, 1]
        Lb[i + 1, 1] = Hd[k, 1, 0]
        if k > 0:
            Lb[i, 1] = Ho[k - 1, 1, 0]
            Lb[i, 2] = Ho[k - 1, 0, 0]
            Lb[i, 3] = 0.0
            Lb[i + 1, 2] = Ho[k - 1, 1, 1]
            Lb[i + 1, 3] = Ho[k - 1, 0, 1]
        else:
            Lb[0, 1] = Lb[0, 2] = Lb[0, 3] = Lb[1, 2] = Lb[1, 3] = 0.0
    for i in range(n):
        for d in range(min(i, 3), -1, -1):  # columns j = i - d in increasing order
            j = i - d
            t = Lb[i, d]
            for k in range(max(0, i - 3), j):
                t -= Lb[i, i - k] * Lb[j, j - k]
            if d == 0:
                if not t > 0.0:
                    return False
                Lb[i, 0] = math.sqrt(t)
            else:
                Lb[i, d] = t / Lb[j, 0]
    return True


@_jit
def _band_solve(Lb, b, out):
    """out = T^-1 b with T = L L^T from :func:`_band_cholesky`."""
    n = b.shape[0]
    for i in range(n):
        t = b[i]
        for k in range(max(0, i - 3), i):
            t -= Lb[i, i - k] * out[k]
        out[i] = t / Lb[i, 0]
    for i in range(n - 1, -1, -1):
        t = out[i]
        for k in range(i + 1, min(n, i + 4)):
            t -= Lb[k, k - i] * out[k]
        out[i] = t / Lb[i, 0]


@_jit
def _hessian_factor(Hd, Ho, cr, v, Lb, z2):
    """Factor H = T - cr v v^T: T = L L^T, z2 = T^-1 v. Returns (T positive definite, 1 - cr v.z2);
    H is positive definite iff both T is and 1 - cr v^T T^-1 v > 0."""
    if not _band_cholesky(Hd, Ho, Lb):
        return False, 0.0
    _band_solve(Lb, v, z2)
    s = 0.0
    for i in range(v.shape[0]):
        s += v[i] * z2[i]
    return True, 1.0 - cr * s


@_jit
def _hessian_solve(Lb, cr, v, z2, den, b, out):
    """out = H^-1 b (Sherman-Morrison on the band factor)."""
    _band_solve(Lb, b, out)
    s = 0.0
    for i in range(v.shape[0]):
        s += v[i] * out[i]
    f = cr * s / den
    for i in range(v.shape[0]):
        out[i] += f * z2[i]


@_jit
def _ell_newton_kernel(th0, P1, P2, D, W, N, max_iter, step_tol, g_accept):
    """Pure Newton on dF/dth = 0 for each problem of a batch (see :func:`_ellipsoid_newton`).

    Returns th, ok, the final model (F, y, Jy, e1, e2, l1, l2, g) and the structured Hessian of the
    last Newton iterate (Hd, Ho, cr, v), which the derivatives use."""
    K, N1 = th0.shape[0], th0.shape[1]
    n = 2 * N1
    th = th0.copy()
    ok = np.ones(K, np.bool_)
    Fo = np.empty(K)
    yo = np.empty((K, N1, 3))
    Jyo = np.empty((K, N1, 3, 2))
    e1o = np.empty((K, 3))
    e2o = np.empty((K, 3))
    l1o = np.empty(K)
    l2o = np.empty(K)
    go = np.empty((K, n))
    Hdo = np.empty((K, N1, 2, 2))
    Hoo = np.empty((K, N1 - 1, 2, 2))
    cro = np.empty(K)
    vo = np.empty((K, n))
    Y2 = np.empty((N1, 3, 3))
    FY = np.empty((N1, 3))
    gS = np.empty((N1, 3))
    g = np.empty(n)
    Lb = np.empty((n, 4))
    z2 = np.empty(n)
    step = np.empty(n)
    pen_m = np.zeros(2)
    pen_dm = np.zeros((2, 3))
    for q in range(K):
        thq = th[q]
        F_prev = np.inf
        gmax = np.inf
        done = False
        for it in range(max_iter):
            F, l1, l2, G, gfloor = _ell_model_into(thq, P1[q], P2[q], D[q], W[q], N, yo[q], Jyo[q], Y2, FY, gS, g,
                                                   e1o[q], e2o[q], pen_m, pen_dm)
            cr = _ell_hessian_into(N, G, l1, l2, W[q], Jyo[q], Y2, FY, gS, e1o[q], e2o[q], pen_m, pen_dm, Hdo[q],
                                   Hoo[q], vo[q])
            cro[q] = cr
            if not (F <= F_prev + 1e-11 * abs(F)):  # (allowance: round-off, flat directions)
                ok[q] = False
            F_prev = F
            gmax = 0.0
            for i in range(n):
                gmax = max(gmax, abs(g[i]))
            t_ok, den = _hessian_factor(Hdo[q], Hoo[q], cr, vo[q], Lb, z2)
            if not (t_ok and den > 0.0):
                ok[q] = False
            if not ok[q]:
                break
            _hessian_solve(Lb, cr, vo[q], z2, den, g, step)
            smax = 0.0
            for i in range(n):
                step[i] = -step[i]
                smax = max(smax, abs(step[i]))
            if not smax <= 0.3:
                ok[q] = False
                break
            for k in range(N1):
                thq[k, 0] += step[2 * k]
                thq[k, 1] += step[2 * k + 1]
            if smax < step_tol or gmax < gfloor:
                done = True
                break
        ok[q] = ok[q] and (done or gmax < g_accept)
        # the model at the final vertices (its Hessian is not needed: the last iterate's is kept)
        Fo[q], l1o[q], l2o[q], _, _ = _ell_model_into(thq, P1[q], P2[q], D[q], W[q], N, yo[q], Jyo[q], Y2, FY, gS,
                                                      go[q], e1o[q], e2o[q], pen_m, pen_dm)
    return th, ok, Fo, yo, Jyo, e1o, e2o, l1o, l2o, go, Hdo, Hoo, cro, vo


@_jit
def _ell_derivatives(e1, e2, l1, l2, Jy, Hd, Ho, cr, v):
    """dL/dp (K,6), d2L/dp2 (K,6,6) and dth/dp = -H^-1 F_th,p (K,n,6): envelope and implicit
    function theorems on L(p) = F(th*(p), p); only the end vertices couple to p."""
    K, N1 = Jy.shape[0], Jy.shape[1]
    n = 2 * N1
    grad = np.empty((K, 6))
    hess = np.zeros((K, 6, 6))
    S = np.empty((K, n, 6))
    Fpth = np.zeros((6, n))
    Lb = np.empty((n, 4))
    z2 = np.empty(n)
    col = np.empty(n)
    X = np.empty((n, 6))
    P = np.empty((3, 3))
    factored = np.ones(K, np.bool_)
    for q in range(K):
        for i in range(3):
            grad[q, i] = e1[q, i]
            grad[q, 3 + i] = e2[q, i]
        for a in range(6):
            for i in range(n):
                Fpth[a, i] = 0.0
        for end in range(2):
            ee = e1[q] if end == 0 else e2[q]
            ll = l1[q] if end == 0 else l2[q]
            j = 0 if end == 0 else N1 - 1
            for a in range(3):
                for b in range(3):
                    P[a, b] = ((1.0 if a == b else 0.0) - ee[a] * ee[b]) / ll
                    hess[q, 3 * end + a, 3 * end + b] = P[a, b]
            for a in range(3):
                for c in range(2):
                    Fpth[3 * end + a, 2 * j + c] = -(P[a, 0] * Jy[q, j, 0, c] + P[a, 1] * Jy[q, j, 1, c]
                                                     + P[a, 2] * Jy[q, j, 2, c])
        t_ok, den = _hessian_factor(Hd[q], Ho[q], cr[q], v[q], Lb, z2)
        if not t_ok or den == 0.0:
            factored[q] = False  # (a stalled point accepted as semi-definite): the caller solves densely
            continue
        for c in range(6):
            _hessian_solve(Lb, cr[q], v[q], z2, den, Fpth[c], col)
            for i in range(n):
                X[i, c] = col[i]
                S[q, i, c] = -col[i]
        for a in range(6):
            for b in range(6):
                s = 0.0
                for i in (0, 1, n - 2, n - 1):
                    s += Fpth[a, i] * X[i, b]
                hess[q, a, b] -= s
    return grad, hess, S, factored


def _dense_hessian(Hd, Ho, cr, v):
    """The structured Hessian as a dense (n, n) matrix (for the cold-start and fallback paths)."""
    N1 = Hd.shape[0]
    H = np.zeros((N1, 2, N1, 2))
    Hv = H.transpose(0, 2, 1, 3)  # (N+1, N+1, 2, 2) view
    i = np.arange(N1)
    Hv[i, i] = Hd
    Hv[i[:-1], i[1:]] = Ho
    Hv[i[1:], i[:-1]] = np.swapaxes(Ho, 1, 2)
    H = H.reshape(2 * N1, 2 * N1)
    return H - (cr * v)[:, None] * v[None, :]


def _ellipsoid_model(th, p1, p2, D, W, N, need_hess=True):
    """F(th) = |p1 - y_0| + sqrt(N sum |y_{k+1} - y_k|^2) + |y_N - p2| (+ end-segment guard) for a
    batch of K problems (th (K, N+1, 2); p1, p2, W = dims^-2 (K, 3); D (K, 3, 3)).

    Returns a dict: F (K,), g = dF/dth (K, 2(N+1)), and with ``need_hess`` the Hessian H (K, n, n)
    from its block-tridiagonal + rank-one structure:
    H = J^T [(N/G) (Lap x I3) - N^2/(4 G^3) gS gS^T + end blocks] J + (F_y . y_ab) curvature blocks,
    with J = blockdiag(dy_k/dth_k) and gS = dS/dy = 2 Lap y; the structured parts are kept too
    (Hd, Ho, cr, v: diagonal and upper off-diagonal 2x2 blocks, H = blocks - cr v v^T).
    """
    K, N1 = th.shape[0], th.shape[1]
    n = 2 * N1
    out = {k: np.empty(s) for k, s in (("F", K), ("g", (K, n)), ("y", (K, N1, 3)), ("Jy", (K, N1, 3, 2)),
                                       ("e1", (K, 3)), ("e2", (K, 3)), ("l1", K), ("l2", K), ("gfloor", K),
                                       ("Hd", (K, N1, 2, 2)), ("Ho", (K, N1 - 1, 2, 2)), ("cr", K), ("v", (K, n)))}
    Y2, FY, gS = np.empty((N1, 3, 3)), np.empty((N1, 3)), np.empty((N1, 3))
    pen_m, pen_dm = np.zeros(2), np.zeros((2, 3))
    pen = False
    th = np.ascontiguousarray(th, dtype=float)
    p1, p2, D, W = (np.ascontiguousarray(a, dtype=float) for a in (p1, p2, D, W))
    for q in range(K):
        F, l1, l2, G, gfloor = _ell_model_into(th[q], p1[q], p2[q], D[q], W[q], N, out["y"][q], out["Jy"][q], Y2, FY,
                                               gS, out["g"][q], out["e1"][q], out["e2"][q], pen_m, pen_dm)
        out["F"][q], out["l1"][q], out["l2"][q], out["gfloor"][q] = F, l1, l2, gfloor
        pen = pen or bool(pen_m.max() > 0.0)
        if need_hess:
            out["cr"][q] = _ell_hessian_into(N, G, l1, l2, W[q], out["Jy"][q], Y2, FY, gS, out["e1"][q], out["e2"][q],
                                             pen_m, pen_dm, out["Hd"][q], out["Ho"][q], out["v"][q])
    out["pen"] = pen
    out["d1"] = p1 - out["y"][:, 0]
    out["d2"] = p2 - out["y"][:, -1]
    if need_hess:
        out["H"] = np.array([_dense_hessian(out["Hd"][q], out["Ho"][q], out["cr"][q], out["v"][q])
                             for q in range(K)])
    return out


def _ellipsoid_cold_start(p1, p2, dims, N):
    """Great-circle wrap in the sphere image s = x / dims: chart pole axis k and th (N+1, 2)."""
    P1, P2 = p1 / dims, p2 / dims
    n = np.cross(P1, P2)
    n /= np.linalg.norm(n)
    e1 = P1 / np.linalg.norm(P1)
    e2 = np.cross(n, e1)
    ang2 = np.arctan2(P2 @ e2, P2 @ e1)
    b1, b2 = np.arccos(1 / np.linalg.norm(P1)), np.arccos(1 / np.linalg.norm(P2))
    gam = np.linspace(b1, ang2 - b2, N + 1)
    s0 = np.cos(gam)[:, None] * e1 + np.sin(gam)[:, None] * e2
    k = int(np.argmax(np.abs(n)))  # the chart's pole axis: normal to the wrap plane
    Sp = s0[:, [(k + 1) % 3, (k + 2) % 3, k]]
    u = np.unwrap(np.arctan2(Sp[:, 1], Sp[:, 0]))
    v = np.arcsin(np.clip(Sp[:, 2], -1, 1))
    return k, np.stack([u, v], 1)


def _chart_matrix(k, dims):
    D = np.zeros((3, 3))
    for col, ax in enumerate(((k + 1) % 3, (k + 2) % 3, k)):
        D[ax, col] = dims[ax]  # y = D S(u, v)
    return D


# Near the straight/wrapped transition the vertex problem is nearly singular and Newton stalls at
# round-off; a stalled point with |dF/dth| below this (m per rad: the length error is ~g^2/H, far
# below 1e-12 m) and a positive definite Hessian is accepted.
_G_ACCEPT_STALLED = 1e-6


def _psd(H) -> bool:
    """Positive semi-definite up to round-off (singular at the straight/wrapped transition)."""
    w = np.linalg.eigvalsh(H)
    return bool(w[0] > -1e-10 * np.abs(w).max())


_MODEL_KEYS = ("F", "y", "Jy", "e1", "e2", "l1", "l2", "g", "Hd", "Ho", "cr", "v")


def _ellipsoid_newton(th, p1, p2, D, W, N, max_iter=12, step_tol=2e-8, g_accept=1e-8):
    """Pure Newton on dF/dth = 0 for a batch (each problem independently; compiled).

    Returns (th, model at th (no Hessian; with the structured Hessian of the last iterate, which the
    derivatives use), ok (K,)). A problem fails (ok False) if its Hessian is not positive definite,
    a step exceeds 0.3 rad or F increases. Converged: the last Newton step is below ``step_tol``
    (rad) in every vertex coordinate (that step is applied; by quadratic convergence the remaining
    error is ~ C step_tol^2, C ~ 1e2 here), or |dF/dth| is at its round-off floor. Near the
    straight/wrapped transition H is nearly singular (eigenvalues ~1e-8) and the steps stagnate at
    round-off noise: after ``max_iter`` a problem with a positive definite H and max |dF/dth| <
    ``g_accept`` is accepted (the old solver accepted 1e-7). H = T - cr v v^T (block tridiagonal
    minus rank one) is factored in O(N): band Cholesky of T and Sherman-Morrison.
    """
    out = _ell_newton_kernel(np.ascontiguousarray(th, dtype=float), p1, p2, D, W, N, max_iter, step_tol, g_accept)
    th, ok = out[0], out[1]
    return th, dict(zip(_MODEL_KEYS, out[2:])), ok


def _ellipsoid_damped(th, p1, p2, D, W, N, max_iter=100, tol=1e-13):
    """Levenberg-Marquardt-damped Newton with a ratio test for one problem (batch of 1), for cold
    starts: a step is taken only if it lowers F as predicted by the quadratic model, which keeps
    the vertices in the basin of the wrapped path (far from it, long chords could cut through the
    body). Returns the last iterate (finished by :func:`_ellipsoid_newton`). The model, the damped
    solve and the ratio test are compiled (:class:`_DampedProblem`); the eigenvalues come from
    numpy's LAPACK on the dense Hessian, as before."""
    shape = th.shape
    pb = _DampedProblem(th, p1, p2, D, W, N)
    F, g, H = pb.F, pb.g, pb.H
    lam0, lam_max = _extreme_eigenvalues(H, True)
    mu = max(0.0, -1.1 * lam0) + 1e-6 * lam_max
    for _ in range(max_iter):
        if np.max(np.abs(g)) < tol:
            break
        smax, pred, F_new = pb.trial(mu)
        if -pred < 1e-13 * F and lam0 > 0.0:
            break  # close to the minimum the ratio test is round-off: finish with pure Newton
        ratio = (F_new - F) / pred if pred < 0 else -1.0
        if ratio > 0.1:
            pb.accept()
            F, g, H = pb.F, pb.g, pb.H
            mu = mu * 0.2 if ratio > 0.5 else mu
            # the smallest eigenvalue matters only when H is not positive definite (else mu stays)
            lam0 = 1.0 if pb.positive_definite() else _extreme_eigenvalues(H, False)[0]
            mu = max(mu, -1.1 * lam0, 0.0)
        else:
            if smax < 1e-15:
                break
            mu = max(10.0 * mu, 1e-8 * np.abs(np.diag(H)).max())
    return pb.x.reshape(shape)


class _DampedProblem:
    """Scratch of :func:`_ellipsoid_damped`: the current vertices x with F, g and the dense Hessian
    H, and a trial step (compiled: :func:`_ell_damped_point`, :func:`_ell_damped_trial`)."""

    def __init__(self, th, p1, p2, D, W, N):
        self.args = tuple(np.ascontiguousarray(a[0], dtype=float) for a in (p1, p2, D, W)) + (int(N),)
        self.x = np.ascontiguousarray(th, dtype=float).reshape(-1, 2).copy()
        N1 = self.x.shape[0]
        n = 2 * N1
        self.g, self.H = np.empty(n), np.empty((n, n))
        self.Hd, self.Ho, self.v = np.empty((N1, 2, 2)), np.empty((N1 - 1, 2, 2)), np.empty(n)
        self.x_new = np.empty((N1, 2))
        self.accept_new = False
        self._point(self.x)

    def _point(self, x):
        self.F, self.cr = _ell_damped_point(x, *self.args, self.g, self.Hd, self.Ho, self.v, self.H)

    def trial(self, mu):
        """Step -(H + mu I)^-1 g (at most 0.2 rad per coordinate) from x: (max |step|, predicted
        change g.s + s.H.s/2, F at x + s)."""
        return _ell_damped_trial(self.x, *self.args, self.g, self.Hd, self.Ho, self.cr, self.v, self.H, mu,
                                 self.x_new)

    def accept(self):
        self.x, self.x_new = self.x_new, self.x
        self._point(self.x)

    def positive_definite(self) -> bool:
        n = self.v.shape[0]
        t_ok, den = _hessian_factor(self.Hd, self.Ho, self.cr, self.v, np.empty((n, 4)), np.empty(n))
        return bool(t_ok and den > 0.0)


@_jit
def _extreme_eigenvalues(H, largest):
    """Smallest (and, with ``largest``, largest) eigenvalue of the symmetric matrix H: Householder
    reduction to tridiagonal form (lower triangle), then bisection on Sturm counts. (No LAPACK:
    its threads cost more than the work at this size.)"""
    A = H.copy()
    n = A.shape[0]
    v = np.empty(n)
    p = np.empty(n)
    for k in range(n - 2):
        s = 0.0
        for i in range(k + 1, n):
            s += A[i, k] * A[i, k]
        xn = math.sqrt(s)
        if xn == 0.0:
            continue
        alpha = -xn if A[k + 1, k] >= 0.0 else xn
        for i in range(k + 1, n):
            v[i] = A[i, k]
        v[k + 1] -= alpha
        vn = 0.0
        for i in range(k + 1, n):
            vn += v[i] * v[i]
        vn = math.sqrt(vn)
        for i in range(k + 1, n):
            v[i] /= vn
        # A22 <- (I - 2 v v^T) A22 (I - 2 v v^T) = A22 - 2 (v q^T + q v^T), q = p - (v.p) v, p = A22 v
        for i in range(k + 1, n):
            p[i] = 0.0
        for i in range(k + 1, n):  # p = A22 v from the lower triangle
            t = A[i, i] * v[i]
            for j in range(k + 1, i):
                t += A[i, j] * v[j]
                p[j] += A[i, j] * v[i]
            p[i] += t
        K = 0.0
        for i in range(k + 1, n):
            K += v[i] * p[i]
        for i in range(k + 1, n):
            p[i] -= K * v[i]
        for i in range(k + 1, n):
            for j in range(k + 1, i + 1):
                A[i, j] -= 2.0 * (v[i] * p[j] + p[i] * v[j])
        A[k + 1, k] = alpha
    d = np.empty(n)
    e2 = np.zeros(n)
    for i in range(n):
        d[i] = A[i, i]
    for i in range(1, n):
        e2[i] = A[i, i - 1] * A[i, i - 1]
    lo, hi = np.inf, -np.inf  # Gershgorin bounds
    for i in range(n):
        r = (abs(A[i, i - 1]) if i > 0 else 0.0) + (abs(A[i + 1, i]) if i < n - 1 else 0.0)
        lo = min(lo, d[i] - r)
        hi = max(hi, d[i] + r)
    scale = max(abs(lo), abs(hi))
    out = np.full(2, np.nan)
    for which in range(2 if largest else 1):  # eigenvalue index 0 (smallest) or n - 1 (largest)
        target = 0 if which == 0 else n - 1
        a, b = lo, hi
        for _ in range(200):
            if b - a <= 2.0 * _EPS * scale:
                break
            sigma = 0.5 * (a + b)
            count = 0  # eigenvalues below sigma: negative pivots of T - sigma I (Sturm)
            q = 1.0
            for i in range(n):
                q = (d[i] - sigma) - (e2[i] / q if i > 0 else 0.0)
                if q == 0.0:
                    q = -_EPS * scale
                if q < 0.0:
                    count += 1
            if count > target:
                b = sigma
            else:
                a = sigma
        out[which] = 0.5 * (a + b)
    return out[0], out[1]


@_jit
def _ell_damped_point(x, p1, p2, D, W, N, g, Hd, Ho, v, H):
    """F, g, the structured and the dense Hessian at x (returns F, cr)."""
    N1 = x.shape[0]
    y, Jy, Y2 = np.empty((N1, 3)), np.empty((N1, 3, 2)), np.empty((N1, 3, 3))
    FY, gS, e1, e2 = np.empty((N1, 3)), np.empty((N1, 3)), np.empty(3), np.empty(3)
    pen_m, pen_dm = np.zeros(2), np.zeros((2, 3))
    F, l1, l2, G, _ = _ell_model_into(x, p1, p2, D, W, N, y, Jy, Y2, FY, gS, g, e1, e2, pen_m, pen_dm)
    cr = _ell_hessian_into(N, G, l1, l2, W, Jy, Y2, FY, gS, e1, e2, pen_m, pen_dm, Hd, Ho, v)
    _ell_dense_into(Hd, Ho, cr, v, H)
    return F, cr


@_jit
def _ell_damped_trial(x, p1, p2, D, W, N, g, Hd, Ho, cr, v, H, mu, x_new):
    """The damped step of :func:`_ellipsoid_damped` (solved on the band factor of T + mu I with
    Sherman-Morrison; dense LU if that factor does not exist), its predicted change and the trial F."""
    N1 = x.shape[0]
    n = 2 * N1
    Hs = np.empty((N1, 2, 2))
    for k in range(N1):
        for a in range(2):
            for b in range(2):
                Hs[k, a, b] = Hd[k, a, b] + (mu if a == b else 0.0)
    Lb, z2, step = np.empty((n, 4)), np.empty(n), np.empty(n)
    t_ok, den = _hessian_factor(Hs, Ho, cr, v, Lb, z2)
    if t_ok and den != 0.0:
        _hessian_solve(Lb, cr, v, z2, den, g, step)
    else:  # (not expected: mu makes H + mu I positive definite): dense LU
        A = H.copy()
        B = np.empty((n, 1))
        for i in range(n):
            A[i, i] += mu
            B[i, 0] = g[i]
        lu_solve_kernel(A, B)
        for i in range(n):
            step[i] = B[i, 0]
    smax = 0.0
    for i in range(n):
        step[i] = -step[i]
        smax = max(smax, abs(step[i]))
    if smax > 0.2:  # at most 0.2 rad per vertex coordinate
        f = 0.2 / smax
        smax = 0.0
        for i in range(n):
            step[i] *= f
            smax = max(smax, abs(step[i]))
    gs = 0.0
    sHs = 0.0
    for i in range(n):
        gs += g[i] * step[i]
        t = 0.0
        for j in range(n):
            t += step[j] * H[j, i]
        sHs += t * step[i]
    pred = gs + 0.5 * sHs
    for k in range(N1):
        x_new[k, 0] = x[k, 0] + step[2 * k]
        x_new[k, 1] = x[k, 1] + step[2 * k + 1]
    y, Jy, Y2 = np.empty((N1, 3)), np.empty((N1, 3, 2)), np.empty((N1, 3, 3))
    FY, gS, gt, e1, e2 = np.empty((N1, 3)), np.empty((N1, 3)), np.empty(n), np.empty(3), np.empty(3)
    pen_m, pen_dm = np.zeros(2), np.zeros((2, 3))
    F_new, _, _, _, _ = _ell_model_into(x_new, p1, p2, D, W, N, y, Jy, Y2, FY, gS, gt, e1, e2, pen_m, pen_dm)
    return smax, pred, F_new


@_jit
def _ell_dense_into(Hd, Ho, cr, v, H):
    """The structured Hessian (blocks - cr v v^T) as a dense matrix, written into H."""
    N1 = Hd.shape[0]
    n = 2 * N1
    for i in range(n):
        for j in range(n):
            H[i, j] = 0.0
    for k in range(N1):
        for a in range(2):
            for b in range(2):
                H[2 * k + a, 2 * k + b] = Hd[k, a, b]
                if k < N1 - 1:
                    H[2 * k + a, 2 * k + 2 + b] = Ho[k, a, b]
                    H[2 * k + 2 + b, 2 * k + a] = Ho[k, a, b]
    for i in range(n):
        for j in range(n):
            H[i, j] -= (cr * v[i]) * v[j]


@_jit
def _ell_warm_kernel(th_prev, p_prev, S_prev, k, pcat, dims, N):
    """The warm-started path of one problem (see :func:`_ellipsoid_solve`): first-order predictor
    th = th_prev + S (p - p_prev) (unless a vertex coordinate would move 0.3 rad or more), Newton
    and derivatives. Returns (ok, th, L, grad, hess, vertices y, S)."""
    N1 = th_prev.shape[0]
    n = 2 * N1
    pred = np.empty(n)
    big = 0.0
    for i in range(n):
        s = 0.0
        for c in range(6):
            s += S_prev[i, c] * (pcat[c] - p_prev[c])
        pred[i] = s
        big = max(big, abs(s))
    th0 = np.empty((1, N1, 2))
    for i in range(N1):
        for c in range(2):
            th0[0, i, c] = th_prev[i, c] + (pred[2 * i + c] if big < 0.3 else 0.0)
    D = np.zeros((1, 3, 3))
    W = np.empty((1, 3))
    P1 = np.empty((1, 3))
    P2 = np.empty((1, 3))
    for col in range(3):
        ax = (k + 1 + col) % 3  # chart columns: (k+1)%3, (k+2)%3, k
        D[0, ax, col] = dims[ax]  # y = D S(u, v)
    for i in range(3):
        W[0, i] = 1.0 / dims[i] ** 2
        P1[0, i] = pcat[i]
        P2[0, i] = pcat[3 + i]
    th, ok, F, y, Jy, e1, e2, l1, l2, g, Hd, Ho, cr, v = _ell_newton_kernel(th0, P1, P2, D, W, N, 12, 2e-8, 1e-8)
    grad, hess, S, factored = _ell_derivatives(e1, e2, l1, l2, Jy, Hd, Ho, cr, v)
    return ok[0] and factored[0], th[0], F[0], grad[0], hess[0], y[0], S[0]


def _ellipsoid_solve(P1, P2, dims, N, warms):
    """Equal-chord wrap paths of K wrapped segments (P1, P2 (K, 3) in the ellipsoid frames, dims
    (K, 3)). ``warms``: per problem a dict (scratch; updated) holding the previous solution: chart
    axis k, vertices th, end points p and sensitivity dth/dp (for a first-order predictor).
    Returns (L (K,), grad (K, 6), hess (K, 6, 6), vertices (K, N+1, 3)).

    Path (per problem): Newton from the predicted warm start; a problem that fails restarts with
    the damped solver from its previous solution (without the predictor), then from the cold
    (great-circle) start; then MuscleSolveError. Without a warm start: damped solver from the
    cold start, then Newton.
    """
    K = len(P1)
    P1 = np.ascontiguousarray(P1, dtype=float)
    P2 = np.ascontiguousarray(P2, dtype=float)
    dims = np.ascontiguousarray(dims, dtype=float)
    L = np.empty(K)
    grad = np.empty((K, 6))
    hess = np.empty((K, 6, 6))
    y = np.empty((K, N + 1, 3))
    for i, w in enumerate(warms):
        pcat = np.concatenate([P1[i], P2[i]])
        warm = w.get("th") is not None and w["th"].shape == (N + 1, 2)
        if warm:
            ok, th, L[i], grad[i], hess[i], y[i], S = _ell_warm_kernel(w["th"], w["p"], w["S"], int(w["k"]), pcat,
                                                                       dims[i], N)
            if ok:
                w.update(th=th, p=pcat, S=S)
                continue
        k, th, m = _ellipsoid_restart(P1[i], P2[i], dims[i], N, w["th"] if warm else None, int(w["k"]) if warm else 0)
        g_, h_, S_, factored = _ell_derivatives(m["e1"], m["e2"], m["l1"], m["l2"], m["Jy"], m["Hd"], m["Ho"],
                                                m["cr"], m["v"])
        if not factored[0]:  # (a stalled point accepted as semi-definite): dense solve
            g_, h_, S_ = _dense_derivatives(m)
        L[i], grad[i], hess[i], y[i] = m["F"][0], g_[0], h_[0], m["y"][0]
        w.update(k=int(k), th=th, p=pcat, S=S_[0])
    return L, grad, hess, y


def _ellipsoid_restart(p1, p2, dims, N, raw, k_raw):
    """One problem without a usable warm start: from ``raw`` (the previous vertices, chart axis
    ``k_raw``; None: none) by the damped solver, then Newton; then from the cold (great-circle)
    start. Returns (k, th, model at th incl. the structured Hessian). Raises MuscleSolveError."""
    P1, P2, dims1 = p1[None], p2[None], dims[None]
    W = 1.0 / dims1 ** 2
    if raw is None:  # no previous solution: a cold start needs the damped solver first
        k, th0 = _ellipsoid_cold_start(p1, p2, dims, N)
        D = _chart_matrix(k, dims)[None]
        th0 = _ellipsoid_damped(th0, P1, P2, D, W, N)
        th, m, ok = _ellipsoid_newton(th0[None], P1, P2, D, W, N)
        if ok[0]:
            return k, th[0], m
        starts = [("cold", None)]
    else:
        starts = [("warm", raw), ("cold", None)]
    k = k_raw
    mi = None
    for kind, start in starts:
        if kind == "cold":
            k, start = _ellipsoid_cold_start(p1, p2, dims, N)
        D = _chart_matrix(k, dims)[None]
        t = _ellipsoid_damped(start, P1, P2, D, W, N)
        ti, mi, oki = _ellipsoid_newton(t[None], P1, P2, D, W, N, max_iter=30)
        if oki[0]:
            return k, ti[0], mi
        if (np.max(np.abs(mi["g"])) < _G_ACCEPT_STALLED
                and _psd(_dense_hessian(mi["Hd"][0], mi["Ho"][0], mi["cr"][0], mi["v"][0]))):
            return k, ti[0], mi  # Newton stalled at round-off near the transition: same acceptance rule
        # nearly singular H (near the straight/wrapped transition): accept the damped solver's
        # point as the old solver did, if |dF/dth| < 1e-7 and H is positive definite there
        md = _ellipsoid_model(t[None], P1, P2, D, W, N)
        if np.max(np.abs(md["g"])) < _G_ACCEPT_STALLED and _psd(md["H"][0]):
            return k, t, md
    raise MuscleSolveError(f"ellipsoid wrap did not converge (|grad| = {np.max(np.abs(mi['g'])):.3g})")


def _dense_derivatives(m):
    """dL/dp, d2L/dp2 and dth/dp of one problem by a dense solve (see :func:`_ell_derivatives`)."""
    H = _dense_hessian(m["Hd"][0], m["Ho"][0], m["cr"][0], m["v"][0])
    n = H.shape[0]
    e1, e2, l1, l2, Jy = m["e1"][0], m["e2"][0], m["l1"][0], m["l2"][0], m["Jy"][0]
    P1m = (np.eye(3) - np.outer(e1, e1)) / l1
    P2m = (np.eye(3) - np.outer(e2, e2)) / l2
    Fpth = np.zeros((6, n))
    Fpth[:3, :2] = -P1m @ Jy[0]
    Fpth[3:, n - 2:] = -P2m @ Jy[-1]
    X = np.linalg.solve(H, Fpth.T)
    hess = -Fpth @ X
    hess[:3, :3] += P1m
    hess[3:, 3:] += P2m
    return np.concatenate([e1, e2])[None], hess[None], -X[None]


def ellipsoid_wrap(p1, p2, dims, n_chords: int = 32, _warm=None):
    """Shortest equal-chord path from p1 to p2 (local frame) around an ellipsoid x^2/a^2+... = 1.

    Returns (l, grad (6,), hess (6,6), active, vertices (n+1,3) or None). See the module docstring
    for the length function and its exact derivatives. ``_warm``: optional dict, the previous
    solution (scratch, updated in place) used as the start.
    """
    dims = np.asarray(dims, float)
    p1, p2 = np.asarray(p1, float), np.asarray(p2, float)
    if not _segment_hits_ellipsoid(p1, p2, dims):
        return (*_straight(p1, p2), False, None)
    warm = {} if _warm is None else _warm
    L, g, h, y = _ellipsoid_solve(p1[None], p2[None], dims[None], int(n_chords), [warm])
    return L[0], g[0], h[0], True, y[0]


# ----------------------------------------------------------------------------------------------
# the path model

class _PathPoints(Sequence):
    """World path points per muscle (incl. wrap tangent/vertex points), built on first access (only
    viewers read them; the solvers never do)."""

    def __init__(self, n, build):
        self._n, self._build, self._points = n, build, None

    def _get(self):
        if self._points is None:
            self._points, self._build = self._build(), None
        return self._points

    def __getitem__(self, i):
        return self._get()[i]

    def __len__(self):
        return self._n

    def __repr__(self):
        return repr(self._get())


@dataclass
class PathEvaluation:
    """Musculotendon lengths and derivatives at one configuration.

    ``length`` (13,) m; ``jacobian`` dL/dq (13, 12); ``hessian`` d2L/dq2 (13, 12, 12) or None;
    ``points`` world path points per muscle (incl. wrap tangent/arc points) for viewers (a lazily
    built sequence of (k, 3) arrays); ``wrap_active`` per muscle (True if any of its wraps is in
    contact).
    """

    length: np.ndarray
    jacobian: np.ndarray
    hessian: np.ndarray | None
    points: Sequence
    wrap_active: np.ndarray

    @property
    def moment_arms(self) -> np.ndarray:
        """r = -dL/dq (13, 12): positive where shortening accompanies an increase of q_k."""
        return -self.jacobian


_NO_JACOBIAN_DERIVATIVE = np.zeros((6, NQ, NQ))  # placeholder of the first-order kernels


class MusclePaths:
    """Musculotendon paths of a :class:`MuscleSet`, built once, evaluated at any KinematicState.

    ``evaluate`` keeps per-wrap scratch (the last ellipsoid solution, used as a warm start with a
    first-order predictor), so an instance is not thread-safe; results do not depend on it beyond
    the solver tolerance.
    """

    def __init__(self, muscle_set: MuscleSet, ellipsoid_chords: int = 32):
        self.muscle_set = muscle_set
        self.names = muscle_set.names
        self.ellipsoid_chords = int(ellipsoid_chords)
        locs, bodies, owner = [], [], []
        self._muscle_points = []
        for i, m in enumerate(muscle_set.muscles):
            idx = []
            for p in m.points:
                idx.append(len(locs))
                locs.append(p.location)
                bodies.append(BODY_INDEX[p.body])
                owner.append(i)
            self._muscle_points.append(np.array(idx))
        self._local = np.array(locs, float).reshape(-1, 3)
        self._body = np.array(bodies, np.int64)
        straight_a, straight_b, straight_m = [], [], []
        self._wraps = []  # (muscle, ia, ib, wrap object, body, R0, c0, segment)
        for i, m in enumerate(muscle_set.muscles):
            wrapped = {w.segment: muscle_set.wrap_object(w.object) for w in m.wraps}
            idx = self._muscle_points[i]
            for s in range(len(idx) - 1):
                a, b = idx[s], idx[s + 1]
                if s in wrapped:
                    w = wrapped[s]
                    self._wraps.append((i, a, b, w, BODY_INDEX[w.body], rotation_xyz(w.xyz_body_rotation),
                                        np.array(w.translation, float), s))
                else:
                    straight_a.append(a), straight_b.append(b), straight_m.append(i)
        self._sa = np.array(straight_a, np.int64)
        self._sb = np.array(straight_b, np.int64)
        self._sm = np.array(straight_m, np.int64)
        # the q columns a segment can depend on: those of the chains its points (and wrap body) move with
        chain = {0: (NQ, 0), 1: (0, 6), 2: (6, NQ)}  # femur: none; tibia 0-5; patella 6-11

        def columns(*bodies):
            return min(chain[b][0] for b in bodies), max(chain[b][1] for b in bodies)

        cols = [columns(self._body[a], self._body[b]) for a, b in zip(straight_a, straight_b)]
        self._slo = np.array([c[0] for c in cols], np.int64)
        self._shi = np.array([c[1] for c in cols], np.int64)
        self._n = len(muscle_set.muscles)
        # wrap constants (q-independent), as arrays for the kernels
        nw = len(self._wraps)
        self._wm = np.array([w[0] for w in self._wraps], np.int64)
        self._wab = np.array([[w[1], w[2]] for w in self._wraps], np.int64).reshape(nw, 2)
        self._wbody = np.array([w[4] for w in self._wraps], np.int64)
        self._wR0 = np.array([w[5] for w in self._wraps], float).reshape(nw, 3, 3)
        self._wc0 = np.array([w[6] for w in self._wraps], float).reshape(nw, 3)
        self._wkey = [(w[0], w[7]) for w in self._wraps]
        cols = [columns(self._body[w[1]], self._body[w[2]], w[4]) for w in self._wraps]
        self._wlo = np.array([c[0] for c in cols], np.int64)
        self._whi = np.array([c[1] for c in cols], np.int64)
        objs = [w[3] for w in self._wraps]
        self._wkind = np.array([0 if o.kind == "cylinder" else 1 for o in objs], np.int64)
        self._wradius = np.array([o.radius if o.kind == "cylinder" else 0.0 for o in objs], float)
        quad = [_QUADRANTS[o.quadrant] if o.kind == "cylinder" else (0, 1.0) for o in objs]
        self._wqaxis = np.array([q[0] for q in quad], np.int64)
        self._wqsign = np.array([q[1] for q in quad], float)
        self._wlength = np.array([o.length if (o.kind == "cylinder" and o.length is not None) else -1.0
                                  for o in objs], float)
        self._wdims = np.array([o.dimensions if o.kind == "ellipsoid" else (1.0, 1.0, 1.0) for o in objs],
                               float).reshape(nw, 3)
        self._warm = {}  # scratch: last ellipsoid-path solution per wrapped segment (warm start)

    def evaluate(self, state: KinematicState, second_order: bool = True) -> PathEvaluation:
        """L_MT (13,), dL/dq (13, 12) and (if ``second_order``) d2L/dq2 (13, 12, 12), exact."""
        tib, pat = state.tibia, state.patella
        if second_order:
            dJt, dJp = tib.jacobian_derivative, pat.jacobian_derivative
            if dJt is None or dJp is None:
                raise Knee3dError("second-order muscle paths need the bodies' jacobian_derivative "
                                  "(compute the kinematics with derivatives=True, patella=True)")
        else:
            dJt = dJp = _NO_JACOBIAN_DERIVATIVE
        kin = (tib.rotation, tib.translation, tib.jacobian, dJt, pat.rotation, pat.translation, pat.jacobian, dJp)
        x, dx, d2x = _path_points(self._local, self._body, *kin, second_order)
        n = self._n
        L = np.zeros(n)
        dL = np.zeros((n, NQ))
        d2L = np.zeros((n, NQ, NQ)) if second_order else np.zeros((1, NQ, NQ))
        _straight_segments(x, dx, d2x, self._sa, self._sb, self._sm, self._slo, self._shi, L, dL, d2L, second_order)
        nw = len(self._wraps)
        wact = np.zeros(nw, bool)
        lw = np.empty(nw)
        gw = np.empty((nw, 6))
        hw = np.empty((nw, 6, 6))
        tangents = np.empty((nw, 2, 3))
        ell = np.zeros(nw, bool)
        vertices = {}
        if nw:
            # wrapped segments: end points in the wrap frames, then every wrap in its local frame
            u, U, d2U = _wrap_coordinates(x, dx, d2x, self._wab, self._wbody, self._wR0, self._wc0, self._wlo,
                                          self._whi, *kin, second_order)
            _local_wraps(u, self._wkind, self._wradius, self._wqaxis, self._wqsign, self._wlength, self._wdims,
                         lw, gw, hw, wact, tangents, ell)
            idx = np.flatnonzero(ell)
            if idx.size:  # all wrapped ellipsoid segments in one batched solve
                warms = [self._warm.setdefault(self._wkey[j], {}) for j in idx]
                lw[idx], gw[idx], hw[idx], y = _ellipsoid_solve(u[idx, 0], u[idx, 1], self._wdims[idx],
                                                                self.ellipsoid_chords, warms)
                wact[idx] = True
                vertices = dict(zip(idx.tolist(), y))
            _add_wraps(L, dL, d2L, self._wm, self._wlo, self._whi, lw, gw, hw, U, d2U, second_order)
        active = np.zeros(n, bool)
        active[self._wm[wact]] = True

        def points():
            wrap_pts = {}
            for j in np.flatnonzero(wact):
                i, wb, R0, c0, seg = (self._wraps[j][k] for k in (0, 4, 5, 6, 7))
                RW = np.eye(3) if wb == 0 else (tib.rotation if wb == 1 else pat.rotation)
                tW = np.zeros(3) if wb == 0 else (tib.translation if wb == 1 else pat.translation)
                local = vertices[j] if j in vertices else tangents[j]
                wrap_pts[(i, seg)] = (local @ R0.T + c0) @ RW.T + tW
            out = []
            for i, ids in enumerate(self._muscle_points):
                chain = [x[ids[0]][None]]
                for s in range(1, len(ids)):
                    if (i, s - 1) in wrap_pts:
                        chain.append(wrap_pts[(i, s - 1)])
                    chain.append(x[ids[s]][None])
                out.append(np.concatenate(chain))
            return tuple(out)

        return PathEvaluation(L, dL, d2L if second_order else None, _PathPoints(n, points), active)


# ----------------------------------------------------------------------------------------------
# Hill-type musculotendon model, isometric (Zajac 1989; Millard 2012 or Thelen 2003 curves; linear tendon)

PASSIVE_ONSET_BLEND = 0.005  # half-width (in l/l0) of the C1 blend at the passive curve's onset


def passive_force_length(l_norm, shape, strain_at_one, blend=PASSIVE_ONSET_BLEND):
    """Thelen (2003) passive exponential f_PE = (exp(k z/eps0) - 1)/(exp(k) - 1) with z = l - 1 > 0;
    and its derivative. The slope jump of that curve at l = 1 (z = 0) stalls Newton's method at
    passive muscles sitting there, so z is replaced by the C1 blend z = (l - 1 + b)^2 / (4 b) for
    |l - 1| < b (b = 0.005; 0 below, l - 1 above): a change of at most 2e-5 F0 in force."""
    d = l_norm - 1.0
    b = blend
    z = np.where(d >= b, d, np.where(d <= -b, 0.0, (d + b) ** 2 / (4 * b)))
    dz = np.where(d >= b, 1.0, np.where(d <= -b, 0.0, (d + b) / (2 * b)))
    ex = np.exp(shape * z / strain_at_one)
    den = np.expm1(shape)
    f = (ex - 1.0) / den
    df = shape / strain_at_one * ex / den * dz
    return f, df


@dataclass
class HillSolution:
    """Isometric Hill solution per muscle (SI): tendon force F_T (= musculotendon force), its exact
    derivative dF_T/dL_MT at fixed activation, fibre length, pennation angle, tendon length, and
    the per-muscle convergence flag (``converged``) and Newton/bisection iterations used."""

    tendon_force: np.ndarray
    dforce_dlength: np.ndarray
    fiber_length: np.ndarray
    pennation_angle: np.ndarray
    tendon_length: np.ndarray
    normalized_fiber_length: np.ndarray
    converged: np.ndarray
    iterations: int


class HillModel:
    """Isometric musculotendon equilibrium of all muscles of a :class:`MuscleSet`, vectorized.

    Unknown: tendon force F_T. With c = eps0_T l_Ts / F0 (linear tendon, Zajac 1989; eps0_T the
    tendon strain at F0); l_T = l_Ts (1 + eps0_T F_T/F0); projected fibre length x = L_MT - l_T;
    constant-thickness pennation l_M = sqrt(w^2 + x^2), w = l0 sin(alpha0), cos(alpha) = x/l_M;
    fibre force F_M = F0 (a f_L(l_M/l0) + f_PE(l_M/l0)) with the curves of ``hill.curves``
    (Millard 2012 Bezier curves, knee3d.muscle_curves, or Thelen 2003). The isometric equation is
    f(F_T, L_MT, a) = F_T - F_M cos(alpha) = 0 (slack tendon, L_MT <= l_Ts: F_T = 0).
    """

    def __init__(self, muscle_set: MuscleSet):
        ms = muscle_set.muscles
        self.names = muscle_set.names
        h = self.hill = muscle_set.hill
        self.F0 = np.array([m.max_isometric_force for m in ms])
        self.l0 = np.array([m.optimal_fiber_length for m in ms])
        self.lts = np.array([m.tendon_slack_length for m in ms])
        self.alpha0 = np.array([m.pennation_angle_at_optimal for m in ms])
        self.width = self.l0 * np.sin(self.alpha0)
        self.passive_strain = np.array([h.passive_strain_at_one_norm_force if m.passive_strain_at_one_norm_force is None
                                        else m.passive_strain_at_one_norm_force for m in ms])
        self._curves = _curve_arrays(h, self.passive_strain)

    def solve(self, length, activation, tol: float = 1e-10, max_iter: int = 100,
              strict: bool = True) -> HillSolution:
        """Solve f(F_T, L_MT, a) = 0 for F_T for all muscles at once (safeguarded Newton).

        Bracket [0, F0 (L_MT/l_Ts - 1)/eps0_T] (f < 0 at the low end, > 0 at the high end, where the
        fibre is perpendicular); Newton steps outside the bracket are replaced by bisection.
        Converged when |f| <= tol F0. dF_T/dL_MT = F'_x / (1 + c F'_x) (implicit function theorem,
        F'_x = d(F_M cos alpha)/dx, c = eps0_T l_Ts/F0). ``strict``: raise MuscleSolveError naming
        the muscles that did not converge (else flag them in ``converged``).
        """
        L = np.asarray(length, float)
        a = np.asarray(activation, float)
        if a.size and (a.min() < 0 or a.max() > 1):
            raise ValueError("activation must lie in [0, 1]")
        # F0 and lts are read at every call (the muscle calibration changes them in place)
        F0, l0, lts, width = (np.asarray(v, float) for v in (self.F0, self.l0, self.lts, self.width))
        if L.shape != F0.shape:
            L = np.broadcast_to(L, F0.shape)
        if a.shape != F0.shape:
            a = np.broadcast_to(a, F0.shape)
        kind, consts, act, pas = self._curves
        out = _hill_solve_kernel(L, a, F0, l0, lts, width, float(self.hill.tendon_strain_at_one_norm_force), kind,
                                 consts, self.passive_strain, act[0], act[1], act[2], pas[0], pas[1], pas[2],
                                 float(tol), int(max_iter))
        F, dFdL, lm, alpha, lt, ln, r, converged, it = out
        if strict and not np.all(converged):
            bad = [n for n, ok in zip(self.names, converged) if not ok]
            raise MuscleSolveError(f"isometric Hill equation did not converge for {bad} "
                                   f"(|f| = {np.abs(r)[~converged]} N)")
        return HillSolution(tendon_force=F, dforce_dlength=dFdL, fiber_length=lm, pennation_angle=alpha,
                            tendon_length=lt, normalized_fiber_length=ln, converged=converged, iterations=int(it))


THELEN, MILLARD = 0, 1


def _ends(curve) -> np.ndarray:
    return np.array([curve.x_start, curve.x_end, curve.y_start, curve.y_end, curve.slope_start, curve.slope_end])


def _curve_arrays(h: HillConstants, passive_strain: np.ndarray):
    """The curve data the kernels read: (kind, Thelen constants, active (xp, yp, ends), passive
    (xp, yp, ends) stacked per muscle); the Bezier arrays are 1-section dummies for Thelen."""
    consts = np.array([h.active_force_length_width, h.passive_force_shape, PASSIVE_ONSET_BLEND,
                       math.expm1(h.passive_force_shape)])
    if h.curves == "thelen2003":
        d = np.zeros((1, 6))
        n = passive_strain.size
        return THELEN, consts, (d, d, np.zeros(6)), (np.zeros((n, 1, 6)), np.zeros((n, 1, 6)), np.zeros((n, 6)))
    act = active_force_length_curve(h.active_min_norm_fiber_length, h.active_transition_norm_fiber_length,
                                    h.active_max_norm_fiber_length, h.active_shallow_ascending_slope,
                                    h.active_minimum_value)
    pas = [fiber_force_length_curve(0.0, float(e)) for e in passive_strain]
    return (MILLARD, consts, (np.ascontiguousarray(act.x_points), np.ascontiguousarray(act.y_points), _ends(act)),
            (np.stack([c.x_points for c in pas]), np.stack([c.y_points for c in pas]), np.stack([_ends(c) for c in pas])))


@_jit
def _fiber_force_scalar(x, a, F0, l0, w, kind, consts, pe_strain, axp, ayp, aend, pxp, pyp, pend):
    """F_M cos(alpha) and its x-derivative for one muscle (the expressions of the class docstring)."""
    lm = math.sqrt(w * w + x * x)
    ln = lm / l0
    if kind == MILLARD:
        fl, dfl, _ = bezier_value(axp, ayp, aend[0], aend[1], aend[2], aend[3], aend[4], aend[5], ln)
        fp, dfp, _ = bezier_value(pxp, pyp, pend[0], pend[1], pend[2], pend[3], pend[4], pend[5], ln)
    else:
        fl_width, pe_shape, b, pe_den = consts[0], consts[1], consts[2], consts[3]
        dl = ln - 1.0
        fl = math.exp(-(dl * dl) / fl_width)
        dfl = -2.0 * dl / fl_width * fl
        if dl >= b:
            zz, dz = dl, 1.0
        elif dl <= -b:
            zz, dz = 0.0, 0.0
        else:
            zz, dz = (dl + b) * (dl + b) / (4 * b), (dl + b) / (2 * b)
        ex = math.exp(pe_shape * zz / pe_strain)
        fp = (ex - 1.0) / pe_den
        dfp = pe_shape / pe_strain * ex / pe_den * dz
    fn = a * fl + fp
    dfn = a * dfl + dfp
    cos = x / lm
    F = F0 * fn * cos
    dF = F0 * (dfn * cos * cos / l0 + fn * (w * w) / lm ** 3.0)
    return F, dF


@_jit
def _hill_solve_kernel(L, act, F0, l0, lts, width, eps, kind, consts, pe_strain, axp, ayp, aend, pxp, pyp, pend,
                       tol, max_iter):
    """The safeguarded Newton of :meth:`HillModel.solve`, muscle by muscle; the reported iteration
    count is the largest over the muscles (1 if all are slack, ``max_iter`` if one never does)."""
    n = L.shape[0]
    F_out = np.empty(n)
    dF_out = np.empty(n)
    lm_out = np.empty(n)
    alpha_out = np.empty(n)
    lt_out = np.empty(n)
    ln_out = np.empty(n)
    r_out = np.empty(n)
    conv = np.empty(n, dtype=np.bool_)
    it_all = 1
    for m in range(n):
        c = eps * lts[m] / F0[m]
        slack = L[m] <= lts[m]
        lo = 0.0
        hi = 0.0 if slack else (L[m] - lts[m]) / c
        F = 0.0 if slack else 0.5 * hi
        # start from the rigid-tendon estimate when it lies inside the bracket
        Fr, _ = _fiber_force_scalar(max(L[m] - lts[m], 0.0), act[m], F0[m], l0[m], width[m], kind, consts,
                                    pe_strain[m], axp, ayp, aend, pxp[m], pyp[m], pend[m])
        if Fr > lo and Fr < hi:
            F = Fr
        k = 1
        if not slack:
            k = max_iter
            for it in range(1, max_iter + 1):
                x = L[m] - lts[m] - c * F
                Fa, dFa = _fiber_force_scalar(x, act[m], F0[m], l0[m], width[m], kind, consts, pe_strain[m], axp,
                                              ayp, aend, pxp[m], pyp[m], pend[m])
                r = F - Fa
                if abs(r) <= tol * F0[m]:
                    k = it
                    break
                if r < 0:
                    lo = F
                if r > 0:
                    hi = F
                dr = 1.0 + c * dFa
                Fn = F - r / dr
                if not np.isfinite(Fn) or Fn <= lo or Fn >= hi or dr <= 0:
                    Fn = 0.5 * (lo + hi)
                F = Fn
        it_all = max(it_all, k)
        x = L[m] - lts[m] - c * F
        Fa, dFa = _fiber_force_scalar(x, act[m], F0[m], l0[m], width[m], kind, consts, pe_strain[m], axp, ayp, aend,
                                      pxp[m], pyp[m], pend[m])
        r = F - Fa
        r_out[m] = r
        conv[m] = slack or abs(r) <= tol * F0[m]
        dr = 1.0 + c * dFa
        lm = math.sqrt(width[m] * width[m] + x * x)
        if slack:
            F_out[m], dF_out[m] = 0.0, 0.0
            lm_out[m], alpha_out[m], ln_out[m] = np.nan, np.nan, np.nan
            lt_out[m] = L[m]
        else:
            F_out[m] = F
            dF_out[m] = dFa / dr
            lm_out[m] = lm
            alpha_out[m] = math.atan2(width[m], x)
            lt_out[m] = lts[m] * (1 + eps * F / F0[m])
            ln_out[m] = lm / l0[m]
    return F_out, dF_out, lm_out, alpha_out, lt_out, ln_out, r_out, conv, it_all


# ----------------------------------------------------------------------------------------------
# generalized forces

def muscle_generalized_force(tendon_force, dforce_dlength, dL, d2L=None):
    """tau = -sum_m F_T,m dL_m/dq (12,), and its exact Jacobian
    dtau/dq = -sum_m [(dF_T/dL)_m dL_m dL_m^T + F_T,m d2L_m] (12, 12) when ``d2L`` is given."""
    F = np.asarray(tendon_force, float)
    tau = -F @ dL
    if d2L is None:
        return tau, None
    dF = np.asarray(dforce_dlength, float)
    jac = -np.einsum("m,mk,mj->kj", dF, dL, dL) - np.einsum("m,mkj->kj", F, d2L)
    return tau, jac
