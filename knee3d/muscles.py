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
  Solved for all wrapped ellipsoid segments at once by batched Newton from the warm start plus a
  first-order predictor, with a damped-Newton fallback (docs/muscles.md, section 2).

The Hill model is :func:`solve_isometric` (Zajac 1989; Thelen 2003 curves; linear tendon).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import Knee3dError
from .kinematics import NQ, KinematicState, point_jacobians
from .muscle_parameters import HillConstants, MuscleSet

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
# point kinematics

def _body_kinematics(body, local: np.ndarray, second_order: bool):
    """World positions x (m,3), dx/dq (m,3,n) and d2x/dq2 (m,3,n,n) of body-fixed points.

    d2x/dq_k dq_j = dv_k/dq_j + domega_k/dq_j x x + omega_k x dx/dq_j (dJ[:, k, j] = dJ_k/dq_j).
    """
    m = local.shape[0]
    if body is None:  # femur = universe
        return local.copy(), np.zeros((m, 3, NQ)), (np.zeros((m, 3, NQ, NQ)) if second_order else None)
    x = body.points_to_world(local)
    dx = point_jacobians(x, body.jacobian)
    if not second_order:
        return x, dx, None
    dJ = body.jacobian_derivative
    dv, dw = dJ[:3], dJ[3:]  # (3, k, j)
    w = body.jacobian[3:]  # (3, k)
    term1 = dv[None] + np.cross(dw[None], x[:, :, None, None], axis=1)
    term2 = np.cross(w[None, :, :, None], dx[:, :, None, :], axis=1)
    return x, dx, term1 + term2


def _relative_coordinates(x, dx, d2x, body, R0, c0):
    """Coordinates u = R0^T (R_W^T (x - t_W) - c0) of world points in frames fixed to body W.

    Batched over m points: x (m, 3), dx (m, 3, n), d2x (m, 3, n, n) or None; each point has its own
    wrap frame R0 (m, 3, 3), c0 (m, 3) on the common body W (None: the femur = world).
    du_k = R0^T R_W^T (dx_k - P_k), P_k = v_k + omega_k x x (velocity of W's point at x);
    d2u_kj = R0^T R_W^T (-omega_j x (dx_k - P_k) + d2x_kj - dv_k/dq_j - domega_k/dq_j x x
    - omega_k x dx_j).
    """
    if body is None:
        u = np.einsum("ma,mab->mb", x - c0, R0)
        du = np.einsum("mab,mak->mbk", R0, dx)
        d2u = None if d2x is None else np.einsum("mab,makj->mbkj", R0, d2x)
        return u, du, d2u
    RW, tW, J = body.rotation, body.translation, body.jacobian
    M = RW @ R0
    u = np.einsum("ma,mab->mb", x - tW, M) - np.einsum("ma,mab->mb", c0, R0)
    P = point_jacobians(x, J)
    a = dx - P
    du = np.einsum("mab,mak->mbk", M, a)
    if d2x is None:
        return u, du, None
    w = J[3:]
    dJ = body.jacobian_derivative
    inner = (-np.cross(w[None, :, None, :], a[:, :, :, None], axis=1) + d2x
             - dJ[:3][None] - np.cross(dJ[3:][None], x[:, :, None, None], axis=1)
             - np.cross(w[None, :, :, None], dx[:, :, None, :], axis=1))
    d2u = np.einsum("mab,makj->mbkj", M, inner)
    return u, du, d2u


# ----------------------------------------------------------------------------------------------
# wrapping surfaces: length f(p1, p2) with gradient (6,) and Hessian (6, 6) in the local frame

def _straight(p1, p2):
    d = p2 - p1
    l = np.linalg.norm(d)
    e = d / l
    g = np.concatenate([-e, e])
    P = (np.eye(3) - np.outer(e, e)) / l
    H = np.block([[P, -P], [-P, P]])
    return l, g, H


