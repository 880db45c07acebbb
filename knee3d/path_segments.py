"""A straight path segment, l = |p2 - p1|, with its gradient and Hessian, and the wrap-state codes.

The common ground of the path code (:mod:`knee3d.paths`) and of its wrap solvers
(:mod:`knee3d.wrap_cylinder`, :mod:`knee3d.wrap_ellipsoid`): a wrap segment that is not in contact
is a straight segment.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# compiled kernels: cached on disk (first use in a fresh checkout compiles them once); IEEE division
# semantics (inf/nan, as numpy) instead of Python's ZeroDivisionError
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

# a wrap segment's state in an evaluation: straight (not in contact), on its cylinder, on its ellipsoid
# (solved), on its ellipsoid but left by the warm Newton for the restart path (_ellipsoid_restart)
WRAP_STRAIGHT, WRAP_CYLINDER, WRAP_ELLIPSOID, WRAP_ELLIPSOID_RESTART = 0, 1, 2, 3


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
