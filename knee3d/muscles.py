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
    """Coordinates u = R0^T (R_W^T (x - t_W) - c0) of world points in a frame fixed to body W.

    du_k = R0^T R_W^T (dx_k - P_k), P_k = v_k + omega_k x x (velocity of W's point at x);
    d2u_kj = R0^T R_W^T (-omega_j x (dx_k - P_k) + d2x_kj - dv_k/dq_j - domega_k/dq_j x x
    - omega_k x dx_j).
    """
    if body is None:
        u = (x - c0) @ R0
        du = np.einsum("ab,mak->mbk", R0, dx)
        d2u = None if d2x is None else np.einsum("ab,makj->mbkj", R0, d2x)
        return u, du, d2u
    RW, tW, J = body.rotation, body.translation, body.jacobian
    M = RW @ R0
    u = (x - tW) @ RW @ R0 - c0 @ R0
    P = point_jacobians(x, J)
    a = dx - P
    du = np.einsum("ab,mak->mbk", M, a)
    if d2x is None:
        return u, du, None
    w = J[3:]
    dJ = body.jacobian_derivative
    inner = (-np.cross(w[None, :, None, :], a[:, :, :, None], axis=1) + d2x
             - dJ[:3][None] - np.cross(dJ[3:][None], x[:, :, None, None], axis=1)
             - np.cross(w[None, :, :, None], dx[:, :, None, :], axis=1))
    d2u = np.einsum("ab,makj->mbkj", M, inner)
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