def cylinder_wrap(p1, p2, radius: float, quadrant: str = "all", length: float | None = None):
    """Shortest path from p1 to p2 (local frame, axis z) around a cylinder of radius R.

    Returns (l, grad (6,), hess (6,6), active, tangent points (2,3) or None). Inactive (straight
    line) when the cross-section segment misses the circle, or, for a quadrant constraint, when
    it also passes on the allowed side; with a quadrant the path goes round the allowed side (as
    OpenSim's WrapCylinder). Active: l = sqrt(H^2 + Z^2), H = l1 + l2 + R theta.
    """
    R = radius
    rho = np.array([np.hypot(p1[0], p1[1]), np.hypot(p2[0], p2[1])])
    if np.any(rho <= R):  # an end point inside the cylinder: OpenSim does not wrap either
        return (*_straight(p1, p2), False, None)
    phi = np.array([np.arctan2(p1[1], p1[0]), np.arctan2(p2[1], p2[0])])
    alpha = np.arccos(R / rho)
    cands = []
    for s in (1.0, -1.0):
        dphi = np.mod(s * (phi[1] - phi[0]), 2 * np.pi)
        theta = dphi - alpha[0] - alpha[1]
        mid = phi[0] + s * (alpha[0] + 0.5 * theta)
        cands.append((s, dphi, theta, mid))
    short = min(cands, key=lambda c: c[1])
    if quadrant == "all":
        s, dphi, theta, mid = short
        if theta <= 0.0:
            return (*_straight(p1, p2), False, None)
    else:
        axis = {"x": 0, "+x": 0, "-x": 0, "y": 1, "+y": 1, "-y": 1}[quadrant]
        sign = -1.0 if quadrant.startswith("-") else 1.0
        u_axis = np.zeros(2)
        u_axis[axis] = sign
        ok = [c for c in cands if np.cos(c[3]) * u_axis[0] + np.sin(c[3]) * u_axis[1] > 0.0]
        c = min(ok, key=lambda c: c[1]) if ok else short
        s, dphi, theta, mid = c
        if c is short and theta <= 0.0:
            return (*_straight(p1, p2), False, None)
    l_t = np.sqrt(rho ** 2 - R ** 2)
    H = l_t[0] + l_t[1] + R * theta
    Z = p2[2] - p1[2]
    L = np.hypot(H, Z)
    # tangent points
    a1, a2 = phi[0] + s * alpha[0], phi[1] - s * alpha[1]
    z1 = p1[2] + Z * l_t[0] / H
    z2 = p1[2] + Z * (l_t[0] + R * theta) / H
    tangents = np.array([[R * np.cos(a1), R * np.sin(a1), z1], [R * np.cos(a2), R * np.sin(a2), z2]])
    if length is not None and all(abs(t[2]) > 0.5 * length for t in tangents):
        return (*_straight(p1, p2), False, None)
    # gradient/Hessian of H (separable: h(rho_1) + h(rho_2) + R s (phi_2 - phi_1))
    gH = np.zeros(6)
    HH = np.zeros((6, 6))
    for i, (p, sg) in enumerate(((p1, -1.0), (p2, 1.0))):
        x, y = p[0], p[1]
        r = rho[i]
        rh = np.array([x, y]) / r
        dphi_ = np.array([-y, x]) / r ** 2
        d2phi = np.array([[2 * x * y, y * y - x * x], [y * y - x * x, -2 * x * y]]) / r ** 4
        h1 = l_t[i] / r
        h2 = R * R / (l_t[i] * r * r)
        sl = slice(3 * i, 3 * i + 2)
        gH[sl] = h1 * rh + sg * R * s * dphi_
        HH[sl, sl] = h2 * np.outer(rh, rh) + h1 * (np.eye(2) - np.outer(rh, rh)) / r + sg * R * s * d2phi
    gZ = np.array([0, 0, -1.0, 0, 0, 1.0])
    g = (H * gH + Z * gZ) / L
    hess = (np.outer(gH, gH) + H * HH + np.outer(gZ, gZ) - np.outer(g, g)) / L
    return L, g, hess, True, tangents


def _segment_hits_ellipsoid(p1, p2, dims) -> bool:
    a = p1 / dims
    b = p2 / dims
    d = b - a
    A, B, C = d @ d, 2 * a @ d, a @ a - 1.0
    if C <= 0.0 or b @ b - 1.0 <= 0.0:
        return False  # an end point inside: no wrap (as OpenSim)
    disc = B * B - 4 * A * C
    if disc <= 0.0:
        return False
    t = (-B - np.sqrt(disc)) / (2 * A)
    return 0.0 < t < 1.0


def _ellipsoid_chart(th, D):
    """Surface points y = D S(u, v) and their chart derivatives, for th (K, N+1, 2) = (u, v).

    S is the unit sphere in spherical coordinates (pole along the chart's third axis); D (K, 3, 3)
    scales by the semi-axes and permutes the pole onto the wrap-plane normal. Returns y, y_u, y_v,
    y_uu, y_uv, y_vv, each (K, N+1, 3).
    """
    u, v = th[..., 0], th[..., 1]
    cu, su, cv, sv = np.cos(u), np.sin(u), np.cos(v), np.sin(v)
    z = np.zeros_like(u)
    S = np.stack([cu * cv, su * cv, sv], -1)
    Su = np.stack([-su * cv, cu * cv, z], -1)
    Sv = np.stack([-cu * sv, -su * sv, cv], -1)
    Suu = np.stack([-cu * cv, -su * cv, z], -1)
    Suv = np.stack([su * sv, -cu * sv, z], -1)
    Svv = np.stack([-cu * cv, -su * cv, -sv], -1)
    Dt = np.swapaxes(D, 1, 2)[:, None]  # (K, 1, 3, 3)
    return [(A[..., None, :] @ Dt)[..., 0, :] for A in (S, Su, Sv, Suu, Suv, Svv)]


