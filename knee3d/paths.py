"""Geometric paths (muscles, ligaments): lengths and their exact first and second q-derivatives.

A path is a chain of points fixed to bodies (``BODY_INDEX``: the femur F, tibia T or patella P); a
segment may wrap over a cylinder or an ellipsoid fixed to a body. For every path the length L(q),
its gradient dL/dq (a moment arm about q_k is r_k = -dL/dq_k, "tendon excursion") and its Hessian
d2L/dq2 are computed analytically; nothing here uses finite differences. A force element on a path
with tension T(L) applies the generalized force -T dL/dq, with derivative -(dT/dL) dL dL^T - T d2L
(the path times a law, as in sympy.physics.biomechanics and biorbd). The kernels take the bodies
stacked (:class:`~knee3d.kinematics.BodyStack`: rotations, translations, Jacobians and their
derivatives, row b = body b, the fixed femur as identity and zeros, and the q columns that move
each body) and index them by each point's and wrap's body number: they name no body, and the
number of coordinates comes from the arrays' shapes.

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
  Solved per wrapped segment by Newton from the warm start plus a first-order predictor (then
  from the warm start alone), with a damped-Newton fallback (docs/muscles.md, section 2). The
  vertex Hessian is block tridiagonal (2x2 blocks) minus a rank-one term: it is factored in O(N)
  (band Cholesky + Sherman-Morrison), which is also the positive-definiteness test.

Speed: the per-point and per-segment algebra runs in numba kernels (``@_jit``, cached on disk
under ``__pycache__``: the first use in a fresh checkout compiles them, later processes load
them); the Python layer keeps the warm starts, the fallbacks and the error messages.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from .banded import (_band_back_cols, _band_cholesky, _band_forward_cols,  # noqa: F401  (re-exported)
                     _extreme_eigenvalues, _hessian_factor, _hessian_solve, _sherman_morrison_cols,
                     _structured_extreme_eigenvalues)
from .errors import Knee3dError
from .kinematics import BODIES, NQ, KinematicState
from .path_segments import (WRAP_CYLINDER, WRAP_ELLIPSOID, WRAP_ELLIPSOID_RESTART,  # noqa: F401  (re-exported)
                            WRAP_STRAIGHT, _straight, _straight_kernel)
from .wrap_cylinder import _QUADRANTS, _cylinder_kernel, cylinder_wrap  # noqa: F401  (re-exported)
from .wrap_ellipsoid import (PENALTY, SIDE_PENALTY, _ELLIPSOID_SIDES,  # noqa: F401  (re-exported)
                             _chart_matrix, _dense_hessian, _ell_derivatives, _ell_final_into, _ell_model_into,
                             _ell_warm_batch, _ellipsoid_cold_start, _ellipsoid_damped, _ellipsoid_fallback,
                             _ellipsoid_newton, _hits_ellipsoid, _on_side, _pairwise_sum, _segment_hits_ellipsoid,
                             _side_code, _side_ok, ellipsoid_wrap)

# compiled kernels: cached on disk (first use in a fresh checkout compiles them once); IEEE division
# semantics (inf/nan, as numpy) instead of Python's ZeroDivisionError
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

BODY_INDEX = {name: b for b, name in enumerate(BODIES)}  # a point's body: its row of the BodyStack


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
def _span(cols, b0, b1, b2):
    """The q columns [lo, hi) that bodies b0, b1 and b2 move with: the smallest range holding each
    body's ``cols[b]`` (empty for a fixed body); a segment's derivatives vanish outside it."""
    lo, hi = cols[b0, 0], cols[b0, 1]
    l1, h1 = cols[b1, 0], cols[b1, 1]
    if l1 < h1:
        if lo < hi:
            lo, hi = min(lo, l1), max(hi, h1)
        else:
            lo, hi = l1, h1
    l2, h2 = cols[b2, 0], cols[b2, 1]
    if l2 < h2:
        if lo < hi:
            lo, hi = min(lo, l2), max(hi, h2)
        else:
            lo, hi = l2, h2
    return lo, hi


@_jit
def _path_points_into(local, body, R, t, J, dJ, cols, second_order, x, dx, d2x):
    """World positions x (m,3), dx/dq (m,3,n) and d2x/dq2 (m,3,n,n) of body-fixed points.

    Point i is fixed to body b = body[i] of the stacked bodies (R (nb,3,3), t (nb,3), J (nb,6,n),
    dJ (nb,6,n,n): :class:`~knee3d.kinematics.BodyStack`): x = R_b p + t_b, dx_k = v_k + omega_k x x,
    d2x/dq_k dq_j = dv_k/dq_j + domega_k/dq_j x x + omega_k x dx/dq_j (dJ[b, :, k, j] = dJ_k/dq_j).
    Only the columns ``cols[b]`` of the body's chain are written (none for a fixed body): dx and
    d2x must hold zeros elsewhere (the PathSet's scratch is zeroed once, and the written pattern
    depends on the bodies only).
    """
    m = local.shape[0]
    for i in range(m):
        b = body[i]
        p = local[i]
        for a in range(3):
            x[i, a] = (p[0] * R[b, a, 0] + p[1] * R[b, a, 1] + p[2] * R[b, a, 2]) + t[b, a]
        c0, c1 = cols[b, 0], cols[b, 1]
        xi = (x[i, 0], x[i, 1], x[i, 2])
        for k in range(c0, c1):
            w = (J[b, 3, k], J[b, 4, k], J[b, 5, k])
            c = _cross3(w, xi)
            for a in range(3):
                dx[i, a, k] = J[b, a, k] + c[a]
        if second_order:
            for k in range(c0, c1):
                w = (J[b, 3, k], J[b, 4, k], J[b, 5, k])
                for j in range(c0, c1):
                    dw = (dJ[b, 3, k, j], dJ[b, 4, k, j], dJ[b, 5, k, j])
                    cw = _cross3(dw, xi)
                    cd = _cross3(w, (dx[i, 0, j], dx[i, 1, j], dx[i, 2, j]))
                    for a in range(3):
                        d2x[i, a, k, j] = (dJ[b, a, k, j] + cw[a]) + cd[a]


# columns of the PathSet's integer tables: straight segments (a, b, path) and wraps (end points,
# wrap body, path, kind 0 cylinder / 1 ellipsoid, cylinder quadrant axis); the q columns a segment
# depends on come from its bodies' columns in the BodyStack (_span)
_SG_A, _SG_B, _SG_PATH = range(3)
_WI_A, _WI_B, _WI_BODY, _WI_PATH, _WI_KIND, _WI_QAXIS = range(6)
# ... and of its float table of the wraps: cylinder radius, quadrant sign and length (<= 0:
# unbounded), ellipsoid dimensions (3) and quadrant code (_side_code)
_WF_RADIUS, _WF_QSIGN, _WF_LENGTH, _WF_DIMS, _WF_SIDE = 0, 1, 2, 3, 6


@_jit
def _straight_segments(x, dx, d2x, seg, body, cols, L, dL, d2L, second_order):
    """Add the straight segments a->b: l = |x_b - x_a|, dl = e . D (D = dx_b - dx_a),
    d2l = (D - e dl)^T D / l + e . (d2x_b - d2x_a), to the paths' L, dL, d2L; columns outside
    [lo, hi) (:func:`_span`: the chains the two points' bodies move with) are structurally zero
    and skipped."""
    n = dx.shape[2]
    D = np.empty((3, n))
    PD = np.empty((3, n))
    dls = np.empty(n)
    for s in range(seg.shape[0]):
        a, b, mu = seg[s, _SG_A], seg[s, _SG_B], seg[s, _SG_PATH]
        c0, c1 = _span(cols, body[a], body[b], body[b])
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
def _wrap_coordinates_into(x, dx, d2x, wint, R0, c0, body, R, t, J, dJ, cols, second_order, u, U, d2U):
    """Coordinates u = R0^T (R_W^T (x - t_W) - c0) of the wrap segments' end points in their wrap
    frames (fixed to body W = wint[w, _WI_BODY] of the stacked bodies R, t, J, dJ), and du/dq,
    d2u/dq2: with P_k = v_k + omega_k x x (the velocity of W's point at x), du_k = R0^T R_W^T
    (dx_k - P_k) and d2u_kj = R0^T R_W^T (-omega_j x (dx_k - P_k) + d2x_kj - dv_k/dq_j -
    domega_k/dq_j x x - omega_k x dx_j); on a fixed body (no columns) P_k = 0.
    Writes u (nw,2,3), U (nw,2,3,n), d2U (nw,2,3,n,n); columns outside the wrap's [lo, hi)
    (:func:`_span`: the chains its end points and W move with) are structurally zero, skipped, and
    must hold zeros."""
    nw = wint.shape[0]
    n = dx.shape[2]
    M = np.empty((3, 3))
    A = np.empty((3, n))
    for w in range(nw):
        Rw = R0[w]
        wb = wint[w, _WI_BODY]
        ia, ib = wint[w, _WI_A], wint[w, _WI_B]
        k0, k1 = _span(cols, body[ia], body[ib], wb)
        for a in range(3):
            for b in range(3):
                M[a, b] = R[wb, a, 0] * Rw[0, b] + R[wb, a, 1] * Rw[1, b] + R[wb, a, 2] * Rw[2, b]
        fixed = cols[wb, 0] >= cols[wb, 1]
        for e in range(2):
            i = ia if e == 0 else ib
            xi = (x[i, 0], x[i, 1], x[i, 2])
            if fixed:  # W does not move: u = R0^T (R_W^T (x - t_W) - c0), U = M^T dx, d2U = M^T d2x
                y = (xi[0] - t[wb, 0], xi[1] - t[wb, 1], xi[2] - t[wb, 2])
                y = (R[wb, 0, 0] * y[0] + R[wb, 1, 0] * y[1] + R[wb, 2, 0] * y[2],
                     R[wb, 0, 1] * y[0] + R[wb, 1, 1] * y[1] + R[wb, 2, 1] * y[2],
                     R[wb, 0, 2] * y[0] + R[wb, 1, 2] * y[1] + R[wb, 2, 2] * y[2])
                for b in range(3):
                    u[w, e, b] = ((y[0] - c0[w, 0]) * Rw[0, b] + (y[1] - c0[w, 1]) * Rw[1, b]
                                  + (y[2] - c0[w, 2]) * Rw[2, b])
                for b in range(3):
                    for k in range(k0, k1):
                        U[w, e, b, k] = M[0, b] * dx[i, 0, k] + M[1, b] * dx[i, 1, k] + M[2, b] * dx[i, 2, k]
                if second_order:
                    for b in range(3):
                        for k in range(k0, k1):
                            for j in range(k0, k1):
                                d2U[w, e, b, k, j] = (M[0, b] * d2x[i, 0, k, j] + M[1, b] * d2x[i, 1, k, j]
                                                      + M[2, b] * d2x[i, 2, k, j])
                continue
            for b in range(3):
                u[w, e, b] = (((xi[0] - t[wb, 0]) * M[0, b] + (xi[1] - t[wb, 1]) * M[1, b]
                               + (xi[2] - t[wb, 2]) * M[2, b])
                              - (c0[w, 0] * Rw[0, b] + c0[w, 1] * Rw[1, b] + c0[w, 2] * Rw[2, b]))
            for k in range(k0, k1):
                c = _cross3((J[wb, 3, k], J[wb, 4, k], J[wb, 5, k]), xi)
                for a in range(3):
                    A[a, k] = dx[i, a, k] - (J[wb, a, k] + c[a])
            for b in range(3):
                for k in range(k0, k1):
                    U[w, e, b, k] = M[0, b] * A[0, k] + M[1, b] * A[1, k] + M[2, b] * A[2, k]
            if second_order:
                for k in range(k0, k1):
                    wk = (J[wb, 3, k], J[wb, 4, k], J[wb, 5, k])
                    for j in range(k0, k1):
                        wj = (J[wb, 3, j], J[wb, 4, j], J[wb, 5, j])
                        c1 = _cross3(wj, (A[0, k], A[1, k], A[2, k]))
                        c2 = _cross3((dJ[wb, 3, k, j], dJ[wb, 4, k, j], dJ[wb, 5, k, j]), xi)
                        c3 = _cross3(wk, (dx[i, 0, j], dx[i, 1, j], dx[i, 2, j]))
                        q0 = ((((-c1[0]) + d2x[i, 0, k, j]) - dJ[wb, 0, k, j]) - c2[0]) - c3[0]
                        q1 = ((((-c1[1]) + d2x[i, 1, k, j]) - dJ[wb, 1, k, j]) - c2[1]) - c3[1]
                        q2 = ((((-c1[2]) + d2x[i, 2, k, j]) - dJ[wb, 2, k, j]) - c2[2]) - c3[2]
                        for b in range(3):
                            d2U[w, e, b, k, j] = M[0, b] * q0 + M[1, b] * q1 + M[2, b] * q2


@_jit
def _finish_wraps(L, dL, d2L, wint, body, cols, lw, gw, hw, U, d2U, state, active, second_order):
    """Add the wrapped segments: l, dl = g . U, d2l = U^T h U + g . d2U (U = du/dq of the 6 end
    coordinates; only the columns [lo, hi) of each wrap are non-zero: :func:`_span` of its end
    points' and wrap's bodies); flag the paths with a wrap in contact (``active``)."""
    nw = wint.shape[0]
    n = U.shape[3]
    Uf = np.empty((6, n))
    HU = np.empty((6, n))
    for w in range(nw):
        mu = wint[w, _WI_PATH]
        k0, k1 = _span(cols, body[wint[w, _WI_A]], body[wint[w, _WI_B]], wint[w, _WI_BODY])
        if state[w] != WRAP_STRAIGHT:
            active[mu] = True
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


@_jit
def _local_wraps(u, wint, wflt, lw, gw, hw, tangents, state):
    """Cylinder wraps and straight segments of every wrap segment in its local frame; ``state``:
    WRAP_STRAIGHT, WRAP_CYLINDER (in contact), or WRAP_ELLIPSOID for the ellipsoid segments that
    are crossed (solved next, batched). Returns the number of those."""
    n_ell = 0
    for j in range(u.shape[0]):
        p1, p2 = u[j, 0], u[j, 1]
        if wint[j, _WI_KIND] == 0:
            lw[j], act = _cylinder_kernel(p1, p2, wflt[j, _WF_RADIUS], wint[j, _WI_QAXIS], wflt[j, _WF_QSIGN],
                                          wflt[j, _WF_LENGTH], gw[j], hw[j], tangents[j])
            state[j] = WRAP_CYLINDER if act else WRAP_STRAIGHT
        elif _hits_ellipsoid(p1, p2, wflt[j, _WF_DIMS:_WF_DIMS + 3]):
            state[j] = WRAP_ELLIPSOID
            n_ell += 1
        else:
            lw[j] = _straight_kernel(p1, p2, gw[j], hw[j])
            state[j] = WRAP_STRAIGHT
    return n_ell


@_jit
def _ell_commit(u, state, wth, wp, wS, th_new, S_new):
    """The solved warm problems' (state WRAP_ELLIPSOID) new warm starts: th, p, S."""
    for j in range(state.shape[0]):
        if state[j] == WRAP_ELLIPSOID:
            _ell_commit_one(j, u, wth, wp, wS, th_new, S_new)


@_jit
def _ell_commit_one(j, u, wth, wp, wS, th_new, S_new):
    for i in range(wth.shape[1]):
        wth[j, i, 0] = th_new[j, i, 0]
        wth[j, i, 1] = th_new[j, i, 1]
    for i in range(3):
        wp[j, i] = u[j, 0, i]
        wp[j, 3 + i] = u[j, 1, i]
    for i in range(wS.shape[1]):
        for c in range(6):
            wS[j, i, c] = S_new[j, i, c]


# ----------------------------------------------------------------------------------------------
# the path model

class _PathPoints(Sequence):
    """World points per path (incl. wrap tangent/vertex points), built on first access (only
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

    ``length`` (n,) m; ``jacobian`` dL/dq (n, nq); ``hessian`` d2L/dq2 (n, nq, nq) or None;
    ``points`` world points per path (incl. wrap tangent/arc points) for viewers (a lazily
    built sequence of (k, 3) arrays); ``wrap_active`` per path (True if any of its wraps is in
    contact).
    """

    length: np.ndarray
    jacobian: np.ndarray
    hessian: np.ndarray | None
    points: Sequence
    wrap_active: np.ndarray

    @property
    def moment_arms(self) -> np.ndarray:
        """r = -dL/dq (n, nq): positive where shortening accompanies an increase of q_k."""
        return -self.jacobian


_HEADER = 5  # iwork[:5] = number of points, straight segments, wraps, ellipsoid vertices (N + 1), coordinates


@_jit
def _carve(work, iwork):
    """A PathSet's kernel arrays as views of its two buffers (one float, one int: the compiled call
    then takes two arguments instead of twenty). Float: points (m,3), wrap frames R0 (nw,3,3), c0
    (nw,3), the wraps' float table (nw,7); ellipsoid warm starts th (nw,N+1,2), p (nw,6), S
    (nw,n,6) and their successors th, S; scratch dx, d2x, u, U, d2U (nq columns), lw, gw, hw. Int:
    bodies (m,), straight segments (ns,3), the wraps' int table (nw,6), warm chart axes (nw,; -1:
    none)."""
    m, ns, nw, N1, nq = iwork[0], iwork[1], iwork[2], iwork[3], iwork[4]
    n = 2 * N1
    o = 0
    local = work[o:o + m * 3].reshape((m, 3))
    o += m * 3
    wR0 = work[o:o + nw * 9].reshape((nw, 3, 3))
    o += nw * 9
    wc0 = work[o:o + nw * 3].reshape((nw, 3))
    o += nw * 3
    wflt = work[o:o + nw * 7].reshape((nw, 7))
    o += nw * 7
    wth = work[o:o + nw * N1 * 2].reshape((nw, N1, 2))
    o += nw * N1 * 2
    wp = work[o:o + nw * 6].reshape((nw, 6))
    o += nw * 6
    wS = work[o:o + nw * n * 6].reshape((nw, n, 6))
    o += nw * n * 6
    th_new = work[o:o + nw * N1 * 2].reshape((nw, N1, 2))
    o += nw * N1 * 2
    S_new = work[o:o + nw * n * 6].reshape((nw, n, 6))
    o += nw * n * 6
    dx = work[o:o + m * 3 * nq].reshape((m, 3, nq))
    o += m * 3 * nq
    d2x = work[o:o + m * 3 * nq * nq].reshape((m, 3, nq, nq))
    o += m * 3 * nq * nq
    u = work[o:o + nw * 6].reshape((nw, 2, 3))
    o += nw * 6
    U = work[o:o + nw * 6 * nq].reshape((nw, 2, 3, nq))
    o += nw * 6 * nq
    d2U = work[o:o + nw * 6 * nq * nq].reshape((nw, 2, 3, nq, nq))
    o += nw * 6 * nq * nq
    lw = work[o:o + nw]
    o += nw
    gw = work[o:o + nw * 6].reshape((nw, 6))
    o += nw * 6
    hw = work[o:o + nw * 36].reshape((nw, 6, 6))
    o = _HEADER
    body = iwork[o:o + m]
    o += m
    seg = iwork[o:o + ns * 3].reshape((ns, 3))
    o += ns * 3
    wint = iwork[o:o + nw * 6].reshape((nw, 6))
    o += nw * 6
    wk = iwork[o:o + nw]
    return local, wR0, wc0, wflt, wth, wp, wS, th_new, S_new, dx, d2x, u, U, d2U, lw, gw, hw, body, seg, wint, wk


def _buffer_sizes(m, ns, nw, N1, nq):
    """Lengths of the buffers :func:`_carve` reads."""
    n = 2 * N1
    floats = (m * 3 + nw * (9 + 3 + 7 + 2 * N1 * 2 + 6 + 2 * n * 6) + m * 3 * nq * (1 + nq)
              + nw * 6 * (1 + nq + nq * nq) + nw * (1 + 6 + 36))
    return floats, _HEADER + m + 3 * ns + 7 * nw


@_jit
def _carve_points(pts, m, nw, N1):
    """An evaluation's world points x (m,3), cylinder tangent points (nw,2,3) and ellipsoid vertices
    (nw,N+1,3) as views of one buffer."""
    return (pts[:3 * m].reshape((m, 3)), pts[3 * m:3 * m + 6 * nw].reshape((nw, 2, 3)),
            pts[3 * m + 6 * nw:3 * m + 6 * nw + 3 * N1 * nw].reshape((nw, N1, 3)))


@_jit
def _evaluate_kernel(work, iwork, R, t, J, dJ, cols, second_order, L, dL, d2L, pts, state, active):
    """One :meth:`PathSet.evaluate` in one call: points, straight segments, wrap frames, cylinders,
    the warm-started ellipsoid problems (:func:`_ell_warm_batch`) and, if all of those were solved,
    their new warm starts and the wrapped segments' contributions. The bodies are stacked (R, t, J,
    dJ, cols: the fields of a :class:`~knee3d.kinematics.BodyStack`, indexed by the points' and
    wraps' body numbers). Returns the number of ellipsoid problems left for
    :func:`_ellipsoid_restart` (then the caller finishes: :func:`_finish_wraps`): those without a
    warm start, or that none of the warm path's starts solves; a problem the restart solved is
    solved from that warm start at the next evaluation at the same pose, on the restart's
    acceptance rule (:func:`~knee3d.wrap_ellipsoid._ell_stalled_ok`)."""
    (local, wR0, wc0, wflt, wth, wp, wS, th_new, S_new, dx, d2x, u, U, d2U, lw, gw, hw, body, seg, wint,
     wk) = _carve(work, iwork)
    x, tangents, vertices = _carve_points(pts, iwork[0], iwork[2], iwork[3])
    _path_points_into(local, body, R, t, J, dJ, cols, second_order, x, dx, d2x)
    _straight_segments(x, dx, d2x, seg, body, cols, L, dL, d2L, second_order)
    if wint.shape[0] == 0:
        return 0
    _wrap_coordinates_into(x, dx, d2x, wint, wR0, wc0, body, R, t, J, dJ, cols, second_order, u, U, d2U)
    if _local_wraps(u, wint, wflt, lw, gw, hw, tangents, state) == 0:  # (no ellipsoid problem)
        _finish_wraps(L, dL, d2L, wint, body, cols, lw, gw, hw, U, d2U, state, active, second_order)
        return 0
    nfail = _ell_warm_batch(u, wflt[:, _WF_DIMS:_WF_DIMS + 3], wflt[:, _WF_SIDE], iwork[3] - 1, wth, wp, wS, wk,
                            state, lw, gw, hw, vertices, th_new, S_new)
    if nfail == 0:
        _ell_commit(u, state, wth, wp, wS, th_new, S_new)
        _finish_wraps(L, dL, d2L, wint, body, cols, lw, gw, hw, U, d2U, state, active, second_order)
    return nfail


class PathBuffers(NamedTuple):
    """A :class:`PathWorkspace`'s two buffers and the output arrays of one PathSet evaluation, for
    compiled callers (:func:`paths_into`): L (n,), dL (n, nq), d2L (n, nq, nq), the world points,
    the wraps' states and the paths' wrap-contact flags."""

    work: np.ndarray
    iwork: np.ndarray
    L: np.ndarray
    dL: np.ndarray
    d2L: np.ndarray
    pts: np.ndarray
    state: np.ndarray
    active: np.ndarray


@_jit
def paths_into(b, bodies, second_order):
    """:meth:`PathSet.evaluate` in compiled code on the buffers ``b`` (:class:`PathBuffers`, outputs
    zeroed here) at the stacked bodies ``bodies`` (:class:`~knee3d.kinematics.BodyStack`). Returns
    the number of ellipsoid problems the warm-started solver left unsolved (0: L, dL, d2L are final
    and the warm starts updated; > 0: nothing committed, the caller evaluates by :meth:`PathSet.evaluate`,
    whose restarts solve them)."""
    b.L[:] = 0.0
    b.dL[:] = 0.0
    if second_order:
        b.d2L[:] = 0.0
    b.state[:] = 0
    b.active[:] = False
    return _evaluate_kernel(b.work, b.iwork, bodies.rotation, bodies.translation, bodies.jacobian,
                            bodies.jacobian_derivative, bodies.columns, second_order, b.L, b.dL, b.d2L, b.pts,
                            b.state, b.active)


class PathWorkspace:
    """The compiled kernels' two buffers of one PathSet (:func:`_carve`: constants, warm starts,
    scratch; zeros where the kernels never write: structurally zero columns of dx, d2x, U, d2U)
    and, as attributes, their views, for ``nq`` coordinates. The warm starts of the ellipsoid wraps
    are ``wth``, ``wp``, ``wS`` and ``wk`` (wk = -1: none); ``snapshot``/``restore`` copy them."""

    VIEWS = ("local", "wR0", "wc0", "wflt", "wth", "wp", "wS", "th_new", "S_new", "dx", "d2x", "u",
             "U", "d2U", "lw", "gw", "hw", "body", "seg", "wint", "wk")
    WARM = ("wth", "wp", "wS", "wk")

    def __init__(self, constants, nw, N1, nq=NQ):
        m, ns = len(constants["local"]), len(constants["seg"])
        nf, ni = _buffer_sizes(m, ns, nw, N1, nq)
        self.work, self.iwork = np.zeros(nf), np.zeros(ni, np.int64)
        self.iwork[:_HEADER] = m, ns, nw, N1, nq
        self._bind()
        for name, v in constants.items():
            getattr(self, name)[...] = v
        self.wk[:] = -1

    def _bind(self):
        self.nq = int(self.iwork[4])
        views = _carve(self.work, self.iwork)
        for name, v in zip(self.VIEWS, views):
            setattr(self, name, v)

    def snapshot(self):
        return tuple(getattr(self, n).copy() for n in self.WARM)

    def restore(self, snapshot) -> None:
        for n, v in zip(self.WARM, snapshot):
            getattr(self, n)[...] = v

    def __deepcopy__(self, memo):
        new = PathWorkspace.__new__(PathWorkspace)
        new.__setstate__({"work": self.work.copy(), "iwork": self.iwork.copy()})
        return new

    def __getstate__(self):
        return {"work": self.work, "iwork": self.iwork}

    def __setstate__(self, state):
        self.work, self.iwork = state["work"], state["iwork"]
        self._bind()


class PathSet:
    """Paths (e.g. the muscles of a MuscleSet or the ligament bundles of a knee), built once,
    evaluated at any KinematicState.

    ``names``: one per path; ``paths``: objects with ``points`` (a sequence of
    :class:`~knee3d.path_parameters.PathPoint`) and ``wraps`` (a sequence of
    :class:`~knee3d.path_parameters.WrapAssignment`); ``wrap_objects``: the
    :class:`~knee3d.path_parameters.WrapObject` s the wraps name. A PathSet is constant: the
    kernels' buffers (constants, scratch and the warm starts of the ellipsoid wraps: the last
    solution, used with a first-order predictor) live in a :class:`PathWorkspace` (``workspace()``),
    one per :class:`~knee3d.model.KneeData`; results do not depend on it beyond the solver tolerance.
    """

    def __init__(self, names, paths, wrap_objects=(), ellipsoid_chords: int = 32):
        self.names = tuple(names)
        paths = tuple(paths)
        if len(paths) != len(self.names):
            raise Knee3dError(f"PathSet: {len(self.names)} names for {len(paths)} paths")
        objects = {w.name: w for w in wrap_objects}
        self.ellipsoid_chords = int(ellipsoid_chords)
        locs, bodies, owner = [], [], []
        self._point_index = []
        for i, m in enumerate(paths):
            idx = []
            for p in m.points:
                idx.append(len(locs))
                locs.append(p.location)
                bodies.append(BODY_INDEX[p.body])
                owner.append(i)
            self._point_index.append(np.array(idx))
        self._local = np.array(locs, float).reshape(-1, 3)
        self._body = np.array(bodies, np.int64)
        straight = []  # (a, b, path)
        self._wraps = []  # (path, ia, ib, wrap object, body, R0, c0, segment)
        for i, m in enumerate(paths):
            wrapped = {w.segment: objects[w.object] for w in m.wraps}
            idx = self._point_index[i]
            for s in range(len(idx) - 1):
                a, b = idx[s], idx[s + 1]
                if s in wrapped:
                    w = wrapped[s]
                    self._wraps.append((i, a, b, w, BODY_INDEX[w.body], rotation_xyz(w.xyz_body_rotation),
                                        np.array(w.translation, float), s))
                else:
                    straight.append((a, b, i))
        # straight segments (a, b, path): see the _SG_ columns
        seg = np.array(straight, np.int64).reshape(-1, 3)
        self._n = len(paths)
        # wrap constants (q-independent), as tables for the kernels (the _WI_ and _WF_ columns)
        nw = len(self._wraps)
        self._nw = nw
        objs = [w[3] for w in self._wraps]
        self._wkey = [(w[0], w[7]) for w in self._wraps]
        quad = [_QUADRANTS[o.quadrant] if o.kind == "cylinder" else (0, 1.0) for o in objs]
        # an ellipsoid's quadrant: the local axis (0, 1, 2) and side its path must pass on (-1: any)
        self._wside = [_ELLIPSOID_SIDES[o.quadrant] if o.kind == "ellipsoid" else (-1, 1.0) for o in objs]
        self._wdims = np.array([o.dimensions if o.kind == "ellipsoid" else (1.0, 1.0, 1.0) for o in objs],
                               float).reshape(nw, 3)
        wint = np.array([(w[1], w[2], w[4], w[0], 0 if o.kind == "cylinder" else 1, q[0])
                         for w, o, q in zip(self._wraps, objs, quad)], np.int64).reshape(nw, 6)
        wflt = np.array([(o.radius if o.kind == "cylinder" else 0.0, q[1],
                          o.length if (o.kind == "cylinder" and o.length is not None) else -1.0,
                          *d, _side_code(sd)) for o, q, d, sd in zip(objs, quad, self._wdims, self._wside)],
                        float).reshape(nw, 7)
        self._constants = dict(local=self._local, body=self._body, seg=seg, wint=wint, wflt=wflt,
                               wR0=np.array([w[5] for w in self._wraps], float).reshape(nw, 3, 3),
                               wc0=np.array([w[6] for w in self._wraps], float).reshape(nw, 3))
        self._ell_wraps = [j for j, o in enumerate(objs) if o.kind == "ellipsoid"]
        # the bodies (BODY_INDEX) the points and wraps are fixed to: their Jacobian derivatives are
        # needed for second order
        self._bodies_used = tuple(sorted(set(self._body.tolist()) | set(wint[:, _WI_BODY].tolist())))
        self.uses_patella = BODY_INDEX["patella"] in self._bodies_used
        self._n_points = len(self._local)

    def workspace(self, nq: int = NQ) -> "PathWorkspace":
        """New buffers for the kernels (constants copied in, no warm start), for states of ``nq``
        coordinates."""
        return PathWorkspace(self._constants, self._nw, self.ellipsoid_chords + 1, nq)

    def reset(self) -> None:
        """Nothing to forget: the warm starts live in the workspaces (kept for old callers)."""

    def buffers(self, workspace: "PathWorkspace") -> PathBuffers:
        """:class:`PathBuffers` on ``workspace`` (its warm starts and scratch) with new output arrays."""
        n, nw, nq = self._n, self._nw, workspace.nq
        return PathBuffers(workspace.work, workspace.iwork, np.zeros(n), np.zeros((n, nq)), np.zeros((n, nq, nq)),
                           np.empty(3 * (self._n_points + 2 * nw + (self.ellipsoid_chords + 1) * nw)),
                           np.zeros(nw, np.int64), np.zeros(n, bool))

    def _points(self, pts):
        return _carve_points(pts, self._n_points, self._nw, self.ellipsoid_chords + 1)

    def _restart(self, ws, state, pts) -> None:
        """After :func:`_evaluate_kernel` left ellipsoid problems unsolved: in wrap order, commit
        the solved ones' warm starts and solve the others by :func:`_ellipsoid_fallback` (raises
        WrapError, as :func:`_ellipsoid_solve`)."""
        u, N = ws.u, self.ellipsoid_chords
        vertices = self._points(pts)[2]
        for j in np.flatnonzero(state >= WRAP_ELLIPSOID):
            if state[j] == WRAP_ELLIPSOID:
                _ell_commit_one(j, u, ws.wth, ws.wp, ws.wS, ws.th_new, ws.S_new)
                continue
            warm = ws.wk[j] >= 0
            k, th, ws.lw[j], ws.gw[j], ws.hw[j], vertices[j], S = _ellipsoid_fallback(
                u[j, 0], u[j, 1], self._wdims[j], N, ws.wth[j].copy() if warm else None,
                int(ws.wk[j]) if warm else 0, self._wside[j])
            ws.wth[j], ws.wp[j], ws.wS[j], ws.wk[j] = th, np.concatenate([u[j, 0], u[j, 1]]), S, k
            state[j] = WRAP_ELLIPSOID

    def evaluate(self, state: KinematicState, second_order: bool = True,
                 workspace: "PathWorkspace | None" = None) -> PathEvaluation:
        """L (n,), dL/dq (n, nq) and (if ``second_order``) d2L/dq2 (n, nq, nq), exact. ``workspace``:
        the buffers and warm starts to use and update (default: new ones, the wraps solved cold)."""
        bodies = state.stacked()
        if second_order:
            has = bodies.has_derivative
            for b in self._bodies_used:
                if not has[b]:
                    raise Knee3dError("second-order paths need the bodies' jacobian_derivative "
                                      "(compute the kinematics with derivatives=True, patella=True)")
        nq = bodies.jacobian.shape[2]
        ws = self.workspace(nq) if workspace is None else workspace
        if ws.nq != nq:
            raise Knee3dError(f"PathSet.evaluate: a workspace for {ws.nq} coordinates, a state of {nq}")
        n, nw = self._n, self._nw
        L = np.zeros(n)
        dL = np.zeros((n, nq))
        d2L = np.zeros((n, nq, nq)) if second_order else np.zeros((1, nq, nq))
        pts = np.empty(3 * (self._n_points + 2 * nw + (self.ellipsoid_chords + 1) * nw))
        wstate = np.zeros(nw, np.int64)
        active = np.zeros(n, bool)
        if _evaluate_kernel(ws.work, ws.iwork, bodies.rotation, bodies.translation, bodies.jacobian,
                            bodies.jacobian_derivative, bodies.columns, second_order, L, dL, d2L, pts, wstate,
                            active):
            self._restart(ws, wstate, pts)
            _finish_wraps(L, dL, d2L, ws.wint, ws.body, bodies.columns, ws.lw, ws.gw, ws.hw, ws.U, ws.d2U, wstate,
                          active, second_order)

        return self._evaluation(L, dL, d2L if second_order else None, pts, wstate, active, bodies)

    def evaluation_from(self, b: PathBuffers, bodies, second_order: bool) -> PathEvaluation:
        """The :class:`PathEvaluation` of the last :func:`paths_into` on ``b`` at ``bodies`` (copies)."""
        return self._evaluation(b.L.copy(), b.dL.copy(), b.d2L.copy() if second_order else None, b.pts.copy(),
                                b.state.copy(), b.active.copy(), bodies)

    def _evaluation(self, L, dL, d2L, pts, wstate, active, bodies) -> PathEvaluation:
        def points():
            x, tangents, vertices = self._points(pts)
            wrap_pts = {}
            for j in np.flatnonzero(wstate != WRAP_STRAIGHT):
                i, wb, R0, c0, seg = (self._wraps[j][k] for k in (0, 4, 5, 6, 7))
                RW, tW = bodies.rotation[wb], bodies.translation[wb]
                local = vertices[j] if wstate[j] == WRAP_ELLIPSOID else tangents[j]
                wrap_pts[(i, seg)] = (local @ R0.T + c0) @ RW.T + tW
            out = []
            for i, ids in enumerate(self._point_index):
                chain = [x[ids[0]][None]]
                for s in range(1, len(ids)):
                    if (i, s - 1) in wrap_pts:
                        chain.append(wrap_pts[(i, s - 1)])
                    chain.append(x[ids[s]][None])
                out.append(np.concatenate(chain))
            return tuple(out)

        return PathEvaluation(L, dL, d2L, _PathPoints(self._n, points), active)
