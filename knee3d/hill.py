"""The isometric Hill-type musculotendon model (Zajac 1989; Millard 2012 or Thelen 2003 curves; linear
tendon): :class:`HillModel`, solved per muscle in a compiled kernel, for the musculotendon paths of
:mod:`knee3d.muscles`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from .errors import Knee3dError
from .muscle_curves import active_force_length_curve, bezier_value, bezier_values, fiber_force_length_curve
from .muscle_parameters import HillConstants, MuscleSet

_jit = numba.njit(cache=True, error_model="numpy", nogil=True)


class MuscleSolveError(Knee3dError, RuntimeError):
    """The isometric Hill equation did not converge."""


# ----------------------------------------------------------------------------------------------
# Hill-type musculotendon model, isometric (Zajac 1989; Millard 2012 or Thelen 2003 curves; linear tendon)

PASSIVE_ONSET_BLEND = 0.005  # half-width (in l/l0) of the C1 blend at the passive curve's onset


def passive_force_length(l_norm, shape, strain_at_one, blend=PASSIVE_ONSET_BLEND):
    """Thelen (2003) passive exponential f_PE = (exp(k z/eps0) - 1)/(exp(k) - 1) with z = l - 1 > 0;
    and its derivative. The slope jump of that curve at l = 1 (z = 0) stalls Newton's method at
    passive muscles sitting there, so z is replaced by the C1 blend z = (l - 1 + b)^2 / (4 b) for
    |l - 1| < b (b = 0.005; 0 below, l - 1 above): a change of at most 2e-5 F0 in force."""
    d = l_norm - 1.0
    b = blend
    z = np.where(d >= b, d, np.where(d <= -b, 0.0, (d + b) ** 2 / (4 * b)))
    dz = np.where(d >= b, 1.0, np.where(d <= -b, 0.0, (d + b) / (2 * b)))
    ex = np.exp(shape * z / strain_at_one)
    den = np.expm1(shape)
    f = (ex - 1.0) / den
    df = shape / strain_at_one * ex / den * dz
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


def check_activation(a) -> None:
    """Raise ValueError unless every activation lies in [0, 1]."""
    values = np.asarray(a, float).ravel().tolist()  # (a few values: Python's min/max beat numpy's reductions)
    if values and not (min(values) >= 0 and max(values) <= 1):
        raise ValueError("activation must lie in [0, 1]")


class HillModel:
    """Isometric musculotendon equilibrium of all muscles of a :class:`MuscleSet`, vectorized.

    Unknown: tendon force F_T. With c = eps0_T l_Ts / F0 (linear tendon, Zajac 1989; eps0_T the
    tendon strain at F0); l_T = l_Ts (1 + eps0_T F_T/F0); projected fibre length x = L_MT - l_T;
    constant-thickness pennation l_M = sqrt(w^2 + x^2), w = l0 sin(alpha0), cos(alpha) = x/l_M;
    fibre force F_M = F0 (a f_L(l_M/l0) + f_PE(l_M/l0)) with the curves of ``hill.curves``
    (Millard 2012 Bezier curves, knee3d.muscle_curves, or Thelen 2003). The isometric equation is
    f(F_T, L_MT, a) = F_T - F_M cos(alpha) = 0 (slack tendon, L_MT <= l_Ts: F_T = 0).
    """

    def __init__(self, muscle_set: MuscleSet):
        ms = muscle_set.muscles
        self.names = muscle_set.names
        h = self.hill = muscle_set.hill
        self.F0 = np.array([m.max_isometric_force for m in ms])
        self.l0 = np.array([m.optimal_fiber_length for m in ms])
        self.lts = np.array([m.tendon_slack_length for m in ms])
        self.alpha0 = np.array([m.pennation_angle_at_optimal for m in ms])
        self.width = self.l0 * np.sin(self.alpha0)
        self.passive_strain = np.array([h.passive_strain_at_one_norm_force if m.passive_strain_at_one_norm_force is None
                                        else m.passive_strain_at_one_norm_force for m in ms])
        self._curves = _curve_arrays(h, self.passive_strain)

    def active_range(self, fraction: float) -> tuple[float, float]:
        """The normalized fibre lengths (lo < 1 < hi) between which the active force-length factor is at
        least ``fraction`` (bisection on the ascending and descending limbs)."""
        def edge(a, b):
            fa = self.active_force_length(a)[0] - fraction
            for _ in range(80):
                m = 0.5 * (a + b)
                fm = self.active_force_length(m)[0] - fraction
                if (fm > 0) == (fa > 0):
                    a, fa = m, fm
                else:
                    b = m
            return 0.5 * (a + b)
        return edge(0.05, 1.0), edge(3.0, 1.0)

    def active_force_length(self, normalized_fiber_length, derivative: bool = False):
        """The active force-length factor f_L(l_M / l0) of the model's curves (0..1), elementwise; NaN
        for NaN (a slack musculotendon unit). With ``derivative``: (f_L, df_L/d(l_M/l0))."""
        ln = np.atleast_1d(np.asarray(normalized_fiber_length, float))
        out = np.full(ln.shape, np.nan)
        d = np.full(ln.shape, np.nan)
        ok = np.isfinite(ln)
        kind, consts, act, _ = self._curves
        if kind == MILLARD:
            xp, yp, e = act
            out[ok], d[ok], _ = bezier_values(xp, yp, *e, np.ascontiguousarray(ln[ok]))
        else:
            out[ok] = np.exp(-((ln[ok] - 1.0) ** 2) / consts[0])
            d[ok] = -2.0 * (ln[ok] - 1.0) / consts[0] * out[ok]
        return (out, d) if derivative else out

    def dforce_dactivation(self, solution: HillSolution) -> np.ndarray:
        """dF_T/da (N per unit activation) of each muscle at ``solution``, at fixed L_MT (implicit
        function theorem on f(F_T, L_MT, a) = F_T - F0 (a f_L + f_PE) cos(alpha) = 0):
        dF_T/da = F0 f_L(l_M/l0) cos(alpha) / (1 + c F'_x), and 1 / (1 + c F'_x) = 1 - c dF_T/dL_MT
        (c = eps0_T l_Ts / F0); 0 for a slack musculotendon unit."""
        ln = np.asarray(solution.normalized_fiber_length, float)
        out = np.zeros(ln.shape)
        taut = np.isfinite(ln)
        if not taut.any():
            return out
        F0, lts = np.asarray(self.F0, float), np.asarray(self.lts, float)
        c = float(self.hill.tendon_strain_at_one_norm_force) * lts / F0
        fl = self.active_force_length(ln[taut])
        cos = np.cos(np.asarray(solution.pennation_angle, float)[taut])
        out[taut] = F0[taut] * fl * cos * (1.0 - c[taut] * np.asarray(solution.dforce_dlength, float)[taut])
        return out

    def solve(self, length, activation, tol: float = 1e-10, max_iter: int = 100,
              strict: bool = True, check: bool = True) -> HillSolution:
        """Solve f(F_T, L_MT, a) = 0 for F_T for all muscles at once (safeguarded Newton).

        Bracket [0, F0 (L_MT/l_Ts - 1)/eps0_T] (f < 0 at the low end, > 0 at the high end, where the
        fibre is perpendicular); Newton steps outside the bracket are replaced by bisection.
        Converged when |f| <= tol F0. dF_T/dL_MT = F'_x / (1 + c F'_x) (implicit function theorem,
        F'_x = d(F_M cos alpha)/dx, c = eps0_T l_Ts/F0). ``strict``: raise MuscleSolveError naming
        the muscles that did not converge (else flag them in ``converged``).
        """
        L = np.asarray(length, float)
        a = np.asarray(activation, float)
        if check:  # (``check=False``: the caller checked the activation once, e.g. a problem's input)
            check_activation(a)
        # F0 and lts are read at every call (the muscle calibration changes them in place)
        F0, l0, lts, width = (np.asarray(v, float) for v in (self.F0, self.l0, self.lts, self.width))
        if L.shape != F0.shape:
            L = np.broadcast_to(L, F0.shape)
        if a.shape != F0.shape:
            a = np.broadcast_to(a, F0.shape)
        kind, consts, act, pas = self._curves
        out = _hill_solve_kernel(L, a, F0, l0, lts, width, float(self.hill.tendon_strain_at_one_norm_force), kind,
                                 consts, self.passive_strain, act[0], act[1], act[2], pas[0], pas[1], pas[2],
                                 float(tol), int(max_iter))
        F, dFdL, lm, alpha, lt, ln, r, converged, it = out
        if strict and not np.all(converged):
            bad = [n for n, ok in zip(self.names, converged) if not ok]
            raise MuscleSolveError(f"isometric Hill equation did not converge for {bad} "
                                   f"(|f| = {np.abs(r)[~converged]} N)")
        return HillSolution(tendon_force=F, dforce_dlength=dFdL, fiber_length=lm, pennation_angle=alpha,
                            tendon_length=lt, normalized_fiber_length=ln, converged=converged, iterations=int(it))


    def kernel_parameters(self, tol: float = 1e-10, max_iter: int = 100) -> "HillParameters":
        """The constants :func:`hill_into` reads (taken now: a changed model needs new ones)."""
        kind, consts, act, pas = self._curves
        F0, l0, lts, width = (np.asarray(v, float) for v in (self.F0, self.l0, self.lts, self.width))
        n = F0.size
        return HillParameters(F0, l0, lts, width, float(self.hill.tendon_strain_at_one_norm_force), int(kind), consts,
                              np.asarray(self.passive_strain, float), act[0], act[1], act[2], pas[0], pas[1], pas[2],
                              float(tol), int(max_iter), np.zeros(n), np.zeros(n))


THELEN, MILLARD = 0, 1


def _ends(curve) -> np.ndarray:
    return np.array([curve.x_start, curve.x_end, curve.y_start, curve.y_end, curve.slope_start, curve.slope_end])


def _curve_arrays(h: HillConstants, passive_strain: np.ndarray):
    """The curve data the kernels read: (kind, Thelen constants, active (xp, yp, ends), passive
    (xp, yp, ends) stacked per muscle); the Bezier arrays are 1-section dummies for Thelen."""
    consts = np.array([h.active_force_length_width, h.passive_force_shape, PASSIVE_ONSET_BLEND,
                       math.expm1(h.passive_force_shape)])
    if h.curves == "thelen2003":
        d = np.zeros((1, 6))
        n = passive_strain.size
        return THELEN, consts, (d, d, np.zeros(6)), (np.zeros((n, 1, 6)), np.zeros((n, 1, 6)), np.zeros((n, 6)))
    act = active_force_length_curve(h.active_min_norm_fiber_length, h.active_transition_norm_fiber_length,
                                    h.active_max_norm_fiber_length, h.active_shallow_ascending_slope,
                                    h.active_minimum_value)
    pas = [fiber_force_length_curve(0.0, float(e)) for e in passive_strain]
    return (MILLARD, consts, (np.ascontiguousarray(act.x_points), np.ascontiguousarray(act.y_points), _ends(act)),
            (np.stack([c.x_points for c in pas]), np.stack([c.y_points for c in pas]), np.stack([_ends(c) for c in pas])))


@_jit
def _fiber_force_scalar(x, a, F0, l0, w, kind, consts, pe_strain, axp, ayp, aend, pxp, pyp, pend):
    """F_M cos(alpha) and its x-derivative for one muscle (the expressions of the class docstring)."""
    lm = math.sqrt(w * w + x * x)
    ln = lm / l0
    if kind == MILLARD:
        fl, dfl, _ = bezier_value(axp, ayp, aend[0], aend[1], aend[2], aend[3], aend[4], aend[5], ln)
        fp, dfp, _ = bezier_value(pxp, pyp, pend[0], pend[1], pend[2], pend[3], pend[4], pend[5], ln)
    else:
        fl_width, pe_shape, b, pe_den = consts[0], consts[1], consts[2], consts[3]
        dl = ln - 1.0
        fl = math.exp(-(dl * dl) / fl_width)
        dfl = -2.0 * dl / fl_width * fl
        if dl >= b:
            zz, dz = dl, 1.0
        elif dl <= -b:
            zz, dz = 0.0, 0.0
        else:
            zz, dz = (dl + b) * (dl + b) / (4 * b), (dl + b) / (2 * b)
        ex = math.exp(pe_shape * zz / pe_strain)
        fp = (ex - 1.0) / pe_den
        dfp = pe_shape / pe_strain * ex / pe_den * dz
    fn = a * fl + fp
    dfn = a * dfl + dfp
    cos = x / lm
    F = F0 * fn * cos
    dF = F0 * (dfn * cos * cos / l0 + fn * (w * w) / lm ** 3.0)
    return F, dF


@_jit
def _hill_solve_kernel(L, act, F0, l0, lts, width, eps, kind, consts, pe_strain, axp, ayp, aend, pxp, pyp, pend,
                       tol, max_iter):
    """The safeguarded Newton of :meth:`HillModel.solve`, muscle by muscle; the reported iteration
    count is the largest over the muscles (1 if all are slack, ``max_iter`` if one never does)."""
    n = L.shape[0]
    F_out = np.empty(n)
    dF_out = np.empty(n)
    lm_out = np.empty(n)
    alpha_out = np.empty(n)
    lt_out = np.empty(n)
    ln_out = np.empty(n)
    r_out = np.empty(n)
    conv = np.empty(n, dtype=np.bool_)
    it_all = 1
    for m in range(n):
        c = eps * lts[m] / F0[m]
        slack = L[m] <= lts[m]
        lo = 0.0
        hi = 0.0 if slack else (L[m] - lts[m]) / c
        F = 0.0 if slack else 0.5 * hi
        # start from the rigid-tendon estimate when it lies inside the bracket
        Fr, _ = _fiber_force_scalar(max(L[m] - lts[m], 0.0), act[m], F0[m], l0[m], width[m], kind, consts,
                                    pe_strain[m], axp, ayp, aend, pxp[m], pyp[m], pend[m])
        if Fr > lo and Fr < hi:
            F = Fr
        k = 1
        if not slack:
            k = max_iter
            for it in range(1, max_iter + 1):
                x = L[m] - lts[m] - c * F
                Fa, dFa = _fiber_force_scalar(x, act[m], F0[m], l0[m], width[m], kind, consts, pe_strain[m], axp,
                                              ayp, aend, pxp[m], pyp[m], pend[m])
                r = F - Fa
                if abs(r) <= tol * F0[m]:
                    k = it
                    break
                if r < 0:
                    lo = F
                if r > 0:
                    hi = F
                dr = 1.0 + c * dFa
                Fn = F - r / dr
                if not np.isfinite(Fn) or Fn <= lo or Fn >= hi or dr <= 0:
                    Fn = 0.5 * (lo + hi)
                F = Fn
        it_all = max(it_all, k)
        x = L[m] - lts[m] - c * F
        Fa, dFa = _fiber_force_scalar(x, act[m], F0[m], l0[m], width[m], kind, consts, pe_strain[m], axp, ayp, aend,
                                      pxp[m], pyp[m], pend[m])
        r = F - Fa
        r_out[m] = r
        conv[m] = slack or abs(r) <= tol * F0[m]
        dr = 1.0 + c * dFa
        lm = math.sqrt(width[m] * width[m] + x * x)
        if slack:
            F_out[m], dF_out[m] = 0.0, 0.0
            lm_out[m], alpha_out[m], ln_out[m] = np.nan, np.nan, np.nan
            lt_out[m] = L[m]
        else:
            F_out[m] = F
            dF_out[m] = dFa / dr
            lm_out[m] = lm
            alpha_out[m] = math.atan2(width[m], x)
            lt_out[m] = lts[m] * (1 + eps * F / F0[m])
            ln_out[m] = lm / l0[m]
    return F_out, dF_out, lm_out, alpha_out, lt_out, ln_out, r_out, conv, it_all


class HillParameters(NamedTuple):
    """What :func:`hill_into` reads (the arrays of :meth:`HillModel.solve`) and its two outputs."""

    F0: np.ndarray
    l0: np.ndarray
    lts: np.ndarray
    width: np.ndarray
    tendon_strain: float
    kind: int
    consts: np.ndarray
    passive_strain: np.ndarray
    axp: np.ndarray
    ayp: np.ndarray
    aend: np.ndarray
    pxp: np.ndarray
    pyp: np.ndarray
    pend: np.ndarray
    tol: float
    max_iter: int
    tendon_force: np.ndarray  # (n,) N, written by the kernel
    dforce_dlength: np.ndarray  # (n,) N/m, written by the kernel


@_jit
def hill_into(h, L, act):
    """:meth:`HillModel.solve` in compiled code: F_T and dF_T/dL_MT into ``h.tendon_force``,
    ``h.dforce_dlength``. Returns True when every muscle converged (else the caller solves with
    :meth:`HillModel.solve`, which names the muscles)."""
    F, dF, lm, alpha, lt, ln, r, conv, it = _hill_solve_kernel(L, act, h.F0, h.l0, h.lts, h.width, h.tendon_strain,
                                                              h.kind, h.consts, h.passive_strain, h.axp, h.ayp,
                                                              h.aend, h.pxp, h.pyp, h.pend, h.tol, h.max_iter)
    h.tendon_force[:] = F
    h.dforce_dlength[:] = dF
    return conv.all()