def _ellipsoid_model(th, p1, p2, D, W, N, need_hess=True):
    """F(th) = |p1 - y_0| + sqrt(N sum |y_{k+1} - y_k|^2) + |y_N - p2| (+ end-segment guard) for a
    batch of K problems (th (K, N+1, 2); p1, p2, W = dims^-2 (K, 3); D (K, 3, 3)).

    Returns a dict: F (K,), g = dF/dth (K, 2(N+1)), and with ``need_hess`` the Hessian H (K, n, n)
    assembled from its block-tridiagonal + rank-one structure:
    H = J^T [(N/G) (Lap x I3) - N^2/(4 G^3) gS gS^T + end blocks] J + (F_y . y_ab) curvature blocks,
    with J = blockdiag(dy_k/dth_k) and gS = dS/dy = 2 Lap y.
    """
    K, N1 = th.shape[0], th.shape[1]
    y, yu, yv, yuu, yuv, yvv = _ellipsoid_chart(th, D)
    d1, d2 = p1 - y[:, 0], p2 - y[:, -1]
    l1, l2 = np.sqrt(np.sum(d1 * d1, 1)), np.sqrt(np.sum(d2 * d2, 1))
    dy = np.diff(y, axis=1)
    G = np.sqrt(N * np.sum(dy * dy, (1, 2)))
    F = l1 + G + l2
    lapy = np.zeros_like(y)
    lapy[:, :-1] -= dy
    lapy[:, 1:] += dy
    gS = 2.0 * lapy
    FY = (N / (2.0 * G))[:, None, None] * gS
    e1, e2 = d1 / l1[:, None], d2 / l2[:, None]
    FY[:, 0] -= e1
    FY[:, -1] -= e2
    # guard (zero at the wrapped solution): the end segments must not enter the body,
    # c = (p - y).W y >= 0 with W = diag(dims^-2); penalty kappa max(0, -c)^3 (C2)
    pen = []
    for j, p in ((0, p1), (N1 - 1, p2)):
        c = np.sum((p - y[:, j]) * (W * y[:, j]), 1)
        mneg = np.maximum(-c, 0.0)
        if np.any(mneg > 0.0):
            dm = -(W * p - 2.0 * W * y[:, j])
            F = F + PENALTY * mneg ** 3
            FY[:, j] += (3.0 * PENALTY * mneg ** 2)[:, None] * dm
            pen.append((j, mneg, dm))
    Jy = np.stack([yu, yv], -1)  # (K, N+1, 3, 2)
    g = np.einsum("kna,knab->knb", FY, Jy).reshape(K, 2 * N1)
    # round-off level of g: F_y carries (N/G) Lap y, a difference of O(|y|) terms, times dy/dth
    gfloor = 64.0 * np.finfo(float).eps * (N / G) * np.max(np.abs(y), (1, 2)) * np.max(np.abs(D), (1, 2))
    out = dict(F=F, g=g, y=y, Jy=Jy, d1=d1, d2=d2, l1=l1, l2=l2, e1=e1, e2=e2, pen=bool(pen),
               gfloor=gfloor)
    if not need_hess:
        return out
    eye3 = np.eye(3)
    P1m = (eye3 - e1[:, :, None] * e1[:, None, :]) / l1[:, None, None]
    P2m = (eye3 - e2[:, :, None] * e2[:, None, :]) / l2[:, None, None]
    a = (N / G)[:, None, None, None]
    JtJ = np.einsum("knai,knaj->knij", Jy, Jy)
    lapd = np.full(N1, 2.0)
    lapd[0] = lapd[-1] = 1.0
    diag = a * lapd[None, :, None, None] * JtJ
    fyy = np.einsum("kna,kna->kn", FY, yuu)
    fyv = np.einsum("kna,kna->kn", FY, yuv)
    fvv = np.einsum("kna,kna->kn", FY, yvv)
    diag[..., 0, 0] += fyy
    diag[..., 0, 1] += fyv
    diag[..., 1, 0] += fyv
    diag[..., 1, 1] += fvv
    diag[:, 0] += np.swapaxes(Jy[:, 0], 1, 2) @ P1m @ Jy[:, 0]
    diag[:, -1] += np.swapaxes(Jy[:, -1], 1, 2) @ P2m @ Jy[:, -1]
    for j, mneg, dm in pen:
        Mp = PENALTY * (6.0 * mneg[:, None, None] * dm[:, :, None] * dm[:, None, :]
                        + 6.0 * (mneg ** 2)[:, None, None] * (W[:, :, None] * eye3))
        diag[:, j] += np.swapaxes(Jy[:, j], 1, 2) @ Mp @ Jy[:, j]
    off = -a * np.einsum("knai,knaj->knij", Jy[:, :-1], Jy[:, 1:])
    H = np.zeros((K, N1, 2, N1, 2))
    Hv = H.transpose(0, 1, 3, 2, 4)  # (K, N+1, N+1, 2, 2) view
    i = np.arange(N1)
    Hv[:, i, i] = diag
    Hv[:, i[:-1], i[1:]] = off
    Hv[:, i[1:], i[:-1]] = np.swapaxes(off, 2, 3)
    H = H.reshape(K, 2 * N1, 2 * N1)
    v = np.einsum("kna,knai->kni", gS, Jy).reshape(K, 2 * N1)
    H -= (N * N / (4.0 * G ** 3))[:, None, None] * v[:, :, None] * v[:, None, :]
    out.update(H=H, P1m=P1m, P2m=P2m)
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


