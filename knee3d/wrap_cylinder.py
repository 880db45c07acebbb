"""Cylinder wrapping: the shortest path around a cylinder (tangent line + geodesic helix + tangent
line), its length and exact gradient and Hessian in the cylinder's frame (docs/muscles.md; see
:mod:`knee3d.paths`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .path_segments import _straight_kernel

# compiled kernels: cached on disk (first use in a fresh checkout compiles them once); IEEE division
# semantics (inf/nan, as numpy) instead of Python's ZeroDivisionError
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)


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
