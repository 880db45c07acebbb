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

from dataclasses import dataclass

import numpy as np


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

    Second fundamental form P H P / |g| restricted to the tangent plane (convex > 0).
    """
    gn = np.linalg.norm(g)
    n = g / gn
    # orthonormal tangent basis
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    T = np.stack([t1, t2], axis=1)
    S = T.T @ H @ T / gn
    k, v = np.linalg.eigh(S)
    dirs = T @ v
    return k, dirs[:, 0], dirs[:, 1]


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