def _ellipsoid_newton(th, p1, p2, D, W, N, max_iter=12, step_tol=2e-8, g_accept=1e-8):
    """Pure Newton on dF/dth = 0 for a batch (all unconverged problems step together).

    Returns (th, model at th (no Hessian), last Hessian, ok (K,)). A problem fails (ok False) if its
    Hessian is not positive definite, a step exceeds 0.3 rad or F increases. Converged: the last
    Newton step is below ``step_tol`` (rad) in every vertex coordinate (that step is applied; by
    quadratic convergence the remaining error is ~ C step_tol^2, C ~ 1e2 here), or |dF/dth| is at
    its round-off floor. Near the straight/wrapped transition H is nearly singular (eigenvalues
    ~1e-8) and the steps stagnate at round-off noise: after ``max_iter`` a problem with a positive
    definite H and max |dF/dth| < ``g_accept`` is accepted (the old solver accepted 1e-7).
    """
    K = th.shape[0]
    ok = np.ones(K, bool)
    done = np.zeros(K, bool)
    F_prev = np.full(K, np.inf)
    gmax = np.full(K, np.inf)
    H = None
    for it in range(max_iter):
        m = _ellipsoid_model(th, p1, p2, D, W, N)
        F, g, Hn = m["F"], m["g"], m["H"]
        act = ok & ~done
        H = Hn if H is None else np.where(act[:, None, None], Hn, H)
        ok &= ~act | (F <= F_prev + 1e-11 * np.abs(F))  # (allowance: round-off, flat directions)
        F_prev = np.where(act, F, F_prev)
        gmax = np.where(act, np.max(np.abs(g), 1), gmax)
        Hs = H.copy()
        try:
            np.linalg.cholesky(Hs)
        except np.linalg.LinAlgError:
            for i in range(K):
                try:
                    np.linalg.cholesky(Hs[i])
                except np.linalg.LinAlgError:
                    ok[i] = False
                    Hs[i] = np.eye(H.shape[1])
        step = -np.linalg.solve(Hs, g[..., None])[..., 0]
        smax = np.max(np.abs(step), 1)
        act = ok & ~done
        ok &= ~act | (smax <= 0.3)
        act &= ok
        step[~act] = 0.0
        th = th + step.reshape(th.shape)
        done |= act & ((smax < step_tol) | (np.max(np.abs(g), 1) < m["gfloor"]))
        if np.all(done | ~ok):
            break
    ok &= done | (gmax < g_accept)
    return th, _ellipsoid_model(th, p1, p2, D, W, N, need_hess=False), H, ok


