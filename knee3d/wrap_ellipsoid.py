"""Ellipsoid wrapping: the shortest "equal-chord" path over an ellipsoid (the geodesic's inscribed
polygon of N+1 vertices; see :mod:`knee3d.paths`), its length and exact gradient and Hessian: the
vertex model and its structured Hessian, Newton from the warm start (batched), the damped-Newton
fallback and the cold (great-circle) restarts.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .banded import (_band_back_cols, _band_cholesky, _band_forward_cols, _hessian_factor, _hessian_solve,
                     _sherman_morrison_cols, _structured_extreme_eigenvalues)
from .errors import WrapError
from .kinematics import lu_solve_kernel
from .path_segments import WRAP_ELLIPSOID, WRAP_ELLIPSOID_RESTART, _straight

# compiled kernels: cached on disk (first use in a fresh checkout compiles them once); IEEE division
# semantics (inf/nan, as numpy) instead of Python's ZeroDivisionError
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

_EPS = float(np.finfo(float).eps)
PENALTY = 1.0e4  # m; guard of the ellipsoid path's end segments (inactive at solutions)
SIDE_PENALTY = 1.0e10  # 1/m^2; an ellipsoid quadrant's guard: 1e-5 m on the wrong side adds 1e-5 m of length


_ELLIPSOID_SIDES = {"all": (-1, 1.0), "x": (0, 1.0), "+x": (0, 1.0), "-x": (0, -1.0), "y": (1, 1.0),
                    "+y": (1, 1.0), "-y": (1, -1.0), "z": (2, 1.0), "+z": (2, 1.0), "-z": (2, -1.0)}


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
def _chart_columns(D):
    """(column, value) of the non-zero of each row of the chart matrix D (a scaled permutation:
    y = D S(u, v)); y_i = D_ic S_c equals the row's full dot product (the other terms are zeros)."""
    c0 = 0 if D[0, 0] != 0.0 else (1 if D[0, 1] != 0.0 else 2)
    c1 = 0 if D[1, 0] != 0.0 else (1 if D[1, 1] != 0.0 else 2)
    c2 = 0 if D[2, 0] != 0.0 else (1 if D[2, 1] != 0.0 else 2)
    return (c0, D[0, c0]), (c1, D[1, c1]), (c2, D[2, c2])


@_jit
def _ell_lengths_into(y, p1, p2, N, e1, e2):
    """The path's lengths at the vertices y (N+1, 3): end segments l1 = |p1 - y_0|, l2 = |p2 - y_N|,
    the arc G = sqrt(N sum_k |y_k+1 - y_k|^2) (F = l1 + G + l2 before the penalties), and the unit end
    tangents e1 = (p1 - y_0)/l1, e2 = (p2 - y_N)/l2 (written). Returns (l1, l2, G)."""
    N1 = y.shape[0]
    d1 = (p1[0] - y[0, 0], p1[1] - y[0, 1], p1[2] - y[0, 2])
    d2 = (p2[0] - y[N1 - 1, 0], p2[1] - y[N1 - 1, 1], p2[2] - y[N1 - 1, 2])
    l1 = math.sqrt(d1[0] * d1[0] + d1[1] * d1[1] + d1[2] * d1[2])
    l2 = math.sqrt(d2[0] * d2[0] + d2[1] * d2[1] + d2[2] * d2[2])
    ss = 0.0
    for k in range(N1 - 1):
        for i in range(3):
            dyi = y[k + 1, i] - y[k, i]
            ss += dyi * dyi
    for i in range(3):
        e1[i] = d1[i] / l1
        e2[i] = d2[i] / l2
    return l1, l2, math.sqrt(N * ss)


