"""Normalized muscle curves of OpenSim's Millard2012EquilibriumMuscle (segmented quintic Beziers).

Source: Millard M, Uchida T, Seth A, Delp SL (2013) Flexing computational muscle: modeling and
simulation of musculotendon dynamics. J Biomech Eng 135:021005; the construction is the one of
OpenSim 4.x (``SmoothSegmentedFunctionFactory``, ``SegmentedQuinticBezierToolkit``,
``ActiveForceLengthCurve``, ``FiberForceLengthCurve``, ``TendonForceLengthCurve``), re-implemented
here from the equations and checked against OpenSim 4.6 (``tests/data/millard_curves_opensim.csv``,
made by ``docs/scripts/sample_opensim_millard_curves.py``).

A curve is n sections k, each a quintic Bezier in a parameter u in [0, 1]:
x(u) = sum_i B_i(u) X_ki, y(u) = sum_i B_i(u) Y_ki, B_i = C(5, i) u^i (1 - u)^(5-i).
y(x) is found by solving x(u) = x (x(u) is strictly increasing on every section), then
dy/dx = y'(u)/x'(u), d2y/dx2 = (y''x' - y'x'')/x'^3. Outside [x_start, x_end] the curve is
the straight line through the end value with the end slope (as OpenSim's SmoothSegmentedFunction).

Every section is a "corner" between (x0, y0) with slope s0 and (x1, y1) with slope s1: with the
tangent lines' intersection (xC, yC) (midpoint x if |s0 - s1| <= sqrt(eps)) and c = 0.1 + 0.8
curviness, the control points are P0 = (x0, y0), P1 = P2 = P0 + c (C - P0), P3 = P4 = Q + c (C - Q)
and P5 = Q = (x1, y1). So the sections join with equal value and slope, and d2y/dx2 = 0 at
every joint (the curve is C2).

Active force length (5 sections, curviness 1 -> c = 0.9), with x0 = min_norm_active_fiber_length,
x1 = transition_norm_fiber_length, x2 = 1, x3 = max_norm_active_fiber_length, s = shallow slope,
d = 0.05 x2: shoulder xs = x2 - d, y1 = 1 - s (xs - x1); joints (x0, ymin, 0),
(x0 + (x1 - x0)/2, y1/2, 1.25 y1/(x1 - x0)), (x1 + (xs - x1)/2, (1 + y1)/2, s), (x2, 1, 0),
(x2 + d + (x3 - x2 - d)/2, 1/2, -1/(x3 - x2 - 2d)), (x3, ymin, 0); flat (slope 0) at ymin
outside [x0, x3]. ``minimum_value`` ymin only moves the two end points (the interior joints
are placed as for ymin = 0). OpenSim defaults: x0 = 0.47 - 0.0259 = 0.4441, x1 = 0.73,
x3 = 1.8123, s = 0.8616, ymin = 0.1.

Fiber (passive) force length (2 sections), strains e0 (zero force), e1 (one normalized force):
xZ = 1 + e0, xI = 1 + e1, dx = min(0.1/kIso, 0.1 (xI - xZ)), xL = xZ + dx,
yL = kLow dx/2; corners (xZ, 0, 0) -> (xL, yL, kLow) -> (xI, 1, kIso); 0 below xZ, the line
1 + kIso (x - xI) above xI. OpenSim defaults: e0 = 0, e1 = 0.7, and (all three computed when
not given) kLow = 0.2, kIso = 2/(e1 - e0), curviness 0.75.

Tendon force length (2 sections), strain e at one normalized force: xI = 1 + e, toe end
(xT, fT) with xT = xI + (fT - 1)/kIso, foot xF = 1 + (xT - 1)/10, mid-toe (xM, fT/2) on the
linear part, sM = (fT/2)/(xM - xF), control (xF + (xM - xF)/2, sM (xM - xF)/2); corners
(1, 0, 0) -> control (slope sM) -> (xT, fT, kIso); domain [1, xT]. OpenSim defaults
e = 0.049, kIso = 1.375/e, fT = 2/3, curviness 0.5.

Lenhart et al. (2015) (``lenhart2015.osim``): every muscle has minimum_value = 0; the Kim (1998)
muscles RF, VMED, VINT, VLAT, GASLAT, GASMED have strain_at_one_norm_force = 2, the others the
default 0.7; the tendon curve is the default. These properties are data: the muscle TOML files carry
them (``[hill]`` and per-muscle ``passive_strain_at_one_norm_force``).

:func:`bezier_value` is the numba scalar kernel (plain arrays and floats, callable from other
njit code; ``BezierCurve.kernel_args`` gives its first eight arguments).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .errors import ParameterError

# cached on disk like the other kernels; IEEE division semantics (inf/nan) instead of exceptions
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

_ROOT_EPS = math.sqrt(float(np.finfo(float).eps))
_U_TOL = 1e-15  # |du| at which the Newton/bisection solve of x(u) = x stops (u in [0, 1])
_MAX_ITER = 100  # bisection alone reaches _U_TOL in ~50 halvings


# ----------------------------------------------------------------------------------------------
# kernels

@_jit
def _bezier_d0_d1(p, k, u):
    """Value and du-derivative of the quintic Bezier with control points p[k, 0:6]."""
    t = 1.0 - u
    u2 = u * u
    t2 = t * t
    v = (t2 * t2 * t * p[k, 0] + 5.0 * u * t2 * t2 * p[k, 1] + 10.0 * u2 * t2 * t * p[k, 2]
         + 10.0 * u2 * u * t2 * p[k, 3] + 5.0 * u2 * u2 * t * p[k, 4] + u2 * u2 * u * p[k, 5])
    d = 5.0 * (t2 * t2 * (p[k, 1] - p[k, 0]) + 4.0 * u * t2 * t * (p[k, 2] - p[k, 1])
               + 6.0 * u2 * t2 * (p[k, 3] - p[k, 2]) + 4.0 * u2 * u * t * (p[k, 4] - p[k, 3])
               + u2 * u2 * (p[k, 5] - p[k, 4]))
    return v, d


@_jit
def _bezier_d2(p, k, u):
    """Second du-derivative of the quintic Bezier with control points p[k, 0:6]."""
    t = 1.0 - u
    return 20.0 * (t * t * t * (p[k, 2] - 2.0 * p[k, 1] + p[k, 0])
                   + 3.0 * u * t * t * (p[k, 3] - 2.0 * p[k, 2] + p[k, 1])
                   + 3.0 * u * u * t * (p[k, 4] - 2.0 * p[k, 3] + p[k, 2])
                   + u * u * u * (p[k, 5] - 2.0 * p[k, 4] + p[k, 3]))


@_jit
def bezier_value(xp, yp, x_start, x_end, y_start, y_end, slope_start, slope_end, x):
    """(y, dy/dx, d2y/dx2) of a segmented quintic Bezier curve at x (scalar kernel).

    xp, yp: (n_sections, 6) control points; [x_start, x_end] the Bezier domain, outside it the
    line through (x_start, y_start) with slope_start, or (x_end, y_end) with slope_end (d2 = 0).
    Section k holds xp[k, 0] <= x < xp[k, 5] (the last one also x = x_end, as OpenSim). x(u) = x
    is solved by Newton's method inside the bracket [0, 1] that the sign of x(u) - x keeps
    shrinking; a step leaving the bracket is replaced by bisection. NaN x gives NaN.
    """
    if x != x:
        return np.nan, np.nan, np.nan
    if x < x_start:
        return y_start + slope_start * (x - x_start), slope_start, 0.0
    if x > x_end:
        return y_end + slope_end * (x - x_end), slope_end, 0.0
    n = xp.shape[0]
    k = n - 1
    for i in range(n):
        if x < xp[i, 5]:
            k = i
            break
    x0 = xp[k, 0]
    x5 = xp[k, 5]
    u = (x - x0) / (x5 - x0)
    u = min(max(u, 0.0), 1.0)
    lo = 0.0
    hi = 1.0
    for _ in range(_MAX_ITER):
        xv, dx = _bezier_d0_d1(xp, k, u)
        f = xv - x
        if f == 0.0:
            break
        if f < 0.0:
            lo = u
        else:
            hi = u
        un = u - f / dx
        if not (un > lo and un < hi):
            un = 0.5 * (lo + hi)
        if abs(un - u) <= _U_TOL:
            u = un
            break
        u = un
    y, dy = _bezier_d0_d1(yp, k, u)
    _, dx = _bezier_d0_d1(xp, k, u)
    ddx = _bezier_d2(xp, k, u)
    ddy = _bezier_d2(yp, k, u)
    return y, dy / dx, (ddy * dx - dy * ddx) / (dx * dx * dx)


@_jit
def bezier_values(xp, yp, x_start, x_end, y_start, y_end, slope_start, slope_end, x):
    """:func:`bezier_value` on every element of the 1-D array x: three arrays (y, dy/dx, d2y/dx2)."""
    m = x.shape[0]
    y = np.empty(m)
    d1 = np.empty(m)
    d2 = np.empty(m)
    for j in range(m):
        y[j], d1[j], d2[j] = bezier_value(xp, yp, x_start, x_end, y_start, y_end, slope_start, slope_end,
                                          x[j])
    return y, d1, d2


# ----------------------------------------------------------------------------------------------
# curve object

@dataclass(frozen=True, eq=False)
class BezierCurve:
    """A segmented quintic Bezier curve y(x) with linear extrapolation (OpenSim SmoothSegmentedFunction).

    ``x_points``, ``y_points``: (n_sections, 6) control points (read-only copies); the Bezier
    domain is [x_start, x_end] = [x_points[0, 0], x_points[-1, 5]]; below it y = y_start +
    slope_start (x - x_start), above it y = y_end + slope_end (x - x_end).
    """

    x_points: np.ndarray
    y_points: np.ndarray
    x_start: float
    x_end: float
    y_start: float
    y_end: float
    slope_start: float
    slope_end: float
    name: str = ""

    def __post_init__(self):
        xp = np.array(self.x_points, dtype=float)
        yp = np.array(self.y_points, dtype=float)
        where = f"BezierCurve {self.name!r}"
        if xp.ndim != 2 or xp.shape[1] != 6 or xp.shape[0] < 1 or yp.shape != xp.shape:
            raise ParameterError(f"{where}: x_points and y_points must both have shape (n_sections, 6), "
                                 f"got {xp.shape} and {yp.shape}")
        if not (np.all(np.isfinite(xp)) and np.all(np.isfinite(yp))):
            raise ParameterError(f"{where}: control points must be finite")
        for field in ("x_start", "x_end", "y_start", "y_end", "slope_start", "slope_end"):
            v = float(getattr(self, field))
            if not math.isfinite(v):
                raise ParameterError(f"{where}: {field} must be finite, got {v}")
            object.__setattr__(self, field, v)
        # x(u) must be strictly increasing on every section (the solve of x(u) = x relies on it):
        # non-decreasing control abscissae with a rising first and last leg suffice
        if np.any(np.diff(xp, axis=1) < 0) or np.any(xp[:, 1] <= xp[:, 0]) or np.any(xp[:, 5] <= xp[:, 4]):
            raise ParameterError(f"{where}: x_points must be non-decreasing in every section with "
                                 f"x1 > x0 and x5 > x4 (x(u) strictly increasing)")
        if np.any(xp[1:, 0] != xp[:-1, 5]) or np.any(yp[1:, 0] != yp[:-1, 5]):
            raise ParameterError(f"{where}: consecutive sections must share their end points")
        if self.x_start != xp[0, 0] or self.x_end != xp[-1, 5]:
            raise ParameterError(f"{where}: x_start/x_end must be the first/last control abscissae "
                                 f"({xp[0, 0]}, {xp[-1, 5]}), got ({self.x_start}, {self.x_end})")
        xp.flags.writeable = False
        yp.flags.writeable = False
        object.__setattr__(self, "x_points", xp)
        object.__setattr__(self, "y_points", yp)

    @property
    def n_sections(self) -> int:
        return self.x_points.shape[0]

    @property
    def joints(self) -> np.ndarray:
        """Abscissae of the section ends, x_start ... x_end, (n_sections + 1,)."""
        return np.concatenate([self.x_points[:, 0], self.x_points[-1:, 5]])

    def kernel_args(self) -> tuple:
        """(xp, yp, x_start, x_end, y_start, y_end, slope_start, slope_end): the first eight
        arguments of :func:`bezier_value` (for njit callers)."""
        return (self.x_points, self.y_points, self.x_start, self.x_end, self.y_start, self.y_end,
                self.slope_start, self.slope_end)

    def value_d2(self, x):
        """(y, dy/dx, d2y/dx2) at x (float or array; arrays keep their shape)."""
        xa = np.asarray(x, dtype=float)
        y, d1, d2 = bezier_values(*self.kernel_args(), np.ascontiguousarray(xa.ravel()))
        if xa.ndim == 0:
            return float(y[0]), float(d1[0]), float(d2[0])
        return y.reshape(xa.shape), d1.reshape(xa.shape), d2.reshape(xa.shape)

    def value(self, x):
        """(y, dy/dx) at x (float or array)."""
        y, d1, _ = self.value_d2(x)
        return y, d1

    def __call__(self, x):
        """y at x."""
        return self.value_d2(x)[0]


# ----------------------------------------------------------------------------------------------
# construction (SmoothSegmentedFunctionFactory)

def _scale_curviness(curviness: float) -> float:
    """OpenSim maps the user curviness in [0, 1] to the control-point fraction c = 0.1 + 0.8 curviness."""
    return 0.1 + 0.8 * curviness


def _corner(x0, y0, s0, x1, y1, s1, c, where):
    """Control points (x (6,), y (6,)) of the corner from (x0, y0) slope s0 to (x1, y1) slope s1."""
    if abs(s0 - s1) > _ROOT_EPS:
        xc = (y1 - y0 - x1 * s1 + x0 * s0) / (s0 - s1)
    else:
        xc = 0.5 * (x0 + x1)
    yc = (xc - x1) * s1 + y1
    # the tangent-line intersection must form a "C" corner with the two points (else an S curve)
    a = (xc - x0) ** 2 + (yc - y0) ** 2
    b = (xc - x1) ** 2 + (yc - y1) ** 2
    chord = (x1 - x0) ** 2 + (y1 - y0) ** 2
    if not (chord > a and chord > b and x0 < xc < x1):
        raise ParameterError(f"{where}: the corner from ({x0:.6g}, {y0:.6g}, slope {s0:.6g}) to "
                             f"({x1:.6g}, {y1:.6g}, slope {s1:.6g}) is not C-shaped; check the curve "
                             f"parameters")
    xm0, ym0 = x0 + c * (xc - x0), y0 + c * (yc - y0)
    xm1, ym1 = x1 + c * (xc - x1), y1 + c * (yc - y1)
    return (np.array([x0, xm0, xm0, xm1, xm1, x1]), np.array([y0, ym0, ym0, ym1, ym1, y1]))


def _curve(corners, c, ends, name):
    """BezierCurve from a list of joints (x, y, slope) joined by corners of fraction c."""
    pts = [_corner(*corners[i], *corners[i + 1], c, name) for i in range(len(corners) - 1)]
    xp = np.array([p[0] for p in pts])
    yp = np.array([p[1] for p in pts])
    y_start, y_end, s_start, s_end = ends
    return BezierCurve(xp, yp, float(xp[0, 0]), float(xp[-1, 5]), y_start, y_end, s_start, s_end, name)


def _number(where: str, name: str, value) -> float:
    """value as a finite float, else a ParameterError naming the argument."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{where}: {name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ParameterError(f"{where}: {name} must be finite, got {v}")
    return v


