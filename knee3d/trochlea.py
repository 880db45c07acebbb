"""The femoral (trochlear) groove of the patellofemoral joint: a fourth-order polynomial surface in
cylindrical coordinates, rho = P4(theta, z) (:class:`PolarQuarticSurface`; the fitted parameters and
their conventions are in the :mod:`knee3d.patellofemoral` docstring), with its compiled kernels: P4 and
its derivatives, the parametric point and its derivatives, the second fundamental form and the
principal curvatures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from .surfaces import eigh_2x2_kernel

# compiled kernels (numba; cached on disk), on scalars and small fixed-size arrays
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

# exponents (i of s = scaled theta, j of w = scaled z) of the 15 terms of P4, in file order:
# by total degree d = 0..4, then i = d..0
EXPONENTS = np.array([(i, d - i) for d in range(5) for i in range(d, -1, -1)])

_EXP_I = np.ascontiguousarray(EXPONENTS[:, 0])
_EXP_J = np.ascontiguousarray(EXPONENTS[:, 1])


# ----------------------------------------------------------------------------------------------
# surfaces
@dataclass(frozen=True)
class PolarQuarticSurface:
    """Groove portion rho = P4(theta, z) about the axis (x_c, y_c) parallel to z (see module doc).

    ``theta_range_rad`` and ``z_range_m`` bound the fitted domain and ``support_*`` give its z
    extent in theta bins: the convex hull of the data, plus the medial rim band that the fit
    constrains (docs/patellofemoral.md); the surface is defined beyond, but only fitted inside.
    """

    name: str
    axis_point_m: tuple[float, float]
    theta_center_rad: float
    theta_scale_rad: float
    z_center_m: float
    z_scale_m: float
    coefficients_m: tuple[float, ...]
    theta_range_rad: tuple[float, float]
    z_range_m: tuple[float, float]
    support_theta_rad: tuple[float, ...]
    support_z_min_m: tuple[float, ...]
    support_z_max_m: tuple[float, ...]

    # -- the polynomial and its partial derivatives in (theta, z) -----------------------------
    @cached_property
    def kernel_parameters(self) -> np.ndarray:
        """(theta_0, theta_s, z_0, z_s, x_c, y_c, c_00 .. c_04) packed for the compiled kernels."""
        return np.array([self.theta_center_rad, self.theta_scale_rad, self.z_center_m, self.z_scale_m,
                         *self.axis_point_m, *self.coefficients_m], float)

    def profile(self, theta, z):
        """P, (P_theta, P_z), (P_tt, P_tz, P_zz) at arrays theta, z (SI)."""
        theta, z = np.broadcast_arrays(np.asarray(theta, float), np.asarray(z, float))
        out = _p4_many(self.kernel_parameters, theta.ravel(), z.ravel())
        P, Pt, Pz, Ptt, Ptz, Pzz = (v.reshape(theta.shape)[()] for v in out)
        return P, (Pt, Pz), (Ptt, Ptz, Pzz)

    # -- cylindrical coordinates --------------------------------------------------------------
    def coordinates(self, x):
        """(theta, z, rho) of points x (..., 3)."""
        x = np.asarray(x, float)
        dx, dy = x[..., 0] - self.axis_point_m[0], x[..., 1] - self.axis_point_m[1]
        return np.arctan2(-dy, dx), x[..., 2], np.hypot(dx, dy)

    # -- implicit form f = rho - P4(theta, z) -------------------------------------------------
    def value(self, x):
        theta, z, rho = self.coordinates(x)
        return rho - self.profile(theta, z)[0]

    def gradient(self, x):
        """grad f = grad rho - P_theta grad theta - P_z e_z, with grad rho = (dx, dy, 0)/rho and
        grad theta = (dy, -dx, 0)/rho^2."""
        x = np.asarray(x, float)
        dx, dy = x[..., 0] - self.axis_point_m[0], x[..., 1] - self.axis_point_m[1]
        rho2 = dx * dx + dy * dy
        rho = np.sqrt(rho2)
        _, (Pt, Pz), _ = self.profile(np.arctan2(-dy, dx), x[..., 2])
        return np.stack([dx / rho - Pt * dy / rho2, dy / rho + Pt * dx / rho2, -Pz], axis=-1)

    def hessian(self, x):
        """H = H_rho - P_theta H_theta - P_tt gt gt^T - P_tz (gt e_z^T + e_z gt^T) - P_zz e_z e_z^T."""
        x = np.asarray(x, float)
        dx, dy = x[..., 0] - self.axis_point_m[0], x[..., 1] - self.axis_point_m[1]
        rho2 = dx * dx + dy * dy
        rho = np.sqrt(rho2)
        _, (Pt, _), (Ptt, Ptz, Pzz) = self.profile(np.arctan2(-dy, dx), x[..., 2])
        r3, r4 = rho2 * rho, rho2 * rho2
        gt = np.stack([dy / rho2, -dx / rho2, np.zeros_like(dx)], axis=-1)
        H = np.zeros(x.shape + (3,))
        H[..., 0, 0] = dy * dy / r3 - Pt * (-2 * dx * dy / r4)
        H[..., 0, 1] = H[..., 1, 0] = -dx * dy / r3 - Pt * ((dx * dx - dy * dy) / r4)
        H[..., 1, 1] = dx * dx / r3 - Pt * (2 * dx * dy / r4)
        H -= Ptt[..., None, None] * gt[..., :, None] * gt[..., None, :]
        H[..., :, 2] -= Ptz[..., None] * gt
        H[..., 2, :] -= Ptz[..., None] * gt
        H[..., 2, 2] -= Pzz
        return H

    def principal_curvatures(self, x):
        """Principal curvatures k1 <= k2 (1/m, convex > 0) and unit directions (Goldman 2005:
        eigen-pairs of P H P / |grad f| on the tangent plane) at one point x (3,)."""
        return _principal_curvatures(self.gradient(x), self.hessian(x))

    # -- parametric form ----------------------------------------------------------------------
    def point(self, theta, z):
        """x(theta, z) = (x_c + P cos theta, y_c - P sin theta, z)."""
        theta, z = np.asarray(theta, float), np.asarray(z, float)
        P = self.profile(theta, z)[0]
        return np.stack([self.axis_point_m[0] + P * np.cos(theta), self.axis_point_m[1] - P * np.sin(theta), z], -1)

    def point_derivatives(self, theta, z):
        """x, x_u (..., 3, 2) and x_uu (..., 3, 2, 2) with u = (theta, z); e = (cos, -sin, 0),
        e' = de/dtheta, e'' = -e: x_t = P_t e + P e', x_z = P_z e + e_z, x_tt = P_tt e + 2 P_t e' - P e,
        x_tz = P_tz e + P_z e', x_zz = P_zz e."""
        theta, z = np.broadcast_arrays(np.asarray(theta, float), np.asarray(z, float))
        x, xu, xuu = _point_derivatives_many(self.kernel_parameters, theta.ravel(), z.ravel())
        sh = theta.shape
        return x.reshape(sh + (3,)), xu.reshape(sh + (3, 2)), xuu.reshape(sh + (3, 2, 2))

    def contains(self, theta, z, margin_m: float = 0.0):
        """True where (theta, z) lies in the fitted domain: theta in theta_range and z within the
        support's z extent (linear in theta between bin centres), widened by ``margin_m``."""
        theta, z = np.asarray(theta, float), np.asarray(z, float)
        t0, t1 = self.theta_range_rad
        lo = np.interp(theta, self.support_theta_rad, self.support_z_min_m)
        hi = np.interp(theta, self.support_theta_rad, self.support_z_max_m)
        return (theta >= t0) & (theta <= t1) & (z >= lo - margin_m) & (z <= hi + margin_m)