def _ellipsoid_damped(th, p1, p2, D, W, N, max_iter=100, tol=1e-13):
    """Levenberg-Marquardt-damped Newton with a ratio test for one problem (batch of 1), for cold
    starts: a step is taken only if it lowers F as predicted by the quadratic model, which keeps
    the vertices in the basin of the wrapped path (far from it, long chords could cut through the
    body). Returns the last iterate (finished by :func:`_ellipsoid_newton`)."""
    model = lambda t, h=True: _ellipsoid_model(t[None].reshape(1, -1, 2), p1, p2, D, W, N, h)
    x = th.ravel().copy()
    m = model(x)
    F, g, Hth = m["F"][0], m["g"][0], m["H"][0]
    lam = np.linalg.eigvalsh(Hth)
    mu = max(0.0, -1.1 * lam[0]) + 1e-6 * lam[-1]
    eye = np.eye(len(x))
    for _ in range(max_iter):
        if np.max(np.abs(g)) < tol:
            break
        step = -np.linalg.solve(Hth + mu * eye, g)
        if np.max(np.abs(step)) > 0.2:  # at most 0.2 rad per vertex coordinate
            step *= 0.2 / np.max(np.abs(step))
        pred = g @ step + 0.5 * step @ Hth @ step
        if -pred < 1e-13 * F and lam[0] > 0.0:
            break  # close to the minimum the ratio test is round-off: finish with pure Newton
        x_new = x + step
        F_new = model(x_new, False)["F"][0]
        ratio = (F_new - F) / pred if pred < 0 else -1.0
        if ratio > 0.1:
            x = x_new
            m = model(x)
            F, g, Hth = m["F"][0], m["g"][0], m["H"][0]
            mu = mu * 0.2 if ratio > 0.5 else mu
            lam = np.linalg.eigvalsh(Hth)
            mu = max(mu, -1.1 * lam[0], 0.0)
        else:
            if np.max(np.abs(step)) < 1e-15:
                break
            mu = max(10.0 * mu, 1e-8 * np.abs(np.diag(Hth)).max())
    return x.reshape(th.shape)


def _ellipsoid_solve(P1, P2, dims, N, warms):
    """Equal-chord wrap paths of K wrapped segments (P1, P2 (K, 3) in the ellipsoid frames, dims
    (K, 3)), batched. ``warms``: per problem a dict (scratch; updated) holding the previous
    solution: chart axis k, vertices th, end points p and sensitivity dth/dp (for a first-order
    predictor). Returns (L (K,), grad (K, 6), hess (K, 6, 6), vertices (K, N+1, 3)).

    Path: batched Newton from the predicted warm start; any problem that fails restarts with the
    damped solver from its previous solution (without the predictor), then from the cold
    (great-circle) start; then MuscleSolveError.
    """
    K = len(P1)
    W = 1.0 / dims ** 2
    pcat = np.concatenate([P1, P2], 1)
    ks, th0 = np.zeros(K, int), np.zeros((K, N + 1, 2))
    cold = np.zeros(K, bool)
    raw = [None] * K
    for i, w in enumerate(warms):
        if w.get("th") is not None and w["th"].shape == (N + 1, 2):
            ks[i], raw[i] = w["k"], w["th"]
            pred = (w["S"] @ (pcat[i] - w["p"])).reshape(N + 1, 2)
            th0[i] = w["th"] + (pred if np.max(np.abs(pred)) < 0.3 else 0.0)
        else:
            ks[i], th0[i] = _ellipsoid_cold_start(P1[i], P2[i], dims[i], N)
            cold[i] = True
    D = np.array([_chart_matrix(k, d) for k, d in zip(ks, dims)])
    for i in np.flatnonzero(cold):  # cold starts need the damped solver first
        th0[i] = _ellipsoid_damped(th0[i], P1[i:i + 1], P2[i:i + 1], D[i:i + 1], W[i:i + 1], N)
    th, m, H, ok = _ellipsoid_newton(th0, P1, P2, D, W, N)
    for i in np.flatnonzero(~ok):
        sl = slice(i, i + 1)
        starts = [] if cold[i] else [("warm", raw[i])]
        starts.append(("cold", None))
        for kind, start in starts:
            if kind == "cold":
                ks[i], start = _ellipsoid_cold_start(P1[i], P2[i], dims[i], N)
                D[i] = _chart_matrix(ks[i], dims[i])
            t = _ellipsoid_damped(start, P1[sl], P2[sl], D[sl], W[sl], N)
            ti, mi, Hi, oki = _ellipsoid_newton(t[None], P1[sl], P2[sl], D[sl], W[sl], N, max_iter=30)
            if oki[0]:
                break
            if np.max(np.abs(mi["g"])) < _G_ACCEPT_STALLED and _psd(Hi[0]):
                break  # Newton stalled at round-off near the transition: same acceptance rule
            # nearly singular H (near the straight/wrapped transition): accept the damped solver's
            # point as the old solver did, if |dF/dth| < 1e-7 and H is positive definite there
            md = _ellipsoid_model(t[None], P1[sl], P2[sl], D[sl], W[sl], N)
            if np.max(np.abs(md["g"])) < _G_ACCEPT_STALLED and _psd(md["H"][0]):
                ti, Hi = t[None], md["H"]
                mi = _ellipsoid_model(ti, P1[sl], P2[sl], D[sl], W[sl], N, need_hess=False)
                break
        else:
            raise MuscleSolveError(f"ellipsoid wrap did not converge (|grad| = {np.max(np.abs(mi['g'])):.3g})")
        th[i] = ti[0]
        H[i] = Hi[0]
        for key in ("F", "g", "y", "Jy", "d1", "d2", "l1", "l2", "e1", "e2"):
            m[key][i] = mi[key][0]
    # derivatives of L(p) = F(th*(p), p): envelope theorem and implicit function theorem
    grad = np.concatenate([m["e1"], m["e2"]], 1)
    eye3 = np.eye(3)
    e1, e2, l1, l2 = m["e1"], m["e2"], m["l1"], m["l2"]
    P1m = (eye3 - e1[:, :, None] * e1[:, None, :]) / l1[:, None, None]
    P2m = (eye3 - e2[:, :, None] * e2[:, None, :]) / l2[:, None, None]
    n = 2 * (N + 1)
    Fpth = np.zeros((K, 6, n))  # d2F/dp dth (only the end vertices couple to p)
    Fpth[:, :3, :2] = -P1m @ m["Jy"][:, 0]
    Fpth[:, 3:, n - 2:] = -P2m @ m["Jy"][:, -1]
    X = np.linalg.solve(H, np.swapaxes(Fpth, 1, 2))  # H^-1 F_th,p (K, n, 6)
    hess = -Fpth @ X
    hess[:, :3, :3] += P1m
    hess[:, 3:, 3:] += P2m
    for i, w in enumerate(warms):
        w.update(k=int(ks[i]), th=th[i].copy(), p=pcat[i].copy(), S=-X[i])
    return m["F"], grad, hess, m["y"]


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