def active_force_length_curve(min_norm_active_fiber_length: float = 0.4441,
                              transition_norm_fiber_length: float = 0.73,
                              max_norm_active_fiber_length: float = 1.8123,
                              shallow_ascending_slope: float = 0.8616,
                              minimum_value: float = 0.1,
                              name: str = "ActiveForceLengthCurve") -> BezierCurve:
    """OpenSim's ActiveForceLengthCurve (5 corners, curviness 1; module docstring). Defaults are
    OpenSim's; Lenhart 2015 uses minimum_value = 0. Raises ParameterError naming the argument
    (OpenSim's checks: 0 <= x0, x0 < x1 < 1 < x3 by more than sqrt(eps), 0 <= minimum_value < 1,
    0 <= shallow_ascending_slope < (1 - minimum_value)/(1 - x1))."""
    where = "active_force_length_curve"
    x0 = _number(where, "min_norm_active_fiber_length", min_norm_active_fiber_length)
    x1 = _number(where, "transition_norm_fiber_length", transition_norm_fiber_length)
    x3 = _number(where, "max_norm_active_fiber_length", max_norm_active_fiber_length)
    s = _number(where, "shallow_ascending_slope", shallow_ascending_slope)
    ymin = _number(where, "minimum_value", minimum_value)
    x2 = 1.0
    if not x0 >= 0.0:
        raise ParameterError(f"{where}: min_norm_active_fiber_length must be >= 0, got {x0}")
    if not x1 > x0 + _ROOT_EPS:
        raise ParameterError(f"{where}: transition_norm_fiber_length must exceed "
                             f"min_norm_active_fiber_length ({x0}), got {x1}")
    if not x2 > x1 + _ROOT_EPS:
        raise ParameterError(f"{where}: transition_norm_fiber_length must be < 1 (the optimal length), got {x1}")
    if not x3 > x2 + _ROOT_EPS:
        raise ParameterError(f"{where}: max_norm_active_fiber_length must be > 1, got {x3}")
    if not 0.0 <= ymin < 1.0:
        raise ParameterError(f"{where}: minimum_value must lie in [0, 1), got {ymin}")
    s_max = (1.0 - ymin) / (x2 - x1)
    if not 0.0 <= s < s_max:
        raise ParameterError(f"{where}: shallow_ascending_slope must lie in [0, {s_max:.6g}), got {s}")
    c = _scale_curviness(1.0)
    d = 0.05 * x2  # half-width of the plateau shoulder (wider than the sarcomere's 0.0259, Winters 2011)
    xs = x2 - d
    y1 = 1.0 - s * (xs - x1)
    joints = [(x0, ymin, 0.0),
              (x0 + 0.5 * (x1 - x0), 0.5 * y1, 1.25 * y1 / (x1 - x0)),
              (x1 + 0.5 * (xs - x1), y1 + 0.5 * (1.0 - y1), s),
              (x2, 1.0, 0.0),
              ((x2 + d) + 0.5 * (x3 - (x2 + d)), 0.5, -1.0 / ((x3 - d) - (x2 + d))),
              (x3, ymin, 0.0)]
    return _curve(joints, c, (ymin, ymin, 0.0, 0.0), name)