def _principal_curvatures(g, H):
    gn = np.linalg.norm(g)
    n = g / gn
    helper = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1)
    T = np.stack([t1, np.cross(n, t1)], axis=1)
    k, v = np.linalg.eigh(T.T @ H @ T / gn)
    d = T @ v
    return k, d[:, 0], d[:, 1]


@_jit
def _p4(par, theta, z):
    """P4 and its (theta, z) derivatives at one point; ``par`` = kernel_parameters."""
    s = (theta - par[0]) / par[1]
    w = (z - par[2]) / par[3]
    ps = (1.0, s, s * s, s ** 3.0, s ** 4.0)
    pw = (1.0, w, w * w, w ** 3.0, w ** 4.0)
    P = Ps = Pw = Pss = Psw = Pww = 0.0
    for t in range(_EXP_I.shape[0]):
        i, j, c = _EXP_I[t], _EXP_J[t], par[6 + t]
        P = P + c * ps[i] * pw[j]
        if i >= 1:
            Ps = Ps + c * i * ps[i - 1] * pw[j]
        if j >= 1:
            Pw = Pw + c * j * ps[i] * pw[j - 1]
        if i >= 2:
            Pss = Pss + c * i * (i - 1) * ps[i - 2] * pw[j]
        if i >= 1 and j >= 1:
            Psw = Psw + c * i * j * ps[i - 1] * pw[j - 1]
        if j >= 2:
            Pww = Pww + c * j * (j - 1) * ps[i] * pw[j - 2]
    a, b = 1.0 / par[1], 1.0 / par[3]
    return P, Ps * a, Pw * b, Pss * a * a, Psw * a * b, Pww * b * b


@_jit
def _p4_many(par, theta, z):
    n = theta.shape[0]
    out = np.empty((6, n))
    for k in range(n):
        out[0, k], out[1, k], out[2, k], out[3, k], out[4, k], out[5, k] = _p4(par, theta[k], z[k])
    return out[0], out[1], out[2], out[3], out[4], out[5]