@dataclass
class PathEvaluation:
    """Musculotendon lengths and derivatives at one configuration.

    ``length`` (13,) m; ``jacobian`` dL/dq (13, 12); ``hessian`` d2L/dq2 (13, 12, 12) or None;
    ``points`` world path points per muscle (incl. wrap tangent/arc points) for viewers;
    ``wrap_active`` per muscle (True if any of its wraps is in contact).
    """

    length: np.ndarray
    jacobian: np.ndarray
    hessian: np.ndarray | None
    points: tuple
    wrap_active: np.ndarray

    @property
    def moment_arms(self) -> np.ndarray:
        """r = -dL/dq (13, 12): positive where shortening accompanies an increase of q_k."""
        return -self.jacobian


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
        self._local = np.array(locs, float)
        self._body = np.array(bodies)
        self._by_body = [np.flatnonzero(self._body == b) for b in range(3)]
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
        self._sa = np.array(straight_a, int)
        self._sb = np.array(straight_b, int)
        self._sm = np.array(straight_m, int)
        self._n = len(muscle_set.muscles)
        # wrap constants (q-independent), grouped by the body carrying the wrap object
        nw = len(self._wraps)
        self._wm = np.array([w[0] for w in self._wraps], int)
        self._wab = np.array([[w[1], w[2]] for w in self._wraps], int).reshape(nw, 2)
        self._wkind = [w[3].kind for w in self._wraps]
        self._wdims = [np.asarray(w[3].dimensions, float) if w[3].kind == "ellipsoid" else None
                       for w in self._wraps]
        self._wgroups = []
        for b in range(3):
            ws = np.array([j for j, w in enumerate(self._wraps) if w[4] == b], int)
            if ws.size:
                R0 = np.repeat(np.array([self._wraps[j][5] for j in ws]), 2, axis=0)
                c0 = np.repeat(np.array([self._wraps[j][6] for j in ws]), 2, axis=0)
                self._wgroups.append((b, ws, R0, c0))
        self._warm = {}  # scratch: last ellipsoid-path solution per wrapped segment (warm start)

    def evaluate(self, state: KinematicState, second_order: bool = True) -> PathEvaluation:
        """L_MT (13,), dL/dq (13, 12) and (if ``second_order``) d2L/dq2 (13, 12, 12), exact."""
        m = self._local.shape[0]
        x = np.empty((m, 3))
        dx = np.zeros((m, 3, NQ))
        d2x = np.zeros((m, 3, NQ, NQ)) if second_order else None
        body_states = (None, state.tibia, state.patella)
        for b, idx in enumerate(self._by_body):
            if idx.size == 0:
                continue
            xb, dxb, d2xb = _body_kinematics(body_states[b], self._local[idx], second_order)
            x[idx], dx[idx] = xb, dxb
            if second_order:
                d2x[idx] = d2xb
        n = self._n
        L = np.zeros(n)
        dL = np.zeros((n, NQ))
        d2L = np.zeros((n, NQ, NQ)) if second_order else None
        # straight segments, vectorized
        d = x[self._sb] - x[self._sa]
        ls = np.linalg.norm(d, axis=1)
        e = d / ls[:, None]
        D = dx[self._sb] - dx[self._sa]
        dls = np.einsum("sa,sak->sk", e, D)
        np.add.at(L, self._sm, ls)
        np.add.at(dL, self._sm, dls)
        if second_order:
            PD = D - e[:, :, None] * dls[:, None, :]
            d2ls = (np.einsum("sak,saj->skj", PD, D) / ls[:, None, None]
                    + np.einsum("sa,sakj->skj", e, d2x[self._sb] - d2x[self._sa]))
            np.add.at(d2L, self._sm, d2ls)
        # wrapped segments: end points in the wrap frames (batched per carrying body)
        nw = len(self._wraps)
        active = np.zeros(n, bool)
        if nw == 0:
            return PathEvaluation(L, dL, d2L, tuple(x[idx] for idx in self._muscle_points), active)
        u = np.empty((nw, 2, 3))
        U = np.empty((nw, 2, 3, NQ))
        d2U = np.empty((nw, 2, 3, NQ, NQ)) if second_order else None
        for b, ws, R0, c0 in self._wgroups:
            pts = self._wab[ws].ravel()
            ub, dub, d2ub = _relative_coordinates(x[pts], dx[pts], None if d2x is None else d2x[pts],
                                                  body_states[b], R0, c0)
            u[ws], U[ws] = ub.reshape(-1, 2, 3), dub.reshape(-1, 2, 3, NQ)
            if second_order:
                d2U[ws] = d2ub.reshape(-1, 2, 3, NQ, NQ)
        lw = np.empty(nw)
        gw = np.empty((nw, 6))
        hw = np.empty((nw, 6, 6))
        wact = np.zeros(nw, bool)
        wpts = [None] * nw
        ell = []
        for j, kind in enumerate(self._wkind):
            w = self._wraps[j][3]
            if kind == "cylinder":
                lw[j], gw[j], hw[j], wact[j], wpts[j] = cylinder_wrap(u[j, 0], u[j, 1], w.radius, w.quadrant,
                                                                      w.length)
            elif _segment_hits_ellipsoid(u[j, 0], u[j, 1], self._wdims[j]):
                ell.append(j)
            else:
                lw[j], gw[j], hw[j] = _straight(u[j, 0], u[j, 1])
        if ell:  # all wrapped ellipsoid segments in one batched solve
            warms = [self._warm.setdefault((self._wraps[j][0], self._wraps[j][7]), {}) for j in ell]
            lw[ell], gw[ell], hw[ell], y = _ellipsoid_solve(u[ell, 0], u[ell, 1],
                                                            np.array([self._wdims[j] for j in ell]),
                                                            self.ellipsoid_chords, warms)
            wact[ell] = True
            for j, yj in zip(ell, y):
                wpts[j] = yj
        Uf = U.reshape(nw, 6, NQ)
        np.add.at(L, self._wm, lw)
        np.add.at(dL, self._wm, np.einsum("wa,wak->wk", gw, Uf))
        if second_order:
            d2w = (np.einsum("wak,wab,wbj->wkj", Uf, hw, Uf)
                   + np.einsum("wa,wakj->wkj", gw, d2U.reshape(nw, 6, NQ, NQ)))
            np.add.at(d2L, self._wm, d2w)
        active[self._wm[wact]] = True
        wrap_pts = {}
        for j in np.flatnonzero(wact):
            i, wb, R0, c0, seg = (self._wraps[j][k] for k in (0, 4, 5, 6, 7))
            RW = np.eye(3) if wb == 0 else body_states[wb].rotation
            tW = np.zeros(3) if wb == 0 else body_states[wb].translation
            wrap_pts[(i, seg)] = (wpts[j] @ R0.T + c0) @ RW.T + tW
        points = []
        for i, idx in enumerate(self._muscle_points):
            chain = [x[idx[0]][None]]
            for s in range(1, len(idx)):
                if (i, s - 1) in wrap_pts:
                    chain.append(wrap_pts[(i, s - 1)])
                chain.append(x[idx[s]][None])
            points.append(np.concatenate(chain))
        return PathEvaluation(L, dL, d2L, tuple(points), active)


