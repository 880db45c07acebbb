"""Block-tridiagonal minus rank-one matrices H = T - cr v v^T (2x2 blocks; the ellipsoid wrap's vertex
Hessian, :mod:`knee3d.wrap_ellipsoid`): band Cholesky of T, which is also the positive-definiteness
test, Sherman-Morrison solves, and the extreme eigenvalues from the O(N) inertia count (with the dense
reference).
"""

from __future__ import annotations

import math

import numba
import numpy as np

# compiled kernels: cached on disk (first use in a fresh checkout compiles them once); IEEE division
# semantics (inf/nan, as numpy) instead of Python's ZeroDivisionError
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

_EPS = float(np.finfo(float).eps)


@_jit
def _band_cholesky(Hd, Ho, Lb):
    """Cholesky factor of the block-tridiagonal part T of the Hessian (2x2 blocks, half bandwidth 3)
    in band storage Lb[i, d] = L[i, i - d]; False if T is not positive definite. (Rows from 3 on
    are written out: the same operations, in the same order, as the general loop of the first.)"""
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
    for i in range(min(n, 3)):
        for d in range(i, -1, -1):  # columns j = i - d in increasing order
            j = i - d
            t = Lb[i, d]
            for k in range(0, j):
                t -= Lb[i, i - k] * Lb[j, j - k]
            if d == 0:
                if not t > 0.0:
                    return False
                Lb[i, 0] = math.sqrt(t)
            else:
                Lb[i, d] = t / Lb[j, 0]
    for i in range(3, n):  # L[i, j] = (T[i, j] - sum_{k<j} L[i, k] L[j, k]) / L[j, j], k from i - 3
        a3 = Lb[i, 3] / Lb[i - 3, 0]
        a2 = (Lb[i, 2] - a3 * Lb[i - 2, 1]) / Lb[i - 2, 0]
        a1 = ((Lb[i, 1] - a3 * Lb[i - 1, 2]) - a2 * Lb[i - 1, 1]) / Lb[i - 1, 0]
        t = ((Lb[i, 0] - a3 * a3) - a2 * a2) - a1 * a1
        if not t > 0.0:
            return False
        Lb[i, 0] = math.sqrt(t)
        Lb[i, 1] = a1
        Lb[i, 2] = a2
        Lb[i, 3] = a3
    return True


@_jit
def _band_forward_cols(Lb, X, c0, c1, i0):
    """Forward substitution L w = b in place on the columns [c0, c1) of X (n, m); rows above i0
    hold zeros and stay zero (skipped: exactly what the substitution gives them)."""
    n = X.shape[0]
    for i in range(i0, min(n, 3)):
        d = Lb[i, 0]
        for c in range(c0, c1):
            t = X[i, c]
            for k in range(0, i):
                t -= Lb[i, i - k] * X[k, c]
            X[i, c] = t / d
    for i in range(max(i0, 3), n):
        d, l1, l2, l3 = Lb[i, 0], Lb[i, 1], Lb[i, 2], Lb[i, 3]
        for c in range(c0, c1):
            X[i, c] = (((X[i, c] - l3 * X[i - 3, c]) - l2 * X[i - 2, c]) - l1 * X[i - 1, c]) / d


@_jit
def _band_back_cols(Lb, X):
    """Back substitution L^T x = w in place on every column of X (n, m)."""
    n, m = X.shape
    for i in range(n - 1, max(n - 4, -1), -1):
        d = Lb[i, 0]
        for c in range(m):
            t = X[i, c]
            for k in range(i + 1, n):
                t -= Lb[k, k - i] * X[k, c]
            X[i, c] = t / d
    for i in range(n - 4, -1, -1):
        d, u1, u2, u3 = Lb[i, 0], Lb[i + 1, 1], Lb[i + 2, 2], Lb[i + 3, 3]
        for c in range(m):
            X[i, c] = (((X[i, c] - u1 * X[i + 1, c]) - u2 * X[i + 2, c]) - u3 * X[i + 3, c]) / d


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
def _sherman_morrison_cols(cr, v, z2, den, X, s):
    """X[:, c] += (cr v.X[:, c] / den) z2 for every column (the correction of :func:`_hessian_solve`
    after the band solves; s (m,): scratch)."""
    n, m = X.shape
    for c in range(m):
        s[c] = 0.0
    for i in range(n):
        for c in range(m):
            s[c] += v[i] * X[i, c]
    for c in range(m):
        s[c] = cr * s[c] / den
    for i in range(n):
        for c in range(m):
            X[i, c] += s[c] * z2[i]