@_jit
def point_derivatives_into(par, theta, z, x, xu, xuu):
    """x (3,), x_u (3, 2), x_uu (3, 2, 2) of the parametric groove at (theta, z), written in place."""
    P, Pt, Pz, Ptt, Ptz, Pzz = _p4(par, theta, z)
    c, sn = math.cos(theta), math.sin(theta)
    e0, e1 = c, -sn  # e = (cos, -sin, 0)
    d0, d1 = -sn, -c  # e' = de/dtheta
    x[0] = par[4] + P * c
    x[1] = par[5] - P * sn
    x[2] = z
    xu[0, 0] = Pt * e0 + P * d0
    xu[1, 0] = Pt * e1 + P * d1
    xu[2, 0] = 0.0
    xu[0, 1] = Pz * e0
    xu[1, 1] = Pz * e1
    xu[2, 1] = 1.0
    q = Ptt - P
    t2 = 2 * Pt
    xuu[0, 0, 0] = q * e0 + t2 * d0
    xuu[1, 0, 0] = q * e1 + t2 * d1
    xuu[0, 1, 0] = xuu[0, 0, 1] = Ptz * e0 + Pz * d0
    xuu[1, 1, 0] = xuu[1, 0, 1] = Ptz * e1 + Pz * d1
    xuu[0, 1, 1] = Pzz * e0
    xuu[1, 1, 1] = Pzz * e1
    xuu[2, 0, 0] = xuu[2, 0, 1] = xuu[2, 1, 0] = xuu[2, 1, 1] = 0.0


@_jit
def _point_derivatives_many(par, theta, z):
    n = theta.shape[0]
    x = np.empty((n, 3))
    xu = np.empty((n, 3, 2))
    xuu = np.empty((n, 3, 2, 2))
    for k in range(n):
        point_derivatives_into(par, theta[k], z[k], x[k], xu[k], xuu[k])
    return x, xu, xuu


@_jit
def cross3(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@_jit
def groove_curvatures(par, x):
    """Principal curvatures k1 <= k2 and directions of the implicit groove f = rho - P4 at x
    (PolarQuarticSurface.gradient/hessian and _principal_curvatures, as one kernel)."""
    s00, s01, s11, T = groove_shape(par, x)
    w0, w1, v00, v10, v01, v11 = eigh_2x2_kernel(s00, s01, s11)  # (numpy.linalg.eigh: lower triangle)
    k = np.empty(2)
    k[0], k[1] = w0, w1
    d1 = np.empty(3)
    d2 = np.empty(3)
    for i in range(3):
        d1[i] = T[i, 0] * v00 + T[i, 1] * v10
        d2[i] = T[i, 0] * v01 + T[i, 1] * v11
    return k, d1, d2


@_jit
def groove_shape(par, x):
    """The groove's second fundamental form at x on an orthonormal tangent basis T (3, 2) of its implicit
    normal (Goldman 2005: T^T H T / |grad f|, convex positive): returns (S00, S01, S11, T)."""
    dx, dy = x[0] - par[4], x[1] - par[5]
    rho2 = dx * dx + dy * dy
    rho = math.sqrt(rho2)
    _, Pt, Pz, Ptt, Ptz, Pzz = _p4(par, math.atan2(-dy, dx), x[2])
    g = (dx / rho - Pt * dy / rho2, dy / rho + Pt * dx / rho2, -Pz)
    r3, r4 = rho2 * rho, rho2 * rho2
    gt = (dy / rho2, -dx / rho2, 0.0)
    H = np.zeros((3, 3))
    H[0, 0] = dy * dy / r3 - Pt * (-2 * dx * dy / r4)
    H[0, 1] = H[1, 0] = -dx * dy / r3 - Pt * ((dx * dx - dy * dy) / r4)
    H[1, 1] = dx * dx / r3 - Pt * (2 * dx * dy / r4)
    for i in range(3):
        for j in range(3):
            H[i, j] -= Ptt * gt[i] * gt[j]
    for i in range(3):
        H[i, 2] -= Ptz * gt[i]
    for j in range(3):
        H[2, j] -= Ptz * gt[j]
    H[2, 2] -= Pzz
    gn = math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
    nn = (g[0] / gn, g[1] / gn, g[2] / gn)
    helper = (0.0, 0.0, 1.0) if abs(nn[2]) < 0.9 else (1.0, 0.0, 0.0)
    c1 = cross3(nn, helper)
    l1 = math.sqrt(c1[0] * c1[0] + c1[1] * c1[1] + c1[2] * c1[2])
    t1 = (c1[0] / l1, c1[1] / l1, c1[2] / l1)
    t2 = cross3(nn, t1)
    T = np.empty((3, 2))
    for i in range(3):
        T[i, 0] = t1[i]
        T[i, 1] = t2[i]
    S = np.empty((2, 2))  # T^T H T / |g|
    for a in range(2):
        for b in range(2):
            s = 0.0
            for i in range(3):
                hi = H[i, 0] * T[0, b] + H[i, 1] * T[1, b] + H[i, 2] * T[2, b]
                s += T[i, a] * hi
            S[a, b] = s / gn
    return S[0, 0], S[1, 0], S[1, 1], T