# ----------------------------------------------------------------------------------------------
# Hill-type musculotendon model, isometric (Zajac 1989; Thelen 2003 curves; linear tendon)

def active_force_length(l_norm, width):
    """Thelen (2003) active force-length Gaussian f_L = exp(-(l-1)^2/gamma) and df_L/dl."""
    f = np.exp(-(l_norm - 1.0) ** 2 / width)
    return f, -2.0 * (l_norm - 1.0) / width * f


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

    Unknown: tendon force F_T. With c = eps0_T l_Ts / F0 (linear tendon, Zajac 1989; eps0_T =
    0.033, Thelen 2003), l_T = l_Ts (1 + eps0_T F_T/F0); projected fibre length x = L_MT - l_T;
    constant-thickness pennation l_M = sqrt(w^2 + x^2), w = l0 sin(alpha0), cos(alpha) = x/l_M;
    fibre force F_M = F0 (a f_L(l_M/l0) + f_PE(l_M/l0)). The isometric equation is
    f(F_T, L_MT, a) = F_T - F_M cos(alpha) = 0 (slack tendon, L_MT <= l_Ts: F_T = 0).
    """

    def __init__(self, muscle_set: MuscleSet):
        ms = muscle_set.muscles
        self.names = muscle_set.names
        self.hill: HillConstants = muscle_set.hill
        self.F0 = np.array([m.max_isometric_force for m in ms])
        self.l0 = np.array([m.optimal_fiber_length for m in ms])
        self.lts = np.array([m.tendon_slack_length for m in ms])
        self.alpha0 = np.array([m.pennation_angle_at_optimal for m in ms])
        self.width = self.l0 * np.sin(self.alpha0)

    def fiber_force_along_tendon(self, x, activation):
        """F_M cos(alpha) as a function of the projected fibre length x, and its x-derivative."""
        h = self.hill
        lm = np.sqrt(self.width ** 2 + x ** 2)
        ln = lm / self.l0
        fl, dfl = active_force_length(ln, h.active_force_length_width)
        fp, dfp = passive_force_length(ln, h.passive_force_shape, h.passive_strain_at_one_norm_force)
        fn = activation * fl + fp
        dfn = activation * dfl + dfp
        cos = x / lm
        F = self.F0 * fn * cos
        dF = self.F0 * (dfn * cos * cos / self.l0 + fn * self.width ** 2 / lm ** 3)
        return F, dF

    def residual(self, tendon_force, length, activation):
        """f(F_T, L_MT, a) = F_T - F_M cos(alpha) (N), evaluated directly."""
        lt = self.lts * (1.0 + self.hill.tendon_strain_at_one_norm_force * tendon_force / self.F0)
        F, _ = self.fiber_force_along_tendon(length - lt, activation)
        return tendon_force - F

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
        if np.any((a < 0) | (a > 1)):
            raise ValueError("activation must lie in [0, 1]")
        eps = self.hill.tendon_strain_at_one_norm_force
        c = eps * self.lts / self.F0
        slack = L <= self.lts
        lo = np.zeros_like(L)
        hi = np.where(slack, 0.0, (L - self.lts) / c)
        F = np.where(slack, 0.0, 0.5 * hi)
        # start from the rigid-tendon estimate when it lies inside the bracket
        Fr, _ = self.fiber_force_along_tendon(np.maximum(L - self.lts, 0.0), a)
        F = np.where((Fr > lo) & (Fr < hi), Fr, F)
        done = slack.copy()
        it = 0
        for it in range(1, max_iter + 1):
            x = L - self.lts - c * F
            Fa, dFa = self.fiber_force_along_tendon(x, a)
            r = F - Fa
            done = done | (np.abs(r) <= tol * self.F0)
            if np.all(done):
                break
            lo = np.where(r < 0, F, lo)
            hi = np.where(r > 0, F, hi)
            dr = 1.0 + c * dFa
            with np.errstate(divide="ignore", invalid="ignore"):
                Fn = F - r / dr
            bad = ~np.isfinite(Fn) | (Fn <= lo) | (Fn >= hi) | (dr <= 0)
            Fn = np.where(bad, 0.5 * (lo + hi), Fn)
            F = np.where(done, F, Fn)
        x = L - self.lts - c * F
        Fa, dFa = self.fiber_force_along_tendon(x, a)
        r = F - Fa
        converged = slack | (np.abs(r) <= tol * self.F0)
        if strict and not np.all(converged):
            bad = [n for n, ok in zip(self.names, converged) if not ok]
            raise MuscleSolveError(f"isometric Hill equation did not converge for {bad} "
                                   f"(|f| = {np.abs(r)[~converged]} N)")
        dr = 1.0 + c * dFa
        dFdL = np.where(slack, 0.0, dFa / dr)
        lm = np.sqrt(self.width ** 2 + x ** 2)
        return HillSolution(tendon_force=np.where(slack, 0.0, F), dforce_dlength=dFdL,
                            fiber_length=np.where(slack, np.nan, lm),
                            pennation_angle=np.where(slack, np.nan, np.arctan2(self.width, x)),
                            tendon_length=np.where(slack, L, self.lts * (1 + eps * F / self.F0)),
                            normalized_fiber_length=np.where(slack, np.nan, lm / self.l0),
                            converged=converged, iterations=it)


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