@_jit
def _extreme_eigenvalues(H, largest):
    """Smallest (and, with ``largest``, largest) eigenvalue of the symmetric matrix H: Householder
    reduction to tridiagonal form (lower triangle), then bisection on Sturm counts. (No LAPACK:
    its threads cost more than the work at this size.) The damped solver uses the O(N)
    :func:`_structured_extreme_eigenvalues` instead; this dense O(N^3) version is its reference
    (tests)."""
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
def _structured_count_below(Hd, Ho, cr, v, sigma, scale, S, z):
    """Number of eigenvalues below ``sigma`` of H = T - cr v v^T (T block tridiagonal: diagonal
    blocks Hd, upper blocks Ho; cr > 0), from inertia in O(N): the block LDL^T of M = T - sigma I
    has the 2x2 pivots S_k = (Hd_k - sigma I) - Ho_{k-1}^T S_{k-1}^-1 Ho_{k-1}, whose negative
    eigenvalues M has; H - sigma I = M - cr v v^T has one more iff 1 - cr v^T M^-1 v < 0
    (Haynsworth inertia of [[M, v], [v^T, 1/cr]]), v^T M^-1 v = sum_k z_k^T S_k^-1 z_k with
    z_k = v_k - Ho_{k-1}^T S_{k-1}^-1 z_{k-1}. A singular pivot is moved by -eps scale (as the
    scalar Sturm count does). S (2, 2), z (2,): scratch."""
    N1 = Hd.shape[0]
    count = 0
    quad = 0.0
    i00 = i01 = i11 = 0.0  # S_{k-1}^-1
    w0 = w1 = 0.0  # S_{k-1}^-1 z_{k-1}
    for k in range(N1):
        s00 = Hd[k, 0, 0] - sigma
        s01 = Hd[k, 0, 1]
        s11 = Hd[k, 1, 1] - sigma
        z0 = v[2 * k]
        z1 = v[2 * k + 1]
        if k > 0:
            b00, b01, b10, b11 = Ho[k - 1, 0, 0], Ho[k - 1, 0, 1], Ho[k - 1, 1, 0], Ho[k - 1, 1, 1]
            c00 = i00 * b00 + i01 * b10  # C = S^-1 B
            c01 = i00 * b01 + i01 * b11
            c10 = i01 * b00 + i11 * b10
            c11 = i01 * b01 + i11 * b11
            s00 -= b00 * c00 + b10 * c10  # B^T C
            s01 -= b00 * c01 + b10 * c11
            s11 -= b01 * c01 + b11 * c11
            z0 -= b00 * w0 + b10 * w1  # B^T S^-1 z
            z1 -= b01 * w0 + b11 * w1
        det = s00 * s11 - s01 * s01
        if det == 0.0:
            s00 -= _EPS * scale
            s11 -= _EPS * scale
            det = s00 * s11 - s01 * s01
            if det == 0.0:
                det = -_EPS * scale * _EPS * scale
        if det < 0.0:
            count += 1
        elif s00 + s11 < 0.0:
            count += 2
        i00 = s11 / det
        i01 = -s01 / det
        i11 = s00 / det
        w0 = i00 * z0 + i01 * z1
        w1 = i01 * z0 + i11 * z1
        quad += z0 * w0 + z1 * w1
    if not 1.0 - cr * quad > 0.0:
        count += 1
    return count


@_jit
def _structured_extreme_eigenvalues(Hd, Ho, cr, v, largest):
    """Smallest (and, with ``largest``, largest) eigenvalue of the structured Hessian
    H = T - cr v v^T (:func:`_ell_hessian_into`), by bisection on the O(N) inertia count
    :func:`_structured_count_below` between Gershgorin bounds of H, to 2 eps (max Gershgorin
    |bound|) as :func:`_extreme_eigenvalues` on the dense matrix (which costs O(N^3))."""
    N1 = Hd.shape[0]
    n = 2 * N1
    lo, hi = np.inf, -np.inf
    dmin, dmax = np.inf, -np.inf
    sv = 0.0
    for i in range(n):
        sv += abs(v[i])
    for i in range(n):
        k, a = i // 2, i % 2
        hii = Hd[k, a, a] - cr * v[i] * v[i]
        # off-diagonal row sum of |H_ij|: |T_ij - cr v_i v_j| in the band, cr |v_i v_j| outside
        r = cr * abs(v[i]) * (sv - abs(v[i]))
        j0 = max(0, 2 * k - 2)
        j1 = min(n, 2 * k + 4)
        for j in range(j0, j1):
            if j == i:
                continue
            kj, b = j // 2, j % 2
            if kj == k:
                t = Hd[k, a, b]
            elif kj == k + 1:
                t = Ho[k, a, b]
            else:
                t = Ho[kj, b, a]
            r += abs(t - cr * v[i] * v[j]) - cr * abs(v[i]) * abs(v[j])
        lo = min(lo, hii - r)
        hi = max(hi, hii + r)
        dmin = min(dmin, hii)
        dmax = max(dmax, hii)
    scale = max(abs(lo), abs(hi))
    S = np.empty((2, 2))
    z = np.empty(2)
    out = np.full(2, np.nan)
    for which in range(2 if largest else 1):
        target = 0 if which == 0 else n - 1
        # a diagonal entry bounds the extreme eigenvalue (Rayleigh quotient of a unit vector)
        a, b = (lo, dmin) if which == 0 else (dmax, hi)
        for _ in range(200):
            if b - a <= 2.0 * _EPS * scale:
                break
            sigma = 0.5 * (a + b)
            if _structured_count_below(Hd, Ho, cr, v, sigma, scale, S, z) > target:
                b = sigma
            else:
                a = sigma
        out[which] = 0.5 * (a + b)
    return out[0], out[1]
