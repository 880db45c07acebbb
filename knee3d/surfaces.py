"""Articular surfaces as objects with value, gradient, Hessian and curvature (numpy only).

Implicit surfaces f(x) = 0 (outside f > 0, outward normal grad f / |grad f|):

* :class:`Quadric`, the second-order polynomial surface f = x^T A x + 2 b.x + c of the femoral
  condyles (an ellipsoid is the special case A = diag(1/a_i^2));
* :class:`Plane`, f = n.(x - p), for the tibial plateaux (and patellar facets).

Curvature of an implicit surface (Goldman 2005, "Curvature formulas for implicit curves and
surfaces"): the second fundamental form on the tangent plane is P H P / |g| with g = grad f,
H = Hessian, P = I - n n^T; its eigenvalues are the principal curvatures (positive for a convex
surface), and the Gaussian curvature is K_G = g^T adj(H) g / |g|^4. The contact code only uses
these methods, never which polynomial a surface is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

# compiled kernels (numba; cached on disk)
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)
_EPS_HALF = float(np.finfo(float).eps) / 2  # LAPACK dlamch('E')


def _adjugate3(H: np.ndarray) -> np.ndarray:
    """Adjugate of a (..., 3, 3) matrix (transpose of the cofactor matrix)."""
    a = H
    c = np.empty_like(a)
    c[..., 0, 0] = a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1]
    c[..., 0, 1] = a[..., 0, 2] * a[..., 2, 1] - a[..., 0, 1] * a[..., 2, 2]
    c[..., 0, 2] = a[..., 0, 1] * a[..., 1, 2] - a[..., 0, 2] * a[..., 1, 1]
    c[..., 1, 0] = a[..., 1, 2] * a[..., 2, 0] - a[..., 1, 0] * a[..., 2, 2]
    c[..., 1, 1] = a[..., 0, 0] * a[..., 2, 2] - a[..., 0, 2] * a[..., 2, 0]
    c[..., 1, 2] = a[..., 0, 2] * a[..., 1, 0] - a[..., 0, 0] * a[..., 1, 2]
    c[..., 2, 0] = a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]
    c[..., 2, 1] = a[..., 0, 1] * a[..., 2, 0] - a[..., 0, 0] * a[..., 2, 1]
    c[..., 2, 2] = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    return c


@dataclass(frozen=True)
class Quadric:
    """f(x) = x^T A x + 2 b.x + c = 0, A symmetric (a second-order polynomial surface)."""

    A: np.ndarray
    b: np.ndarray
    c: float

    @classmethod
    def ellipsoid(cls, center, semi_axes) -> "Quadric":
        """((x - x0)/a)^2 + ((y - y0)/b)^2 + ((z - z0)/c)^2 = 1 (axis-aligned)."""
        center = np.asarray(center, float)
        A = np.diag(1.0 / np.asarray(semi_axes, float) ** 2)
        return cls(A, -A @ center, float(center @ A @ center - 1.0))

    @classmethod
    def sphere(cls, center, radius) -> "Quadric":
        return cls.ellipsoid(center, (radius, radius, radius))

    def value(self, x):
        x = np.asarray(x, float)
        return np.einsum("...i,ij,...j->...", x, self.A, x) + 2.0 * x @ self.b + self.c

    def gradient(self, x):
        return 2.0 * (np.asarray(x, float) @ self.A + self.b)

    def hessian(self, x=None):
        return 2.0 * self.A

    def principal_curvatures(self, x):
        return principal_curvatures(self.gradient(x), self.hessian(x))

    def gaussian_curvature(self, x):
        g = self.gradient(x)
        return gaussian_curvature(g, self.hessian(x))

    def gaussian_curvature_gradient(self, x):
        """d K_G / dx for constant H: K = N/D, N = g^T adj(H) g, D = |g|^4, dg/dx = H."""
        g = self.gradient(x)
        H = self.hessian(x)
        adj = _adjugate3(H)
        N = g @ adj @ g
        gg = g @ g
        D = gg * gg
        dN = 2.0 * np.linalg.det(H) * g  # H adj(H) = det(H) I
        dD = 4.0 * gg * (H @ g)
        return (dN * D - N * dD) / (D * D)

    def tessellate(self, n_theta: int = 48, n_phi: int = 96):
        """Vertices and triangles of an ellipsoidal quadric (for viewers and coal checks)."""
        w, V = np.linalg.eigh(self.A)
        center = -np.linalg.solve(self.A, self.b)
        rhs = center @ self.A @ center - self.c
        semi = np.sqrt(rhs / w)
        th = np.linspace(0, np.pi, n_theta)
        ph = np.linspace(0, 2 * np.pi, n_phi, endpoint=False)
        T, P = np.meshgrid(th, ph, indexing="ij")
        unit = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
        verts = (unit * semi) @ V.T + center
        faces = []
        for i in range(n_theta - 1):
            for j in range(n_phi):
                a, b = i * n_phi + j, i * n_phi + (j + 1) % n_phi
                c, d = a + n_phi, b + n_phi
                faces += [(a, c, b), (b, c, d)]
        return verts.reshape(-1, 3), np.array(faces)


@dataclass(frozen=True)
class Plane:
    """f(x) = n.(x - p) with unit normal n (outward, toward the opposing body)."""

    point: np.ndarray
    normal: np.ndarray

    @classmethod
    def sloped(cls, point, posterior_slope: float, frontal_slope: float, periphery_sign: float) -> "Plane":
        """Tibial plateau plane through ``point`` (frame T): it descends posteriorly (toward -x) by
        ``posterior_slope`` and toward the compartment's periphery (z sign ``periphery_sign``:
        -1 medial, +1 lateral) by ``frontal_slope``; y = y0 + tan(s_p) dx - sign tan(s_f) dz."""
        sx = np.tan(posterior_slope)
        sz = -periphery_sign * np.tan(frontal_slope)
        n = np.array([-sx, 1.0, -sz])
        return cls(np.asarray(point, float), n / np.linalg.norm(n))

    def value(self, x):
        return (np.asarray(x, float) - self.point) @ self.normal

    def gradient(self, x):
        x = np.asarray(x, float)
        return np.broadcast_to(self.normal, x.shape).copy()

    def hessian(self, x=None):
        return np.zeros((3, 3))

    def principal_curvatures(self, x):
        return principal_curvatures(self.gradient(x), self.hessian(x))

    def gaussian_curvature(self, x):
        return 0.0


def principal_curvatures(g: np.ndarray, H: np.ndarray):
    """Principal curvatures (k1 <= k2) and unit principal directions (3,), (3,) at a point.

    Second fundamental form P H P / |g| restricted to the tangent plane (convex > 0); compiled
    (:func:`_principal_curvatures_kernel`).
    """
    k, d1, d2 = _principal_curvatures_kernel(np.asarray(g, float), np.ascontiguousarray(H, dtype=float))
    return k, d1, d2


@_jit
def _principal_curvatures_kernel(g, H):
    gn = math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
    n = (g[0] / gn, g[1] / gn, g[2] / gn)
    # orthonormal tangent basis
    hx, hy = (1.0, 0.0) if abs(n[0]) < 0.9 else (0.0, 1.0)
    c = (n[1] * 0.0 - n[2] * hy, n[2] * hx - n[0] * 0.0, n[0] * hy - n[1] * hx)  # n x helper
    cn = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    t1 = (c[0] / cn, c[1] / cn, c[2] / cn)
    t2 = (n[1] * t1[2] - n[2] * t1[1], n[2] * t1[0] - n[0] * t1[2], n[0] * t1[1] - n[1] * t1[0])
    S = np.empty((2, 2))  # T^T H T / |g|, T = [t1 t2]
    for a in range(2):
        ta = t1 if a == 0 else t2
        for b in range(2):
            tb = t1 if b == 0 else t2
            s = 0.0
            for i in range(3):
                s += ta[i] * (H[i, 0] * tb[0] + H[i, 1] * tb[1] + H[i, 2] * tb[2])
            S[a, b] = s / gn
    w0, w1, v00, v10, v01, v11 = eigh_2x2_kernel(S[0, 0], S[1, 0], S[1, 1])
    k = np.empty(2)
    k[0], k[1] = w0, w1
    d1 = np.empty(3)
    d2 = np.empty(3)
    for i in range(3):
        d1[i] = t1[i] * v00 + t2[i] * v10
        d2[i] = t1[i] * v01 + t2[i] * v11
    return k, d1, d2


@_jit
def eigh_2x2_kernel(a, b, c):
    """Eigen-decomposition of the symmetric [[a, b], [b, c]] exactly as LAPACK dsyevd (numpy.linalg.eigh)
    does it for n = 2 (dsteqr: negligible off-diagonal test, dlaev2, ascending sort): returns
    (w0, w1, V00, V10, V01, V11), w0 <= w1, columns of V the unit eigenvectors."""
    # dsteqr: split if the off-diagonal is negligible
    if b == 0.0 or abs(b) <= math.sqrt(abs(a)) * math.sqrt(abs(c)) * _EPS_HALF:
        if a <= c:
            return a, c, 1.0, 0.0, 0.0, 1.0
        return c, a, 0.0, 1.0, 1.0, 0.0
    # dlaev2
    sm = a + c
    df = a - c
    adf = abs(df)
    tb = b + b
    ab = abs(tb)
    if abs(a) > abs(c):
        acmx, acmn = a, c
    else:
        acmx, acmn = c, a
    if adf > ab:
        rt = adf * math.sqrt(1.0 + (ab / adf) ** 2)
    elif adf < ab:
        rt = ab * math.sqrt(1.0 + (adf / ab) ** 2)
    else:
        rt = ab * math.sqrt(2.0)
    if sm < 0.0:
        rt1 = 0.5 * (sm - rt)
        sgn1 = -1
        rt2 = (acmx / rt1) * acmn - (b / rt1) * b
    elif sm > 0.0:
        rt1 = 0.5 * (sm + rt)
        sgn1 = 1
        rt2 = (acmx / rt1) * acmn - (b / rt1) * b
    else:
        rt1 = 0.5 * rt
        rt2 = -0.5 * rt
        sgn1 = 1
    if df >= 0.0:
        cs = df + rt
        sgn2 = 1
    else:
        cs = df - rt
        sgn2 = -1
    acs = abs(cs)
    if acs > ab:
        ct = -tb / cs
        sn1 = 1.0 / math.sqrt(1.0 + ct * ct)
        cs1 = ct * sn1
    else:
        if ab == 0.0:
            cs1, sn1 = 1.0, 0.0
        else:
            tn = -cs / tb
            cs1 = 1.0 / math.sqrt(1.0 + tn * tn)
            sn1 = tn * cs1
    if sgn1 == sgn2:
        tn = cs1
        cs1 = -sn1
        sn1 = tn
    # Z = [[c, -s], [s, c]]: (rt1, (c, s)), (rt2, (-s, c)); sorted ascending
    if rt1 <= rt2:
        return rt1, rt2, cs1, sn1, -sn1, cs1
    return rt2, rt1, -sn1, cs1, cs1, sn1


def gaussian_curvature(g: np.ndarray, H: np.ndarray):
    """K_G = g^T adj(H) g / |g|^4 (Goldman 2005, eq. 4.1)."""
    gg = np.einsum("...i,...i->...", g, g)
    return np.einsum("...i,...ij,...j->...", g, _adjugate3(np.broadcast_to(H, g.shape[:-1] + (3, 3)).copy()), g) / gg**2


class QuadricStack:
    """Several quadrics evaluated together, one point each (vectorized over compartments).

    Offers the same methods as a single surface, on (c, 3) arrays of points; the contact code
    uses only these.
    """

    def __init__(self, surfaces):
        self.surfaces = tuple(surfaces)
        self.A = np.array([s.A for s in self.surfaces])
        self.b = np.array([s.b for s in self.surfaces])
        self.c = np.array([s.c for s in self.surfaces])
        self._H = 2.0 * self.A
        self._adjH = _adjugate3(self._H)
        self._detH = np.linalg.det(self._H)

    @property
    def hessians(self) -> np.ndarray:
        """(c, 3, 3) constant Hessians H = 2A."""
        return self._H

    @property
    def hessian_adjugates(self) -> np.ndarray:
        """(c, 3, 3) adj(H), for the Gaussian curvature g^T adj(H) g / |g|^4."""
        return self._adjH

    @property
    def hessian_determinants(self) -> np.ndarray:
        """(c,) det(H)."""
        return self._detH

    def __len__(self):
        return len(self.surfaces)

    def value(self, x):
        return np.einsum("ci,cij,cj->c", x, self.A, x) + 2.0 * np.einsum("ci,ci->c", x, self.b) + self.c

    def gradient(self, x):
        return 2.0 * (np.einsum("cij,cj->ci", self.A, x) + self.b)

    def hessian(self, x=None):
        return self._H

    def gaussian_curvature(self, x):
        g = self.gradient(x)
        gg = np.einsum("ci,ci->c", g, g)
        return np.einsum("ci,cij,cj->c", g, self._adjH, g) / gg**2

    def gaussian_curvature_gradient(self, x):
        """(2 det(H) g D - N 4 |g|^2 H g) / D^2 with N = g^T adj(H) g, D = |g|^4 (H constant)."""
        g = self.gradient(x)
        gg = np.einsum("ci,ci->c", g, g)
        N = np.einsum("ci,cij,cj->c", g, self._adjH, g)
        D = gg**2
        Hg = np.einsum("cij,cj->ci", self._H, g)
        return (2 * self._detH[:, None] * g * D[:, None] - (N * 4 * gg)[:, None] * Hg) / (D**2)[:, None]

    def principal_curvatures(self, x, i):
        return self.surfaces[i].principal_curvatures(x)