@_jit
def _ell_model_into(th, p1, p2, D, W, N, y, Jy, Y2, FY, gS, g, e1, e2, pen_m, pen_dm):
    """One problem of :func:`_ellipsoid_model` (without the Hessian: :func:`_ell_hessian_into`),
    written into the given arrays: surface points y (N+1,3), chart derivatives Jy = (y_u, y_v)
    (N+1,3,2), Y2 = (y_uu, y_uv, y_vv) (N+1,3,3), F_y (N+1,3), gS = dS/dy, g = dF/dth (2(N+1)),
    unit end tangents e1, e2, and the end guards' max(0, -c) and dm (pen_m (2,), pen_dm (2,3)).
    Returns (F, l1, l2, G, gfloor)."""
    N1 = th.shape[0]
    cd = _chart_columns(D)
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
            c, d = cd[i]
            y[k, i] = d * S[c]
            Jy[k, i, 0] = d * Su[c]
            Jy[k, i, 1] = d * Sv[c]
            Y2[k, i, 0] = d * Suu[c]
            Y2[k, i, 1] = d * Suv[c]
            Y2[k, i, 2] = d * Svv[c]
            ymax = max(ymax, abs(y[k, i]))
    l1, l2, G = _ell_lengths_into(y, p1, p2, N, e1, e2)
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
    # quadrant (W[3] = +-(axis + 1), 0 for none): every vertex on the allowed side, c = s y_axis >= 0,
    # penalty SIDE_PENALTY max(0, -c)^3 (C2); where the allowed face's geodesic would slide over the
    # rim the path follows the rim instead of crossing to the other face
    code = W[3]
    if code != 0.0:
        ax = int(abs(code)) - 1
        sg = 1.0 if code > 0.0 else -1.0
        for k in range(N1):
            m = -sg * y[k, ax]
            if m > 0.0:
                F = F + SIDE_PENALTY * m ** 3.0
                FY[k, ax] += -3.0 * SIDE_PENALTY * m * m * sg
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
def _ell_hessian_into(N, G, l1, l2, W, y, Jy, Y2, FY, gS, e1, e2, pen_m, pen_dm, Hd, Ho, v):
    """The Hessian of :func:`_ell_model_into`'s F in its structured form: diagonal 2x2 blocks Hd
    (N+1,2,2), upper off-diagonal blocks Ho (N,2,2) (block (k, k+1)) and the rank-one part
    -cr v v^T; returns cr."""
    N1 = Jy.shape[0]
    a = N / G
    code = W[3]
    if code != 0.0:  # the quadrant penalty's second derivative 6 kappa m along the axis
        ax = int(abs(code)) - 1
        sg = 1.0 if code > 0.0 else -1.0
        for k in range(N1):
            m = -sg * y[k, ax]
            if m > 0.0:
                h = 6.0 * SIDE_PENALTY * m
                for r in range(2):
                    for c in range(2):
                        Hd[k, r, c] = h * Jy[k, ax, r] * Jy[k, ax, c]
            else:
                for r in range(2):
                    for c in range(2):
                        Hd[k, r, c] = 0.0
    else:
        for k in range(N1):
            for r in range(2):
                for c in range(2):
                    Hd[k, r, c] = 0.0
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
                Hd[k, i, j] += a * lapd * (Jy[k, 0, i] * Jy[k, 0, j] + Jy[k, 1, i] * Jy[k, 1, j]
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
def _ell_newton_one(th, p1, p2, D, W, N, max_iter, step_tol, g_accept, full_final, y, Jy, Y2, FY, gS, g, g_final,
                    e1, e2, pen_m, pen_dm, Hd, Ho, v, Lb, z2, step, VG):
    """Pure Newton on dF/dth = 0 for one problem (see :func:`_ellipsoid_newton`), th (N+1, 2)
    updated in place; y, Jy, e1, e2 receive the model at the final vertices (with ``full_final``
    all of it, g = dF/dth into ``g_final``; else only what the derivatives use:
    :func:`_ell_final_into`), Hd, Ho, v the structured Hessian of the last Newton iterate and Lb,
    z2 its factor (:func:`_hessian_factor`), which the derivatives use; step (n,), VG (n,2):
    scratch. Returns (ok, F, l1, l2, cr, den)."""
    N1 = th.shape[0]
    n = 2 * N1
    ok = True
    cr = 0.0
    den = 0.0
    F_prev = np.inf
    gmax = np.inf
    done = False
    for it in range(max_iter):
        F, l1, l2, G, gfloor = _ell_model_into(th, p1, p2, D, W, N, y, Jy, Y2, FY, gS, g, e1, e2, pen_m, pen_dm)
        cr = _ell_hessian_into(N, G, l1, l2, W, y, Jy, Y2, FY, gS, e1, e2, pen_m, pen_dm, Hd, Ho, v)
        if not (F <= F_prev + 1e-11 * abs(F)):  # (allowance: round-off, flat directions)
            ok = False
        F_prev = F
        gmax = 0.0
        for i in range(n):
            gmax = max(gmax, abs(g[i]))
        # _hessian_factor and _hessian_solve(g), with the two band solves (v, g) side by side
        t_ok = _band_cholesky(Hd, Ho, Lb)
        den = 0.0
        if t_ok:
            for i in range(n):
                VG[i, 0] = v[i]
                VG[i, 1] = g[i]
            _band_forward_cols(Lb, VG, 0, 2, 0)
            _band_back_cols(Lb, VG)
            s = 0.0
            for i in range(n):
                z2[i] = VG[i, 0]
                s += v[i] * z2[i]
            den = 1.0 - cr * s
        if not (t_ok and den > 0.0):
            ok = False
        if not ok:
            break
        s = 0.0
        for i in range(n):
            s += v[i] * VG[i, 1]
        f = cr * s / den
        smax = 0.0
        for i in range(n):
            step[i] = -(VG[i, 1] + f * z2[i])
            smax = max(smax, abs(step[i]))
        if not smax <= 0.3:
            ok = False
            break
        for k in range(N1):
            th[k, 0] += step[2 * k]
            th[k, 1] += step[2 * k + 1]
        if smax < step_tol or gmax < gfloor:
            done = True
            break
    ok = ok and (done or gmax < g_accept)
    # the model at the final vertices (its Hessian is not needed: the last iterate's is kept)
    if full_final:
        F, l1, l2, _, _ = _ell_model_into(th, p1, p2, D, W, N, y, Jy, Y2, FY, gS, g_final, e1, e2, pen_m, pen_dm)
    else:
        F, l1, l2 = _ell_final_into(th, p1, p2, D, W, N, y, Jy, e1, e2)
    return ok, F, l1, l2, cr, den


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
    VG = np.empty((n, 2))
    pen_m = np.zeros(2)
    pen_dm = np.zeros((2, 3))
    for q in range(K):
        ok[q], Fo[q], l1o[q], l2o[q], cro[q], _ = _ell_newton_one(
            th[q], P1[q], P2[q], D[q], W[q], N, max_iter, step_tol, g_accept, True, yo[q], Jyo[q], Y2, FY, gS, g,
            go[q], e1o[q], e2o[q], pen_m, pen_dm, Hdo[q], Hoo[q], vo[q], Lb, z2, step, VG)
    return th, ok, Fo, yo, Jyo, e1o, e2o, l1o, l2o, go, Hdo, Hoo, cro, vo


@_jit
def _ell_derivatives_into(e1, e2, l1, l2, Jy, Lb, cr, v, z2, den, grad, hess, S, X, F4, s6):
    """dL/dp (6,), d2L/dp2 (6,6) and dth/dp = -H^-1 F_th,p (n,6) of one problem from the factor
    (Lb, z2, den: :func:`_hessian_factor`) of its vertex Hessian H: envelope and implicit function
    theorems on L(p) = F(th*(p), p); only the end vertices couple to p, so F_th,p has four
    non-zero rows (F4 (4,6): th rows 0, 1, n-2, n-1). X (n,6), s6 (6,): scratch."""
    N1 = Jy.shape[0]
    n = 2 * N1
    for i in range(3):
        grad[i] = e1[i]
        grad[3 + i] = e2[i]
    for a in range(6):
        for b in range(6):
            hess[a, b] = 0.0
    for r in range(4):
        for a in range(6):
            F4[r, a] = 0.0
    for end in range(2):
        ll = l1 if end == 0 else l2
        j = 0 if end == 0 else N1 - 1
        for a in range(3):
            for b in range(3):
                ea, eb = (e1[a], e1[b]) if end == 0 else (e2[a], e2[b])
                hess[3 * end + a, 3 * end + b] = ((1.0 if a == b else 0.0) - ea * eb) / ll
        for a in range(3):  # F_th,p = -Jy^T P (P = (I - e e^T) / l, the end segment's projector)
            for c in range(2):
                F4[2 * end + c, 3 * end + a] = -(hess[3 * end + a, 3 * end] * Jy[j, 0, c]
                                                 + hess[3 * end + a, 3 * end + 1] * Jy[j, 1, c]
                                                 + hess[3 * end + a, 3 * end + 2] * Jy[j, 2, c])
    # X = H^-1 F_th,p (the 6 columns by _hessian_solve's arithmetic, side by side); the columns of
    # p2 are zero down to row n-2, where their forward substitution starts
    for i in range(n):
        for c in range(6):
            X[i, c] = 0.0
    for r in range(4):
        i = r if r < 2 else n - 4 + r
        for c in range(6):
            X[i, c] = F4[r, c]
    _band_forward_cols(Lb, X, 0, 3, 0)
    _band_forward_cols(Lb, X, 3, 6, n - 2)
    _band_back_cols(Lb, X)
    _sherman_morrison_cols(cr, v, z2, den, X, s6)
    for i in range(n):
        for c in range(6):
            S[i, c] = -X[i, c]
    for a in range(6):
        for b in range(6):
            s = 0.0
            for r in range(4):
                s += F4[r, a] * X[r if r < 2 else n - 4 + r, b]
            hess[a, b] -= s


@_jit
def _ell_derivatives(e1, e2, l1, l2, Jy, Hd, Ho, cr, v):
    """dL/dp (K,6), d2L/dp2 (K,6,6) and dth/dp = -H^-1 F_th,p (K,n,6) of a batch from the structured
    Hessians (:func:`_ell_derivatives_into`); ``factored`` False where H cannot be factored (the
    caller solves densely)."""
    K, N1 = Jy.shape[0], Jy.shape[1]
    n = 2 * N1
    grad = np.empty((K, 6))
    hess = np.zeros((K, 6, 6))
    S = np.empty((K, n, 6))
    Lb = np.empty((n, 4))
    z2 = np.empty(n)
    X = np.empty((n, 6))
    F4 = np.empty((4, 6))
    s6 = np.empty(6)
    factored = np.ones(K, np.bool_)
    for q in range(K):
        t_ok, den = _hessian_factor(Hd[q], Ho[q], cr[q], v[q], Lb, z2)
        if not t_ok or den == 0.0:
            factored[q] = False  # (a stalled point accepted as semi-definite): the caller solves densely
            continue
        _ell_derivatives_into(e1[q], e2[q], l1[q], l2[q], Jy[q], Lb, cr[q], v[q], z2, den, grad[q], hess[q], S[q],
                              X, F4, s6)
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


def _ellipsoid_model(th, p1, p2, D, W, N, need_hess=True, dense=True):
    """F(th) = |p1 - y_0| + sqrt(N sum |y_{k+1} - y_k|^2) + |y_N - p2| (+ end-segment guard) for a
    batch of K problems (th (K, N+1, 2); p1, p2 (K, 3); W (K, 4) = dims^-2 and the quadrant code
    (:func:`_side_code`); D (K, 3, 3)).

    Returns a dict: F (K,), g = dF/dth (K, 2(N+1)), and with ``need_hess`` the Hessian H (K, n, n)
    from its block-tridiagonal + rank-one structure:
    H = J^T [(N/G) (Lap x I3) - N^2/(4 G^3) gS gS^T + end blocks] J + (F_y . y_ab) curvature blocks,
    with J = blockdiag(dy_k/dth_k) and gS = dS/dy = 2 Lap y; the structured parts are kept too
    (Hd, Ho, cr, v: diagonal and upper off-diagonal 2x2 blocks, H = blocks - cr v v^T); ``dense``
    False: the structured parts only (no H).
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
            out["cr"][q] = _ell_hessian_into(N, G, l1, l2, W[q], out["y"][q], out["Jy"][q], Y2, FY, gS, out["e1"][q], out["e2"][q],
                                             pen_m, pen_dm, out["Hd"][q], out["Ho"][q], out["v"][q])
    out["pen"] = pen
    out["d1"] = p1 - out["y"][:, 0]
    out["d2"] = p2 - out["y"][:, -1]
    if need_hess and dense:
        out["H"] = np.array([_dense_hessian(out["Hd"][q], out["Ho"][q], out["cr"][q], out["v"][q])
                             for q in range(K)])
    return out


def _ellipsoid_cold_start(p1, p2, dims, N, other_side=False):
    """Great-circle wrap in the sphere image s = x / dims: chart pole axis k and th (N+1, 2). The arc
    runs the short way round the centre (``other_side``: the long way, over the opposite face; both
    are local geodesics when the chord passes near the centre, e.g. of a disc-like ellipsoid)."""
    P1, P2 = p1 / dims, p2 / dims
    n = np.cross(P1, P2)
    n /= np.linalg.norm(n)
    e1 = P1 / np.linalg.norm(P1)
    e2 = np.cross(n, e1)
    ang2 = np.arctan2(P2 @ e2, P2 @ e1)
    b1, b2 = np.arccos(1 / np.linalg.norm(P1)), np.arccos(1 / np.linalg.norm(P2))
    gam = np.linspace(-b1, ang2 - 2 * np.pi + b2, N + 1) if other_side else np.linspace(b1, ang2 - b2, N + 1)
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
# below 1e-12 m) and a Hessian positive semi-definite up to round-off (:func:`_psd_structured`) is
# accepted (:func:`_ell_stalled_ok`: by the restart, :func:`_ellipsoid_restart`, and by the warm
# path's last start, :func:`_ell_warm_batch`).
_G_ACCEPT_STALLED = 1e-6


_PSD_RTOL = 1e-10  # "semi-definite up to round-off": smallest eigenvalue > -_PSD_RTOL * largest |eigenvalue|


def _psd(H) -> bool:
    """Positive semi-definite up to round-off (singular at the straight/wrapped transition), from the
    dense eigenvalues: the reference of :func:`_psd_structured` (tests)."""
    w = np.linalg.eigvalsh(H)
    return bool(w[0] > -_PSD_RTOL * np.abs(w).max())


@_jit
def _psd_structured(Hd, Ho, cr, v, rtol):
    """:func:`_psd` of the structured Hessian H = T - cr v v^T (blocks Hd, Ho) in O(N), by the band
    Cholesky + Sherman-Morrison positive-definiteness test (:func:`_hessian_factor`): smallest
    eigenvalue > -rtol max |eigenvalue|. H positive definite: True. H + s I not positive definite
    with s = rtol B, B >= max |eigenvalue| (the row-sum bound of H): lam_min <= -s, False. Only in
    between (lam_min in (-s, 0], rare) are the extreme eigenvalues computed
    (:func:`_structured_extreme_eigenvalues`, O(N) bisection) for the exact rule."""
    N1 = Hd.shape[0]
    n = 2 * N1
    Lb, z2 = np.empty((n, 4)), np.empty(n)
    ok, den = _hessian_factor(Hd, Ho, cr, v, Lb, z2)
    if ok and den > 0.0:
        return True
    sv = 0.0
    for i in range(n):
        sv += abs(v[i])
    bound = 0.0  # max_i sum_j |H_ij| <= max_i (sum_j |T_ij| + cr |v_i| sum_j |v_j|)
    for k in range(N1):
        for a in range(2):
            r = abs(Hd[k, a, 0]) + abs(Hd[k, a, 1]) + abs(cr) * abs(v[2 * k + a]) * sv
            if k < N1 - 1:
                r += abs(Ho[k, a, 0]) + abs(Ho[k, a, 1])
            if k > 0:
                r += abs(Ho[k - 1, 0, a]) + abs(Ho[k - 1, 1, a])
            bound = max(bound, r)
    shift = rtol * bound
    Hs = Hd.copy()
    for k in range(N1):
        Hs[k, 0, 0] += shift
        Hs[k, 1, 1] += shift
    ok, den = _hessian_factor(Hs, Ho, cr, v, Lb, z2)
    if not (ok and den > 0.0):
        return False
    lo, hi = _structured_extreme_eigenvalues(Hd, Ho, cr, v, True)
    return lo > -rtol * max(abs(lo), abs(hi))


@_jit
def _ell_stalled_ok(g, Hd, Ho, cr, v):
    """The stalled-point rule of the ellipsoid wraps (one rule, applied by the restart,
    :func:`_ellipsoid_restart`, and by the warm path's last start, :func:`_ell_warm_batch`, to the
    same candidate points): a point where Newton did not converge is accepted if max |dF/dth| <
    ``_G_ACCEPT_STALLED`` and its vertex Hessian (g and H of that point, or H of Newton's last
    iterate) is positive semi-definite up to round-off (:func:`_psd_structured`, ``_PSD_RTOL``)."""
    gmax = 0.0
    for i in range(g.shape[0]):
        gmax = max(gmax, abs(g[i]))
    return gmax < _G_ACCEPT_STALLED and _psd_structured(Hd, Ho, cr, v, _PSD_RTOL)


def _stalled(m) -> bool:
    """:func:`_ell_stalled_ok` on a model dict of one problem (the same expression, in Python so
    that the restart's positive semi-definiteness test can be swapped for the dense reference in
    tests: ``tests/test_wrap_restart.py``)."""
    return bool(np.max(np.abs(m["g"])) < _G_ACCEPT_STALLED
                and _psd_structured(m["Hd"][0], m["Ho"][0], m["cr"][0], m["v"][0], _PSD_RTOL))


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
    body). Returns the last iterate (finished by :func:`_ellipsoid_newton`). The whole loop is one
    compiled call (:func:`_ell_damped_kernel`)."""
    x = np.ascontiguousarray(th, dtype=float).reshape(-1, 2).copy()
    p1, p2, D, W = (np.ascontiguousarray(a[0], dtype=float) for a in (p1, p2, D, W))
    return _ell_damped_kernel(x, p1, p2, D, W, int(N), int(max_iter), float(tol)).reshape(th.shape)


@_jit
def _ell_damped_kernel(x, p1, p2, D, W, N, max_iter, tol):
    """The loop of :func:`_ellipsoid_damped` on x (N+1, 2) (updated; returned): mu starts at
    max(0, -1.1 lam_min) + 1e-6 lam_max of H; per iteration, stop if max |g| < tol; the trial step
    -(H + mu I)^-1 g (at most 0.2 rad per coordinate, :func:`_ell_damped_trial`); stop if its
    predicted decrease is below 1e-13 F with lam_min > 0 (round-off: pure Newton finishes); accept
    it if (F_new - F) / pred > 0.1 (then mu *= 0.2 if the ratio > 0.5, and mu >= -1.1 lam_min,
    lam_min computed only where the band Cholesky + Sherman-Morrison test says H is not positive
    definite and H + (mu / 1.1) I is not either: otherwise mu stays as it is), else stop if the step is below 1e-15, or mu = max(10 mu, 1e-8 max |H_ii|). The
    extreme eigenvalues come from the O(N) structured bisection
    :func:`_structured_extreme_eigenvalues` (the same bisection as the dense
    :func:`_extreme_eigenvalues`, without its O(N^3) tridiagonal reduction); the Hessian stays in
    its structured form (no dense matrix)."""
    N1 = x.shape[0]
    n = 2 * N1
    g = np.empty(n)
    Hd, Ho, v = np.empty((N1, 2, 2)), np.empty((N1 - 1, 2, 2)), np.empty(n)
    Lb, z2 = np.empty((n, 4)), np.empty(n)
    Hs = np.empty((N1, 2, 2))
    x_new = np.empty((N1, 2))
    F, cr = _ell_damped_point(x, p1, p2, D, W, N, g, Hd, Ho, v)
    lam0, lam_max = _structured_extreme_eigenvalues(Hd, Ho, cr, v, True)
    mu = max(0.0, -1.1 * lam0) + 1e-6 * lam_max
    for _ in range(max_iter):
        gmax = 0.0
        for i in range(n):
            gmax = max(gmax, abs(g[i]))
        if gmax < tol:
            break
        smax, pred, F_new = _ell_damped_trial(x, p1, p2, D, W, N, g, Hd, Ho, cr, v, mu, x_new)
        if -pred < 1e-13 * F and lam0 > 0.0:
            break  # close to the minimum the ratio test is round-off: finish with pure Newton
        ratio = (F_new - F) / pred if pred < 0 else -1.0
        if ratio > 0.1:
            x, x_new = x_new, x
            F, cr = _ell_damped_point(x, p1, p2, D, W, N, g, Hd, Ho, v)
            if ratio > 0.5:
                mu = mu * 0.2
            # the smallest eigenvalue matters only when H is not positive definite (else mu stays)
            t_ok, den = _hessian_factor(Hd, Ho, cr, v, Lb, z2)
            if t_ok and den > 0.0:
                lam0 = 1.0
            else:
                # if H + (mu / 1.1) I is positive definite, lam_min > -mu / 1.1 and mu stays: the
                # eigenvalue is not needed (lam0 = 0 then: <= 0 for the stop test, -1.1 lam0 <= mu)
                sh = mu / 1.1
                for k in range(N1):
                    for a in range(2):
                        for b in range(2):
                            Hs[k, a, b] = Hd[k, a, b] + (sh if a == b else 0.0)
                t_ok, den = _hessian_factor(Hs, Ho, cr, v, Lb, z2)
                if sh > 0.0 and t_ok and den > 0.0:
                    lam0 = 0.0
                else:
                    lam0 = _structured_extreme_eigenvalues(Hd, Ho, cr, v, False)[0]
            mu = max(mu, max(-1.1 * lam0, 0.0))
        else:
            if smax < 1e-15:
                break
            dmax = 0.0
            for i in range(n):  # max |H_ii|, H_ii = T_ii - cr v_i^2
                dmax = max(dmax, abs(Hd[i // 2, i % 2, i % 2] - cr * v[i] * v[i]))
            mu = max(10.0 * mu, 1e-8 * dmax)
    return x.copy()


@_jit
def _ell_damped_point(x, p1, p2, D, W, N, g, Hd, Ho, v):
    """F, g and the structured Hessian at x (returns F, cr)."""
    N1 = x.shape[0]
    y, Jy, Y2 = np.empty((N1, 3)), np.empty((N1, 3, 2)), np.empty((N1, 3, 3))
    FY, gS, e1, e2 = np.empty((N1, 3)), np.empty((N1, 3)), np.empty(3), np.empty(3)
    pen_m, pen_dm = np.zeros(2), np.zeros((2, 3))
    F, l1, l2, G, _ = _ell_model_into(x, p1, p2, D, W, N, y, Jy, Y2, FY, gS, g, e1, e2, pen_m, pen_dm)
    cr = _ell_hessian_into(N, G, l1, l2, W, y, Jy, Y2, FY, gS, e1, e2, pen_m, pen_dm, Hd, Ho, v)
    return F, cr


@_jit
def _ell_damped_trial(x, p1, p2, D, W, N, g, Hd, Ho, cr, v, mu, x_new):
    """The damped step of :func:`_ellipsoid_damped` (solved on the band factor of T + mu I with
    Sherman-Morrison; dense LU if that factor does not exist), its predicted change
    g.s + s.H.s/2 (s.H.s = s.T.s - cr (v.s)^2 on the blocks, O(N)) and the trial F."""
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
        A = np.empty((n, n))
        _ell_dense_into(Hd, Ho, cr, v, A)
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
    vs = 0.0
    for i in range(n):
        gs += g[i] * step[i]
        vs += v[i] * step[i]
    sTs = 0.0
    for k in range(N1):
        s0, s1 = step[2 * k], step[2 * k + 1]
        sTs += s0 * (Hd[k, 0, 0] * s0 + Hd[k, 0, 1] * s1) + s1 * (Hd[k, 1, 0] * s0 + Hd[k, 1, 1] * s1)
        if k < N1 - 1:
            t0, t1 = step[2 * k + 2], step[2 * k + 3]
            sTs += 2.0 * (s0 * (Ho[k, 0, 0] * t0 + Ho[k, 0, 1] * t1) + s1 * (Ho[k, 1, 0] * t0 + Ho[k, 1, 1] * t1))
    pred = gs + 0.5 * (sTs - cr * vs * vs)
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
def _ell_final_into(th, p1, p2, D, W, N, y, Jy, e1, e2):
    """The part of :func:`_ell_model_into` at the final vertices that the results use (same
    arithmetic): F, the vertices y, the end tangents e1, e2 and the end vertices' chart derivatives
    Jy[0], Jy[N]. Returns (F, l1, l2)."""
    N1 = th.shape[0]
    cd = _chart_columns(D)
    for k in range(N1):
        u, w = th[k, 0], th[k, 1]
        cu, su, cv, sv = math.cos(u), math.sin(u), math.cos(w), math.sin(w)
        S = (cu * cv, su * cv, sv)
        for i in range(3):
            y[k, i] = cd[i][1] * S[cd[i][0]]
        if k == 0 or k == N1 - 1:
            Su = (-su * cv, cu * cv, 0.0)
            Sv = (-cu * sv, -su * sv, cv)
            for i in range(3):
                c, d = cd[i]
                Jy[k, i, 0] = d * Su[c]
                Jy[k, i, 1] = d * Sv[c]
    l1, l2, G = _ell_lengths_into(y, p1, p2, N, e1, e2)
    F = l1 + G + l2
    for end in range(2):  # the guards (see _ell_model_into)
        j = 0 if end == 0 else N1 - 1
        p = p1 if end == 0 else p2
        c = 0.0
        for i in range(3):
            c += (p[i] - y[j, i]) * (W[i] * y[j, i])
        mneg = max(-c, 0.0)
        if mneg > 0.0:
            F = F + PENALTY * mneg ** 3.0
    code = W[3]
    if code != 0.0:
        ax = int(abs(code)) - 1
        sg = 1.0 if code > 0.0 else -1.0
        for k in range(N1):
            m = -sg * y[k, ax]
            if m > 0.0:
                F = F + SIDE_PENALTY * m ** 3.0
    return F, l1, l2


@_jit
def _pairwise_block(y, k0, m, ax):
    """numpy's pairwise summation of y[k0:k0+m, ax] for m <= 128: 8 partial sums, then the rest."""
    if m < 8:
        res = 0.0
        for i in range(m):
            res += y[k0 + i, ax]
        return res
    r = np.empty(8)
    for c in range(8):
        r[c] = y[k0 + c, ax]
    i = 8
    while i < m - (m % 8):
        for c in range(8):
            r[c] += y[k0 + i + c, ax]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < m:
        res += y[k0 + i, ax]
        i += 1
    return res


@_jit
def _pairwise_sum(y, k0, m, ax):
    """sum of y[k0:k0+m, ax] in numpy's pairwise order (np.add.reduce: blocks of at most 128, split
    in halves of multiples of 8 above), so that a sign test on it agrees with numpy's bit for bit.
    (The halving recursion is run on an explicit stack: numba's cache does not keep recursive
    functions reliably.)"""
    if m <= 128:
        return _pairwise_block(y, k0, m, ax)
    start = np.empty(64, np.int64)
    length = np.empty(64, np.int64)
    stage = np.empty(64, np.int64)
    vals = np.empty(64)
    sp, nv = 1, 0
    start[0], length[0], stage[0] = k0, m, 0
    while sp > 0:
        s, n, st = start[sp - 1], length[sp - 1], stage[sp - 1]
        if n <= 128:
            sp -= 1
            vals[nv] = _pairwise_block(y, s, n, ax)
            nv += 1
            continue
        h = n // 2
        h -= h % 8
        if st < 2:  # push the left half, then the right half
            stage[sp - 1] = st + 1
            start[sp], length[sp], stage[sp] = (s, h, 0) if st == 0 else (s + h, n - h, 0)
            sp += 1
        else:  # both halves summed: left + right
            sp -= 1
            nv -= 1
            vals[nv - 1] = vals[nv - 1] + vals[nv]
    return vals[0]


@_jit
def _side_ok(y, code):
    """:func:`_on_side` for the kernels (``code``: :func:`_side_code`): the interior vertices' mean
    coordinate along the quadrant's axis has the quadrant's sign."""
    if code == 0.0:
        return True
    ax = int(abs(code)) - 1
    sg = 1.0 if code > 0.0 else -1.0
    m = y.shape[0] - 2
    return sg * (_pairwise_sum(y, 1, m, ax) / m) > 0.0


@_jit
def _ell_warm_batch(u, dims, code, N, wth, wp, wS, wk, state, lw, gw, hw, vertices, th_new, S_new):
    """The warm-started ellipsoid problems of a batch (those with ``state`` WRAP_ELLIPSOID), one
    after the other with shared scratch: first-order predictor th = th_prev + S (p - p_prev) (unless
    a vertex coordinate would move 0.3 rad or more), Newton (:func:`_ell_newton_one`: 12 iterations,
    step 2e-8, |g| 1e-8), and the quadrant check; if Newton fails or the path lands on the wrong
    side, the same again from the unpredicted previous solution th_prev (when the predictor moved
    it); if that fails too and the wrap has a quadrant, the restart's first start with the
    restart's acceptance rule: the damped solver (:func:`_ell_damped_kernel`) from th_prev,
    finished by Newton (30 iterations); on the quadrant's side, accepted if Newton converged, or,
    at the previous solution's end points, if Newton's point, else the damped solver's, is a
    stalled point (:func:`_ell_stalled_ok`: near the straight/wrapped transition H is singular to
    round-off and Newton cannot go on) and is the previous solution itself (then it is what the
    restart would return). So a stalled solution the restart accepted is accepted again from its
    own warm start at the same pose, instead of the restart running at every evaluation there (at
    other end points stalled points are not unique and the restart's shortest over all its starts
    decides). The derivatives come from the last
    Newton factor (a stalled point: from its own band factor, else a dense solve,
    :func:`_ell_dense_derivatives_into`, as in :func:`_ellipsoid_fallback`).

    u (nw,2,3): end points in the wrap frames; dims (nw,3); code (nw,): :func:`_side_code`; the warm
    starts wth (nw,N+1,2), wp (nw,6), wS (nw,n,6), wk (nw,) (chart axis; -1: none) are read only.
    A solved problem gets lw, gw, hw, vertices and its new warm start th_new, S_new (committed by
    :func:`_ell_commit`); one without a warm start, or whose Newton fails (or lands on the wrong
    side of its quadrant) from both starts is marked WRAP_ELLIPSOID_RESTART (for
    :func:`_ellipsoid_restart`).
    Returns the number of those."""
    N1 = N + 1
    n = 2 * N1
    Jy = np.empty((N1, 3, 2))
    Y2 = np.empty((N1, 3, 3))
    FY = np.empty((N1, 3))
    gS = np.empty((N1, 3))
    g = np.empty(n)
    gf = np.empty(n)
    e1 = np.empty(3)
    e2 = np.empty(3)
    pen_m = np.zeros(2)
    pen_dm = np.zeros((2, 3))
    Hd = np.empty((N1, 2, 2))
    Ho = np.empty((N1 - 1, 2, 2))
    v = np.empty(n)
    Lb = np.empty((n, 4))
    z2 = np.empty(n)
    step = np.empty(n)
    VG = np.empty((n, 2))
    pred = np.empty(n)
    D = np.zeros((3, 3))
    W = np.empty(4)
    pcat = np.empty(6)
    X = np.empty((n, 6))
    F4 = np.empty((4, 6))
    s6 = np.empty(6)
    xd = np.empty((N1, 2))
    nfail = 0
    for j in range(state.shape[0]):
        if state[j] != WRAP_ELLIPSOID:
            continue
        k = wk[j]
        if k < 0:
            state[j] = WRAP_ELLIPSOID_RESTART
            nfail += 1
            continue
        for i in range(3):
            pcat[i] = u[j, 0, i]
            pcat[3 + i] = u[j, 1, i]
        big = 0.0
        for i in range(n):
            s = 0.0
            for c in range(6):
                s += wS[j, i, c] * (pcat[c] - wp[j, c])
            pred[i] = s
            big = max(big, abs(s))
        th = th_new[j]
        for r in range(3):
            for c in range(3):
                D[r, c] = 0.0
        for col in range(3):
            ax = (k + 1 + col) % 3  # chart columns: (k+1)%3, (k+2)%3, k
            D[ax, col] = dims[j, ax]  # y = D S(u, v)
        for i in range(3):
            W[i] = 1.0 / dims[j, i] ** 2
        W[3] = code[j]
        y = vertices[j]
        predicted = 0.0 < big < 0.3
        solved = False
        for attempt in range(2 if predicted else 1):  # the predicted start, then the previous solution
            use = predicted and attempt == 0
            for i in range(N1):
                for c in range(2):
                    th[i, c] = wth[j, i, c] + (pred[2 * i + c] if use else 0.0)
            ok, F, l1, l2, cr, den = _ell_newton_one(th, u[j, 0], u[j, 1], D, W, N, 12, 2e-8, 1e-8, False,
                                                     y, Jy, Y2, FY, gS, g, g, e1, e2, pen_m, pen_dm, Hd, Ho,
                                                     v, Lb, z2, step, VG)
            # ok: every Newton factor existed with den > 0, so the last one serves the derivatives. A
            # point stalled at round-off (H singular to round-off) goes to the restart: its exact
            # derivatives are ill-conditioned there, and the restart re-solves from every start
            if ok and _side_ok(y, code[j]):
                solved = True
                break
        dense = False
        if not solved and code[j] != 0.0:
            # the restart's first start, with the restart's acceptance rule: the damped solver from
            # the previous solution finished by Newton (30 iterations, the model at its final
            # vertices as the restart has it); on the quadrant's side, accepted if Newton converged,
            # else if Newton's point, else the damped solver's, is a stalled point
            # (_ell_stalled_ok). So a point the restart accepted (e.g. stalled at round-off near the
            # straight/wrapped transition, where H is singular to round-off and Newton cannot take a
            # step) is accepted from its own warm start at the next evaluation instead of being
            # restarted at every one. Else the restart tries every start. Only with a quadrant: an
            # unconstrained disc-like ellipsoid has a local geodesic over each face, and which one the
            # damped solver slides to would depend on the history (the restart returns the shortest
            # over all its starts)
            for i in range(N1):
                for c in range(2):
                    xd[i, c] = wth[j, i, c]
            xr = _ell_damped_kernel(xd, u[j, 0], u[j, 1], D, W, N, 100, 1e-13)
            for i in range(N1):
                for c in range(2):
                    th[i, c] = xr[i, c]
            ok, F, l1, l2, cr, den = _ell_newton_one(th, u[j, 0], u[j, 1], D, W, N, 30, 2e-8, 1e-8, True,
                                                     y, Jy, Y2, FY, gS, g, gf, e1, e2, pen_m, pen_dm, Hd, Ho,
                                                     v, Lb, z2, step, VG)
            # a stalled point is accepted here only at the end points of the previous solution and
            # if it is that solution (neither the damped solver nor Newton moved it): then it is
            # the restart's answer (the restart's cold candidates depend on the end points only, and
            # its warm candidate is this point), so the result is the restart's bit for bit. At
            # other end points stalled points are not unique (a flat valley: e.g. 2e-4 rad apart,
            # 1e-14 m longer, moment arms 4e-9 m apart) and only the restart's shortest over all
            # its starts decides; the restart runs
            same = True
            for c in range(6):
                same = same and pcat[c] == wp[j, c]
            if _side_ok(y, code[j]):
                solved = ok
                if not ok and same:
                    solved = _ell_stalled_ok(gf, Hd, Ho, cr, v)  # Newton's point (its last iterate's H)
                    if not solved:  # the damped solver's point: its model and H
                        F, l1, l2, G, _ = _ell_model_into(xr, u[j, 0], u[j, 1], D, W, N, y, Jy, Y2, FY, gS, gf, e1,
                                                          e2, pen_m, pen_dm)
                        cr = _ell_hessian_into(N, G, l1, l2, W, y, Jy, Y2, FY, gS, e1, e2, pen_m, pen_dm, Hd, Ho, v)
                        solved = _ell_stalled_ok(gf, Hd, Ho, cr, v)
                        if solved:
                            for i in range(N1):
                                for c in range(2):
                                    th[i, c] = xr[i, c]
                    for i in range(N1):
                        for c in range(2):
                            solved = solved and th[i, c] == wth[j, i, c]
                    if solved:  # derivatives as the restart's (_ellipsoid_fallback): band factor, else dense
                        t_ok, den = _hessian_factor(Hd, Ho, cr, v, Lb, z2)
                        dense = not t_ok or den == 0.0
        if solved:
            lw[j] = F
            if dense:
                _ell_dense_derivatives_into(Hd, Ho, cr, v, e1, e2, l1, l2, Jy, gw[j], hw[j], S_new[j])
            else:
                _ell_derivatives_into(e1, e2, l1, l2, Jy, Lb, cr, v, z2, den, gw[j], hw[j], S_new[j], X, F4, s6)
        else:
            state[j] = WRAP_ELLIPSOID_RESTART
            nfail += 1
    return nfail


def _side_code(side) -> float:
    """The quadrant as the kernels read it (W[3]): +-(axis + 1), 0 for none."""
    axis, sign = side
    return 0.0 if axis < 0 else float(sign * (axis + 1))


def _on_side(y, side) -> bool:
    """Do the path's interior vertices (local frame) pass on the quadrant's side? ``side`` = (axis
    0/1/2 or -1 for none, sign)."""
    axis, sign = side
    return axis < 0 or bool(sign * np.mean(y[1:-1, axis]) > 0.0)


def _ellipsoid_solve(P1, P2, dims, N, warms, sides=None):
    """Equal-chord wrap paths of K wrapped segments (P1, P2 (K, 3) in the ellipsoid frames, dims
    (K, 3)). ``warms``: per problem a dict (scratch; updated) holding the previous solution: chart
    axis k, vertices th, end points p and sensitivity dth/dp (for a first-order predictor).
    ``sides``: per problem (axis, sign) of a quadrant constraint (OpenSim's ``quadrant`` of a
    WrapEllipsoid, e.g. "-z": the path passes on the local -z side), or (-1, 1) for none.
    Returns (L (K,), grad (K, 6), hess (K, 6, 6), vertices (K, N+1, 3)).

    Path (per problem): Newton from the predicted warm start, else from the unpredicted previous
    solution, else (a wrap with a quadrant) the damped solver from it finished by Newton
    (compiled, batched: :func:`_ell_warm_batch`); a problem that fails, or lands on the wrong
    side, restarts with the damped solver from its previous solution (without the predictor),
    then from the cold (great-circle) starts round either side, and keeps the shortest; then WrapError (:func:`_ellipsoid_fallback`). Without
    a warm start: damped solver from the cold start, then Newton. A path is accepted only on its
    quadrant's side, so that a wrap cannot keep a face that is not the allowed one (the warm start
    would otherwise decide which of two local geodesics is reported). (:class:`PathSet` runs the
    same steps on its own arrays.)
    """
    K = len(P1)
    N1 = N + 1
    u = np.ascontiguousarray(np.stack([np.asarray(P1, float), np.asarray(P2, float)], 1))
    dims = np.ascontiguousarray(dims, dtype=float)
    sides = [(-1, 1.0)] * K if sides is None else list(sides)
    code = np.array([_side_code(s) for s in sides], float)
    wth, wp, wS = np.zeros((K, N1, 2)), np.zeros((K, 6)), np.zeros((K, 2 * N1, 6))
    wk = np.full(K, -1, np.int64)
    for i, w in enumerate(warms):
        if w.get("th") is not None and w["th"].shape == (N1, 2):
            wth[i], wp[i], wS[i], wk[i] = w["th"], w["p"], w["S"], int(w["k"])
    state = np.full(K, WRAP_ELLIPSOID, np.int64)
    L, grad, hess, y = np.empty(K), np.empty((K, 6)), np.empty((K, 6, 6)), np.empty((K, N1, 3))
    th_new, S_new = np.empty((K, N1, 2)), np.empty((K, 2 * N1, 6))
    _ell_warm_batch(u, dims, code, int(N), wth, wp, wS, wk, state, L, grad, hess, y, th_new, S_new)
    for i, w in enumerate(warms):
        pcat = np.concatenate([u[i, 0], u[i, 1]])
        if state[i] == WRAP_ELLIPSOID:
            w.update(th=th_new[i], p=pcat, S=S_new[i])
            continue
        k, th, L[i], grad[i], hess[i], y[i], S = _ellipsoid_fallback(u[i, 0], u[i, 1], dims[i], N,
                                                                     wth[i] if wk[i] >= 0 else None,
                                                                     max(int(wk[i]), 0), sides[i])
        w.update(k=int(k), th=th, p=pcat, S=S)
    return L, grad, hess, y


def _ellipsoid_restart(p1, p2, dims, N, raw, k_raw, side=(-1, 1.0)):
    """One problem without a usable warm start: from ``raw`` (the previous vertices, chart axis
    ``k_raw``; None: none) and from the cold (great-circle) start the short way round; with a
    quadrant ``side``, also from the cold start round the other way (a disc-like ellipsoid has a local
    geodesic over each face). Each start: the damped solver, then Newton (30 iterations). A start's
    point is accepted on the allowed side if Newton converged, else if Newton's point, else the
    damped solver's, is a stalled point (:func:`_ell_stalled_ok`: the rule the warm path applies to
    this same first start, :func:`_ell_warm_batch`, so that a stalled point returned here is
    accepted from it at the next evaluation at the same end points). Of the accepted points the
    shortest is returned, so the answer does
    not depend on which start was tried first. Returns (k, th, model at th incl. the structured
    Hessian). Raises WrapError."""
    P1, P2, dims1 = p1[None], p2[None], dims[None]
    W = np.concatenate([1.0 / dims1 ** 2, [[_side_code(side)]]], axis=1)  # (1, 4): dims^-2, quadrant code
    starts = ([("warm", raw)] if raw is not None else []) + [("cold", False)]
    if side[0] >= 0:
        starts.append(("cold", True))
    found = []  # (F, k, th, model)
    mi = None
    wrong_side = False
    for kind, start in starts:
        k = k_raw
        if kind == "cold":
            k, start = _ellipsoid_cold_start(p1, p2, dims, N, other_side=start)
        D = _chart_matrix(k, dims)[None]
        t = _ellipsoid_damped(start, P1, P2, D, W, N)
        ti, mi, oki = _ellipsoid_newton(t[None], P1, P2, D, W, N, max_iter=30)
        if not _on_side(mi["y"][0], side):
            wrong_side = True
            continue
        if oki[0] or _stalled(mi):
            # converged, or Newton stalled at round-off near the transition (_ell_stalled_ok)
            found.append((float(mi["F"][0]), k, ti[0], mi))
            continue
        # nearly singular H (near the straight/wrapped transition): the damped solver's point, on
        # the same rule
        md = _ellipsoid_model(t[None], P1, P2, D, W, N, dense=False)
        if _stalled(md):
            found.append((float(md["F"][0]), k, t, md))
    if found:
        _, k, th, m = min(found, key=lambda c: c[0])
        return k, th, m
    if wrong_side:
        raise WrapError(f"ellipsoid wrap: no path on the quadrant's side (axis {side[0]}, sign {side[1]:+g})")
    raise WrapError(f"ellipsoid wrap did not converge (|grad| = {np.max(np.abs(mi['g'])):.3g})")


def _ellipsoid_fallback(p1, p2, dims, N, raw, k_raw, side):
    """A problem the warm Newton did not solve: :func:`_ellipsoid_restart`, then the derivatives
    (dense if the structured Hessian cannot be factored). Returns (k, th, L, grad, hess, vertices,
    dth/dp)."""
    k, th, m = _ellipsoid_restart(p1, p2, dims, N, raw, k_raw, side)
    g_, h_, S_, factored = _ell_derivatives(m["e1"], m["e2"], m["l1"], m["l2"], m["Jy"], m["Hd"], m["Ho"],
                                            m["cr"], m["v"])
    if not factored[0]:  # (a stalled point accepted as semi-definite): dense solve
        g_, h_, S_ = _dense_derivatives(m)
    return k, th, m["F"][0], g_[0], h_[0], m["y"][0], S_[0]


def _dense_derivatives(m):
    """dL/dp, d2L/dp2 and dth/dp of one problem by a dense solve (:func:`_ell_dense_derivatives_into`)."""
    N1 = m["Jy"].shape[1]
    grad, hess, S = np.empty((1, 6)), np.empty((1, 6, 6)), np.empty((1, 2 * N1, 6))
    _ell_dense_derivatives_into(m["Hd"][0], m["Ho"][0], m["cr"][0], m["v"][0], m["e1"][0], m["e2"][0], m["l1"][0],
                                m["l2"][0], m["Jy"][0], grad[0], hess[0], S[0])
    return grad, hess, S


@_jit
def _ell_dense_derivatives_into(Hd, Ho, cr, v, e1, e2, l1, l2, Jy, grad, hess, S):
    """dL/dp (6,), d2L/dp2 (6,6) and dth/dp (n,6) of one problem (see :func:`_ell_derivatives_into`)
    by a dense LU solve with the structured Hessian H (blocks Hd, Ho, rank one cr v v^T) made dense:
    for a point accepted as stalled (:func:`_ell_stalled_ok`) where the band factor of H does not
    exist. One routine for the restart and the warm path, so that both give the same bits."""
    N1 = Jy.shape[0]
    n = 2 * N1
    H = np.empty((n, n))
    _ell_dense_into(Hd, Ho, cr, v, H)
    for i in range(3):
        grad[i] = e1[i]
        grad[3 + i] = e2[i]
    P = np.empty((2, 3, 3))  # the end segments' projectors (I - e e^T) / l
    for i in range(3):
        for j in range(3):
            P[0, i, j] = ((1.0 if i == j else 0.0) - e1[i] * e1[j]) / l1
            P[1, i, j] = ((1.0 if i == j else 0.0) - e2[i] * e2[j]) / l2
    Fpth = np.zeros((n, 6))  # F_th,p^T: rows 0, 1 (vertex 0) and n-2, n-1 (vertex N) are non-zero
    for end in range(2):
        j = 0 if end == 0 else N1 - 1
        for c in range(2):
            for a in range(3):
                s = 0.0
                for b in range(3):
                    s += P[end, a, b] * Jy[j, b, c]
                Fpth[2 * j + c, 3 * end + a] = -s
    X = np.linalg.solve(H, Fpth)
    for a in range(6):
        for b in range(6):
            s = 0.0
            for i in range(n):
                s += Fpth[i, a] * X[i, b]
            hess[a, b] = -s
    for end in range(2):
        for a in range(3):
            for b in range(3):
                hess[3 * end + a, 3 * end + b] += P[end, a, b]
    for i in range(n):
        for c in range(6):
            S[i, c] = -X[i, c]


def ellipsoid_wrap(p1, p2, dims, n_chords: int = 32, _warm=None, quadrant: str = "all"):
    """Shortest equal-chord path from p1 to p2 (local frame) around an ellipsoid x^2/a^2+... = 1.

    Returns (l, grad (6,), hess (6,6), active, vertices (n+1,3) or None). See the module docstring
    for the length function and its exact derivatives. ``_warm``: optional dict, the previous
    solution (scratch, updated in place) used as the start. ``quadrant`` (e.g. "-z"): the side of
    the local axis the path must pass on (:func:`_ellipsoid_solve`).
    """
    dims = np.asarray(dims, float)
    p1, p2 = np.asarray(p1, float), np.asarray(p2, float)
    if not _segment_hits_ellipsoid(p1, p2, dims):
        return (*_straight(p1, p2), False, None)
    warm = {} if _warm is None else _warm
    L, g, h, y = _ellipsoid_solve(p1[None], p2[None], dims[None], int(n_chords), [warm], [_ELLIPSOID_SIDES[quadrant]])
    return L[0], g[0], h[0], True, y[0]