def fiber_force_length_curve(strain_at_zero_force: float = 0.0, strain_at_one_norm_force: float = 0.7,
                             stiffness_at_low_force: float | None = None,
                             stiffness_at_one_norm_force: float | None = None,
                             curviness: float | None = None,
                             name: str = "FiberForceLengthCurve") -> BezierCurve:
    """OpenSim's FiberForceLengthCurve (passive fibre force; 2 corners; module docstring).

    None takes OpenSim's computed default: stiffness_at_low_force 0.2, stiffness_at_one_norm_force
    2/(e1 - e0), curviness 0.75 (OpenSim requires the three to be all set or all empty; they are
    independent constants, so each None is filled on its own here). Lenhart 2015 uses e1 = 2 for
    RF, the vasti and the gastrocnemii. Raises ParameterError naming the argument (OpenSim's checks:
    e1 > e0, kIso > 1/(e1 - e0), 0 < kLow < 1/(e1 - e0), curviness in [0, 1]; here also e0 > -1
    and e1 > 0)."""
    where = "fiber_force_length_curve"
    e0 = _number(where, "strain_at_zero_force", strain_at_zero_force)
    e1 = _number(where, "strain_at_one_norm_force", strain_at_one_norm_force)
    if not e0 > -1.0:
        raise ParameterError(f"{where}: strain_at_zero_force must be > -1, got {e0}")
    if not e1 > 0.0:
        raise ParameterError(f"{where}: strain_at_one_norm_force must be > 0, got {e1}")
    if not e1 > e0:
        raise ParameterError(f"{where}: strain_at_one_norm_force must exceed strain_at_zero_force ({e0}), "
                             f"got {e1}")
    k_low = 0.2 if stiffness_at_low_force is None else _number(where, "stiffness_at_low_force",
                                                                 stiffness_at_low_force)
    k_iso = (2.0 / (e1 - e0) if stiffness_at_one_norm_force is None
             else _number(where, "stiffness_at_one_norm_force", stiffness_at_one_norm_force))
    cv = 0.75 if curviness is None else _number(where, "curviness", curviness)
    if not k_iso > 1.0 / (e1 - e0):
        raise ParameterError(f"{where}: stiffness_at_one_norm_force must be > 1/(e1 - e0) = "
                             f"{1.0 / (e1 - e0):.6g}, got {k_iso}")
    if not 0.0 < k_low < 1.0 / (e1 - e0):
        raise ParameterError(f"{where}: stiffness_at_low_force must lie in (0, {1.0 / (e1 - e0):.6g}), "
                             f"got {k_low}")
    if not 0.0 <= cv <= 1.0:
        raise ParameterError(f"{where}: curviness must lie in [0, 1], got {cv}")
    x_zero = 1.0 + e0
    x_iso = 1.0 + e1
    dx = min(0.1 * (1.0 / k_iso), 0.1 * (x_iso - x_zero))
    x_low = x_zero + dx
    x_foot = x_zero + 0.5 * (x_low - x_zero)
    y_low = k_low * (x_low - x_foot)
    joints = [(x_zero, 0.0, 0.0), (x_low, y_low, k_low), (x_iso, 1.0, k_iso)]
    return _curve(joints, _scale_curviness(cv), (0.0, 1.0, 0.0, k_iso), name)