def ellipsoid_wrap(p1, p2, dims, n_chords: int = 32, tol: float = 1e-13, max_iter: int = 100,
                   _debug_model: bool = False, _warm=None):
    """Shortest equal-chord path from p1 to p2 (local frame) around an ellipsoid x^2/a^2+... = 1.

    Returns (l, grad (6,), hess (6,6), active, vertices (n+1,3) or None). See the module docstring
    for the length function and its exact derivatives.
    """
    dims = np.asarray(dims, float)
    if not _segment_hits_ellipsoid(p1, p2, dims):
        return (*_straight(p1, p2), False, None)
    N = n_chords
    # initial guess: the great-circle wrap in the sphere image s = x / dims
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
    if _warm is not None and _warm[0] == k and len(_warm[1]) == 2 * (N + 1):
        u, v = _warm[1][0::2], _warm[1][1::2]  # previous solution, same chart
    else:
        Sp = s0[:, [(k + 1) % 3, (k + 2) % 3, k]]
        u = np.unwrap(np.arctan2(Sp[:, 1], Sp[:, 0]))
        v = np.arcsin(np.clip(Sp[:, 2], -1, 1))
    perm = [(k + 1) % 3, (k + 2) % 3, k]
    D = np.zeros((3, 3))
    for col, ax in enumerate(perm):
        D[ax, col] = dims[ax]  # y = D S(u, v)

    def chart(u, v):
        cu, su, cv, sv = np.cos(u), np.sin(u), np.cos(v), np.sin(v)
        S = np.stack([cu * cv, su * cv, sv], 1)
        Su = np.stack([-su * cv, cu * cv, 0 * u], 1)
        Sv = np.stack([-cu * sv, -su * sv, cv], 1)
        Suu = np.stack([-cu * cv, -su * cv, 0 * u], 1)
        Suv = np.stack([su * sv, -cu * sv, 0 * u], 1)
        Svv = np.stack([-cu * cv, -su * cv, -sv], 1)
        return [A @ D.T for A in (S, Su, Sv, Suu, Suv, Svv)]

    W = 1.0 / dims ** 2
    lap = np.zeros((N + 1, N + 1))
    for i in range(N):
        lap[i, i] += 1
        lap[i + 1, i + 1] += 1
        lap[i, i + 1] -= 1
        lap[i + 1, i] -= 1

    def model(u, v, need_hess=True):
        y, yu, yv, yuu, yuv, yvv = chart(u, v)
        d1, d2 = p1 - y[0], p2 - y[-1]
        l1, l2 = np.linalg.norm(d1), np.linalg.norm(d2)
        dy = np.diff(y, axis=0)
        S = np.sum(dy * dy)
        G = np.sqrt(N * S)
        F = l1 + G + l2
        gS = 2 * (lap @ y)  # dS/dy (N+1, 3)
        FY = N / (2 * G) * gS
        FY[0] -= d1 / l1
        FY[-1] -= d2 / l2
        # guard (zero at the wrapped solution): the end segments must not enter the body,
        # c = (p - y).W y >= 0 with W = diag(dims^-2); penalty kappa max(0, -c)^3 (C2)
        pen = []
        for j, p in ((0, p1), (N, p2)):
            c = (p - y[j]) @ (W * y[j])
            if c < 0.0:
                dm = -(W * p - 2 * W * y[j])
                F += PENALTY * (-c) ** 3
                FY[j] += 3 * PENALTY * c * c * dm
                pen.append((j, -c, dm))
        Jy = np.stack([yu, yv], 2)  # (N+1, 3, 2)
        g = np.einsum("ka,kab->kb", FY, Jy).ravel()
        if not need_hess:
            return F, g, None, None
        m = 3 * (N + 1)
        FYY = (N / G) * np.kron(lap, np.eye(3)) - (N * N / (4 * G ** 3)) * np.outer(gS.ravel(), gS.ravel())
        P1m = (np.eye(3) - np.outer(d1, d1) / l1 ** 2) / l1
        P2m = (np.eye(3) - np.outer(d2, d2) / l2 ** 2) / l2
        FYY[:3, :3] += P1m
        FYY[m - 3:, m - 3:] += P2m
        for j, mm, dm in pen:
            FYY[3 * j:3 * j + 3, 3 * j:3 * j + 3] += PENALTY * (6 * mm * np.outer(dm, dm) + 6 * mm * mm * np.diag(W))
        Jbig = np.zeros((m, 2 * (N + 1)))
        for i in range(N + 1):
            Jbig[3 * i:3 * i + 3, 2 * i:2 * i + 2] = Jy[i]
        Hth = Jbig.T @ FYY @ Jbig
        curv = np.stack([np.einsum("ka,ka->k", FY, yuu), np.einsum("ka,ka->k", FY, yuv),
                         np.einsum("ka,ka->k", FY, yvv)], 1)
        for i in range(N + 1):
            Hth[2 * i:2 * i + 2, 2 * i:2 * i + 2] += [[curv[i, 0], curv[i, 1]], [curv[i, 1], curv[i, 2]]]
        extra = (y, d1, d2, l1, l2, Jbig, P1m, P2m)
        return F, g, Hth, extra

    th = np.stack([u, v], 1).ravel()
    if _debug_model:
        return model, th
    # Levenberg-Marquardt-damped Newton (trust-region like): a step is taken only if it lowers F
    # as predicted by the quadratic model; this keeps the vertices in the basin of the wrapped
    # path (far from it, long chords could cut through the body).
    F, g, Hth, extra = model(th[0::2], th[1::2])
    lam = np.linalg.eigvalsh(Hth)
    mu = max(0.0, -1.1 * lam[0]) + 1e-6 * lam[-1]
    eye = np.eye(len(th))
    for it in range(max_iter):
        if np.max(np.abs(g)) < tol:
            break
        step = -np.linalg.solve(Hth + mu * eye, g)
        if np.max(np.abs(step)) > 0.2:  # at most 0.2 rad per vertex coordinate
            step *= 0.2 / np.max(np.abs(step))
        pred = g @ step + 0.5 * step @ Hth @ step
        if -pred < 1e-13 * F and lam[0] > 0.0:
            # close to the minimum the ratio test is round-off: finish with pure Newton steps
            for _ in range(8):
                step = -np.linalg.solve(Hth, g)
                th = th + step
                F, g, Hth, extra = model(th[0::2], th[1::2])
                if np.max(np.abs(step)) < 1e-13:
                    break
            break
        th_new = th + step
        F_new, _, _, _ = model(th_new[0::2], th_new[1::2], need_hess=False)
        ratio = (F_new - F) / pred if pred < 0 else -1.0
        if ratio > 0.1:
            th = th_new
            F, g, Hth, extra = model(th[0::2], th[1::2])
            mu = mu * 0.2 if ratio > 0.5 else mu
            lam = np.linalg.eigvalsh(Hth)
            mu = max(mu, -1.1 * lam[0], 0.0)
        else:
            if np.max(np.abs(step)) < 1e-15:
                break
            mu = max(10.0 * mu, 1e-8 * np.abs(np.diag(Hth)).max())
    if not np.max(np.abs(g)) < 1e-7 or np.linalg.eigvalsh(Hth)[0] <= 0.0:
        raise MuscleSolveError(f"ellipsoid wrap did not converge (|grad| = {np.max(np.abs(g)):.3g})")
    y, d1, d2, l1, l2, Jbig, P1m, P2m = extra
    e1v, e2v = d1 / l1, d2 / l2
    grad = np.concatenate([e1v, e2v])
    # L_pp = F_pp - F_p,th F_th,th^-1 F_th,p
    Fpp = np.zeros((6, 6))
    Fpp[:3, :3] = P1m
    Fpp[3:, 3:] = P2m
    Fpth = np.zeros((6, Jbig.shape[1]))
    Fpth[:3] = -P1m @ Jbig[:3]
    Fpth[3:] = -P2m @ Jbig[-3:]
    hess = Fpp - Fpth @ np.linalg.solve(Hth, Fpth.T)
    if _warm is not None:
        _warm[:] = [k, th.copy()]
    return F, grad, hess, True, y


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
    """Musculotendon paths of a :class:`MuscleSet`, built once, evaluated at any KinematicState."""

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
        self._wraps = []  # (muscle, ia, ib, kind, params, body, R0, c0, segment)
        for i, m in enumerate(muscle_set.muscles):
            wrapped = {w.segment: muscle_set.wrap_object(w.object) for w in m.wraps}
            idx = self._muscle_points[i]
            for s in range(len(idx) - 1):
                a, b = idx[s], idx[s + 1]
                if s in wrapped:
                    w = wrapped[s]
                    self._wraps.append((i, a, b, w, BODY_INDEX[w.body], rotation_xyz(w.xyz_body_rotation),
                                        np.array(w.translation, float), s))
                elif self._body[a] == self._body[b]:
                    # a segment fixed in one body: constant length
                    straight_a.append(a), straight_b.append(b), straight_m.append(i)
                else:
                    straight_a.append(a), straight_b.append(b), straight_m.append(i)
        self._sa = np.array(straight_a)
        self._sb = np.array(straight_b)
        self._sm = np.array(straight_m)
        self._n = len(muscle_set.muscles)
        self._warm = {}  # scratch: last ellipsoid-path vertices per wrapped segment (warm start)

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
        # wrapped segments
        active = np.zeros(n, bool)
        wrap_pts = {}
        for (i, a, b, w, wb, R0, c0, seg) in self._wraps:
            ab = np.array([a, b])
            u, du, d2u = _relative_coordinates(x[ab], dx[ab], None if d2x is None else d2x[ab],
                                               body_states[wb], R0, c0)
            if w.kind == "cylinder":
                l, g, h, act, pts = cylinder_wrap(u[0], u[1], w.radius, w.quadrant, w.length)
            else:
                warm = self._warm.setdefault((i, seg), [None, ()])
                try:
                    l, g, h, act, pts = ellipsoid_wrap(u[0], u[1], w.dimensions, self.ellipsoid_chords,
                                                       _warm=warm)
                except MuscleSolveError:  # retry from the cold start before giving up
                    warm[:] = [None, ()]
                    l, g, h, act, pts = ellipsoid_wrap(u[0], u[1], w.dimensions, self.ellipsoid_chords,
                                                       _warm=warm)
            U = du.reshape(6, NQ)
            L[i] += l
            dL[i] += g @ U
            if second_order:
                d2L[i] += U.T @ h @ U + np.einsum("a,akj->kj", g, d2u.reshape(6, NQ, NQ))
            if act:
                active[i] = True
                RW = np.eye(3) if wb == 0 else body_states[wb].rotation
                tW = np.zeros(3) if wb == 0 else body_states[wb].translation
                wrap_pts[(i, seg)] = (pts @ R0.T + c0) @ RW.T + tW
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


def passive_force_length(l_norm, shape, strain_at_one):
    """Thelen (2003) passive exponential f_PE = (exp(k (l-1)/eps0) - 1)/(exp(k) - 1), l > 1; derivative."""
    z = np.maximum(l_norm - 1.0, 0.0)
    ex = np.exp(shape * z / strain_at_one)
    den = np.expm1(shape)
    f = (ex - 1.0) / den
    df = np.where(l_norm > 1.0, shape / strain_at_one * ex / den, 0.0)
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