def tendon_force_length_curve(strain_at_one_norm_force: float = 0.049,
                              stiffness_at_one_norm_force: float | None = None,
                              norm_force_at_toe_end: float | None = None,
                              curviness: float | None = None,
                              name: str = "TendonForceLengthCurve") -> BezierCurve:
    """OpenSim's TendonForceLengthCurve (2 corners, then linear; module docstring).

    None takes OpenSim's default: stiffness_at_one_norm_force 1.375/e, norm_force_at_toe_end 2/3,
    curviness 0.5. Raises ParameterError naming the argument (e > 0, kIso > 1/e,
    0 < norm_force_at_toe_end < 1, curviness in [0, 1])."""
    where = "tendon_force_length_curve"
    e = _number(where, "strain_at_one_norm_force", strain_at_one_norm_force)
    if not e > 0.0:
        raise ParameterError(f"{where}: strain_at_one_norm_force must be > 0, got {e}")
    k_iso = (1.375 / e if stiffness_at_one_norm_force is None
             else _number(where, "stiffness_at_one_norm_force", stiffness_at_one_norm_force))
    f_toe = 2.0 / 3.0 if norm_force_at_toe_end is None else _number(where, "norm_force_at_toe_end",
                                                                    norm_force_at_toe_end)
    cv = 0.5 if curviness is None else _number(where, "curviness", curviness)
    if not k_iso > 1.0 / e:
        raise ParameterError(f"{where}: stiffness_at_one_norm_force must be > 1/e = {1.0 / e:.6g}, got {k_iso}")
    if not 0.0 < f_toe < 1.0:
        raise ParameterError(f"{where}: norm_force_at_toe_end must lie in (0, 1), got {f_toe}")
    if not 0.0 <= cv <= 1.0:
        raise ParameterError(f"{where}: curviness must lie in [0, 1], got {cv}")
    x_iso = 1.0 + e
    x_toe = (f_toe - 1.0) / k_iso + x_iso
    x_foot = 1.0 + (x_toe - 1.0) / 10.0
    y_mid = 0.5 * f_toe
    x_mid = (y_mid - 1.0) / k_iso + x_iso
    s_mid = y_mid / (x_mid - x_foot)
    x_ctrl = x_foot + 0.5 * (x_mid - x_foot)
    y_ctrl = s_mid * (x_ctrl - x_foot)
    joints = [(1.0, 0.0, 0.0), (x_ctrl, y_ctrl, s_mid), (x_toe, f_toe, k_iso)]
    return _curve(joints, _scale_curviness(cv), (0.0, f_toe, 0.0, k_iso), name)

