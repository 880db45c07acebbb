"""Muscle calibration as Kim (1998) did it: maximum isometric force scales and tendon slack lengths
chosen so that the maximum isometric torque-angle curves match human data.

Targets: the packaged ``isometric-torque-targets.csv`` (Anderson, Madigan & Nussbaum 2007 fit for
young men, evaluated at 68 kg and 1.77 m), extension and flexion, 0-90 deg. Residuals are
(model - mean) / SD at the sweep angles. Fitted: one scale of max isometric force for the
extensors and one for the flexors (``FORCE_GROUPS``: the source's relative strengths within a group
are kept), and one scale of tendon slack length per muscle (``SLACK_GROUPS``), bounded to the source's
value +- 10 %
(``SLACK_BOUNDS``) with a prior keeping each near 1 (a change of ``slack_prior_sd`` = 5 % costs as
much as one SD at one angle). *Why these bounds*: tendon slack length is not measured but derived
(in the source, from fibre lengths and joint angles); for the vasti, the two OpenSim models whose paths
resemble the source's (gait2392, Delp 1990; Lenhart 2015) differ by 8-22 %, a spread of that order is
the uncertainty a calibration may use, not a licence to move a fibre off its active range.
The physiology is a constraint of the fit, not a target: every agonist must produce active force at
every angle of its task (active force-length factor f_L >= MIN_ACTIVE_FORCE_LENGTH = 0.05): a penalty
row per task, angle and agonist, the fibre's distance outside that range in units of 0.001 optimal
lengths, so that a fibre pushed off its active range costs far more than a torque misfit
(``activity_residuals``); the report lists each agonist's smallest f_L (``agonist_activity``). Only the human torque data are fitted: ligament, contact and
muscle force patterns are predictions.

The fit is Levenberg-Marquardt with a capped step and the exact Jacobian of the torques: at each
converged equilibrium, d(torque)/d(parameter) = d(torque)/dz dz/dp with dz/dp from the implicit
function theorem (solver Jacobian; the muscle parameters enter the residual only through the Hill
tendon forces F, dR/dp = -dF/dp dL/dq). Each trial re-solves every angle by a continuation in the
scales from the last accepted point's equilibria: from their tangent prediction z + dz/dp (p - p0)
(dz/dp from that point's Jacobian), retried from the equilibria themselves (a continuation sweep
for a task where both fail); a
trial at which some angle still fails is rejected (the step is halved) and counted in the report.
The fitted muscles are checked at the end by fresh continuation sweeps.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..equilibrium import SolverOptions
from ..errors import ContactError, Knee3dError
from ..isometric import (IsometricKnee, IsometricTask, equilibrium_sensitivity, failed_result, solve_isometric,
                         torque_gradient)
from ..muscle_parameters import ANGLE_DEPENDENT, EXTENSORS, FLEXORS
from ..muscles import HillModel, MuscleSolveError
from ..problems import ContinuationRules, continuation
from .isometric import isometric_sweep, jumped

# a trial's angle: one solve from the accepted equilibrium's tangent prediction, retried from the
# accepted equilibrium itself; no intermediate scales (a failure re-sweeps the task)
TRIAL_CONTINUATION = ContinuationRules(max_failures=0, predictor="tangent", retry_from_last=True)

# one force scale for the extensors, one for the flexors with TFL (muscle_parameters.MUSCLE_GROUPS)
FORCE_GROUPS = {"extensors": EXTENSORS, "flexors": FLEXORS + ANGLE_DEPENDENT}
# one slack-length scale per muscle: the source's slack lengths are per muscle, and each muscle has its
# own operating range to keep (an agonist must stay on its active force-length range at every angle)
SLACK_GROUPS = {"vastus_medialis": ("VMED",), "vastus_intermedius": ("VINT",), "vastus_lateralis": ("VLAT",),
                "rectus_femoris": ("RF",), "biceps_femoris_short_head": ("BFSH",),
                "biceps_femoris_long_head": ("BFLH",), "semitendinosus": ("TEN",), "semimembranosus": ("MEM",),
                "gastrocnemius_lateralis": ("GASLAT",), "gastrocnemius_medialis": ("GASMED",),
                "gracilis": ("GRA",), "sartorius": ("SAR",), "tensor_fasciae_latae": ("TFL",)}
PARAMETER_NAMES = ([f"max_isometric_force_scale_{g}" for g in FORCE_GROUPS]
                   + [f"tendon_slack_length_scale_{g}" for g in SLACK_GROUPS])
N_FORCE = len(FORCE_GROUPS)
SLACK_BOUNDS = (0.9, 1.1)
LOWER = np.array([0.3] * N_FORCE + [SLACK_BOUNDS[0]] * len(SLACK_GROUPS))
UPPER = np.array([3.0] * N_FORCE + [SLACK_BOUNDS[1]] * len(SLACK_GROUPS))
MIN_ACTIVE_FORCE_LENGTH = 0.05  # an agonist below this active force-length factor "produces no force"
ACTIVITY_SCALE = 0.001  # a fibre 0.001 l0 off its active range costs as much as 1 SD of torque at one angle
TASKS = ("extension", "flexion")


@dataclass
class MuscleCalibrationResult:
    muscle_set: object
    initial: object
    names: list
    x0: np.ndarray
    x: np.ndarray
    angles: np.ndarray
    targets: dict
    before: dict
    after: dict
    evaluations: int
    failed_solves: int
    seconds: float
    success: bool
    message: str

    def rms_normalized(self, model: dict) -> float:
        r = []
        for task, v in model.items():
            t = self.targets[task]
            mean = np.interp(self.angles, t["flexion_deg"], t["mean"])
            sd = np.interp(self.angles, t["flexion_deg"], t["sd"])
            r += list(((v - mean) / sd)[np.isfinite(v)])
        return float(np.sqrt(np.mean(np.square(r))))

    def within_one_sd(self, model: dict) -> dict:
        """Per task, True where |model - mean| <= SD at the fitted angles."""
        out = {}
        for task, v in model.items():
            t = self.targets[task]
            mean = np.interp(self.angles, t["flexion_deg"], t["mean"])
            sd = np.interp(self.angles, t["flexion_deg"], t["sd"])
            out[task] = np.abs(v - mean) <= sd
        return out


def _group_matrix(groups, names):
    """(n_groups, n_muscles) 0/1 membership."""
    return np.array([[n in members for n in names] for members in groups.values()], float)


def apply_scales(muscle_set, x):
    """Muscle set with force scales x[0:2] (FORCE_GROUPS) and slack-length scales x[2:] (SLACK_GROUPS)."""
    x = np.asarray(x, float)
    if x.shape != (len(PARAMETER_NAMES),):
        raise Knee3dError(f"need {len(PARAMETER_NAMES)} scales ({', '.join(PARAMETER_NAMES)}), got {x.shape}")
    fs = x[:N_FORCE] @ _group_matrix(FORCE_GROUPS, muscle_set.names)
    ss = x[N_FORCE:] @ _group_matrix(SLACK_GROUPS, muscle_set.names)
    new = [dataclasses.replace(m, max_isometric_force=m.max_isometric_force * float(f),
                               tendon_slack_length=m.tendon_slack_length * float(s))
           for m, f, s in zip(muscle_set.muscles, fs, ss)]
    return dataclasses.replace(muscle_set, muscles=tuple(new))


def hill_parameter_derivatives(hill: HillModel, muscle_set, lengths, activation, quantity: str = "tendon_force",
                               rel_step=1e-6) -> np.ndarray:
    """d(quantity)/dx (13, n_x) of a HillSolution field (``tendon_force``, ``normalized_fiber_length``, ...)
    at fixed musculotendon lengths for the calibration scales x (at x = current muscles, i.e. derivatives
    per unit relative change of each group's F0 or l_Ts): central differences of the vectorized Hill
    solution (each muscle depends only on its own F0, l_Ts). NaN rows: slack units."""
    names = muscle_set.names
    groups = [(_group_matrix(FORCE_GROUPS, names), "F0"), (_group_matrix(SLACK_GROUPS, names), "lts")]
    cols = []
    for G, attr in groups:
        d = np.zeros(len(names))
        for sgn in (1.0, -1.0):
            trial = copy.copy(hill)  # a perturbation is a copy: the knee's Hill model is never changed
            setattr(trial, attr, getattr(hill, attr) * (1 + sgn * rel_step))
            d += sgn * getattr(trial.solve(lengths, activation), quantity)
        d /= 2 * rel_step
        cols += [d * g for g in G]  # muscles of group g respond to its scale
    return np.array(cols).T


def tendon_force_parameter_derivatives(hill: HillModel, muscle_set, lengths, activation, rel_step=1e-6):
    """dF_T/dx (13, n_x) at fixed musculotendon lengths (:func:`hill_parameter_derivatives`)."""
    return hill_parameter_derivatives(hill, muscle_set, lengths, activation, "tendon_force", rel_step)


def fiber_length_parameter_derivatives(hill: HillModel, muscle_set, lengths, activation, rel_step=1e-6):
    """(l_M/l0 (13,), d(l_M/l0)/dx (13, n_x)) at fixed musculotendon lengths
    (:func:`hill_parameter_derivatives`)."""
    return (hill.solve(lengths, activation).normalized_fiber_length,
            hill_parameter_derivatives(hill, muscle_set, lengths, activation, "normalized_fiber_length", rel_step))


def activity_residuals(trial):
    """The penalty rows of the agonists' activity (one per task, angle and muscle; zero where the muscle
    is not an agonist or is active): the distance of the normalized fibre length outside the range where
    the active force-length factor is at least MIN_ACTIVE_FORCE_LENGTH (:meth:`HillModel.active_range`),
    r = max(0, lo - l, l - hi) / ACTIVITY_SCALE (in optimal fibre lengths, so that the penalty keeps
    growing off the range where f_L itself is flat at 0), and their Jacobian in the calibration scales
    (Gauss-Newton: the fibre's response to the scales at the solved musculotendon lengths, the pose
    held). A slack agonist (no fibre length) counts as 0.5 l0 below the range, with no gradient."""
    x, knee, results = trial
    lo, hi = knee.hill.active_range(MIN_ACTIVE_FORCE_LENGTH)
    rows, jac = [], []
    n_x = len(PARAMETER_NAMES)
    for task in TASKS:
        for res in results[task]:
            st = res.state if res.converged else None
            if st is None:
                rows.append(np.zeros(len(knee.muscle_names)))
                jac.append(np.zeros((len(knee.muscle_names), n_x)))
                continue
            ln, dln = fiber_length_parameter_derivatives(knee.hill, knee.muscle_set, st.muscle_lengths, st.activation)
            agonist = st.activation >= 0.5
            slack = ~np.isfinite(ln)
            below, above = np.nan_to_num(lo - ln, nan=0.0), np.nan_to_num(ln - hi, nan=0.0)
            r = np.where(agonist & slack, 0.5, np.where(agonist, np.maximum(0.0, np.maximum(below, above)), 0.0))
            sign = np.where(below > above, -1.0, 1.0)  # d(distance)/d(l): -1 below the range, +1 above
            rows.append(r / ACTIVITY_SCALE)
            jac.append(np.where(((r > 0) & ~slack)[:, None], sign[:, None] * np.nan_to_num(dln) / ACTIVITY_SCALE / x,
                                0.0))
    return np.concatenate(rows), np.concatenate(jac)


def torque_derivatives(knee: IsometricKnee, result) -> np.ndarray:
    """d(torque)/dx (n_x,) at a converged equilibrium, x = the calibration scales at the knee's
    current muscles (implicit function theorem, see the module docstring)."""
    return _derivatives(knee, result)[0]


def _derivatives(knee, result):
    """(d(torque)/dx (n_x,), dz/dx (15, n_x)) relative to the knee's current muscles."""
    st = result.state  # (the solution's own muscle paths: L and r = -dL/dq)
    dF = tendon_force_parameter_derivatives(knee.hill, knee.muscle_set, st.muscle_lengths, st.activation)
    dR = np.zeros((15, dF.shape[1]))
    dR[:12] = st.muscle_moment_arms.T @ dF  # tau_m = -F dL/dq = F r
    dz = equilibrium_sensitivity(knee, result, dR)
    return torque_gradient(knee, result) @ dz, dz


class TorqueModel:
    """Torque-angle curves of both tasks at trial muscle scales x, warm-started from the equilibria
    of an accepted point (``accept``); a continuation sweep where there are none."""

    def __init__(self, params, muscle_set, pf_geometry, angles, options=SolverOptions(), knee=None):
        self.base = muscle_set
        self.knee = knee if knee is not None else IsometricKnee(params, muscle_set, pf_geometry)
        self.angles = np.asarray(angles, float)
        self.options = options
        self.accepted = None  # (x, knee, results per task)
        self.tangents = None  # (trial, {task: [dz/dx per angle or None]}): from jacobian(trial)
        self.failed = 0
        # one data per task: every trial's knee has the same elements (with_muscles shares the paths), so
        # its warm starts carry from one trial to the next as they did within a sweep
        self.data = {task: self.knee.create_data() for task in TASKS}

    def solve(self, x, cold_fallback=True):
        """(torques per task with NaN where an angle failed, trial) for scales ``x``; ``trial`` can be
        passed to :meth:`accept` and :meth:`jacobian`. Without ``cold_fallback`` a failed warm
        start is reported as a failed angle instead of re-sweeping."""
        x = np.array(x, float)
        knee = self.knee.with_muscles(apply_scales(self.base, x))
        out = {}
        for task in TASKS:
            t = IsometricTask(task)
            prev = self.accepted[2][task] if self.accepted is not None else None
            res = None
            if prev is not None:
                res = []
                tangents = (self.tangents[1][task] if self.tangents is not None and self.tangents[0] is self.accepted
                            else [None] * len(prev))
                for r, dz_dx in zip(prev, tangents):
                    res.append(self._warm(knee, t, r, None if dz_dx is None else dz_dx @ (x - self.accepted[0])))
                    if not res[-1].converged and not cold_fallback:  # the trial is rejected anyway
                        res += [failed_result(knee, t, p.flexion_rad, p.z, "not tried: an earlier angle failed")
                                for p in prev[len(res):]]
                        break
                if cold_fallback and not all(r.converged for r in res):
                    res = None
            if res is None:
                res = isometric_sweep(knee, t, self.angles, self.options).results
            out[task] = res
        torques = {task: np.array([r.torque_Nm if r.converged else np.nan for r in out[task]]) for task in TASKS}
        self.failed += sum(int(np.sum(~np.isfinite(v))) for v in torques.values())
        return torques, (x, knee, out)

    def _warm(self, knee, task, prev, dz_dt=None):
        """The trial's equilibrium at ``prev``'s angle (:data:`TRIAL_CONTINUATION` from ``prev``,
        ``dz_dt``: its change per unit of the step to the trial's scales, or None)."""
        def solve(_, z0):
            try:
                return solve_isometric(knee, task, prev.flexion_rad, z0, activation=prev.state.activation,
                                       options=self.options, data=self.data[task.name])
            except (ContactError, MuscleSolveError) as exc:
                return failed_result(knee, task, prev.flexion_rad, prev.z, str(exc))

        path = continuation(solve, [(0.0, prev.z, dz_dt)], 1.0, TRIAL_CONTINUATION,
                            accept=lambda res, _: not jumped(res.z, prev.z))
        res = path.result
        if res.converged and not path.reached:  # another branch: let the continuation sweep decide
            return failed_result(knee, task, prev.flexion_rad, prev.z, "warm start jumped to another branch")
        return res

    def accept(self, trial):
        self.accepted = trial

    def jacobian(self, trial):
        """d(torque)/dx per task (n_angles, n_x) at a trial of :meth:`solve` (NaN rows where it failed).
        The scales are relative to the base muscles: d/dx_k = (1/x_k) d/d(relative change at x).
        (dz/dx at each angle is kept: the tangent prediction of the next trials from this one.)"""
        x, knee, results = trial
        out, tangents = {}, {}
        for task in TASKS:
            rows, tangents[task] = [], []
            for r in results[task]:
                if r.converged:
                    dtorque, dz = _derivatives(knee, r)
                    rows.append(dtorque / x)
                    tangents[task].append(dz / x)
                else:
                    rows.append(np.full(len(x), np.nan))
                    tangents[task].append(None)
            out[task] = np.array(rows)
        self.tangents = (trial, tangents)
        return out


def model_torques(params, muscle_set, pf_geometry, angles, options=SolverOptions()):
    """Torques (N m) of both tasks at ``angles`` (deg) by continuation sweeps, and the number of failed angles."""
    torques, _ = TorqueModel(params, muscle_set, pf_geometry, angles, options).solve(np.ones(len(PARAMETER_NAMES)))
    return torques, sum(int(np.sum(~np.isfinite(v))) for v in torques.values())


# Coarse start (stage 1): the scales that move the curves most, on a grid; the best fully converged
# point starts the Levenberg-Marquardt fit. Local steps from the Lenhart values alone run into angles
# where the flexion task does not converge (passive quadriceps near slack in deep flexion).
# A key may name several scales, which the grid sets together (the three vasti).
VASTI_SLACK = ("tendon_slack_length_scale_vastus_medialis", "tendon_slack_length_scale_vastus_intermedius",
               "tendon_slack_length_scale_vastus_lateralis")
START_GRID = {"max_isometric_force_scale_extensors": (1.0, 1.3, 1.6, 1.9),
              "max_isometric_force_scale_flexors": (0.6, 0.8, 1.0),
              VASTI_SLACK: (0.9, 1.0, 1.1)}


def coarse_start(model: "TorqueModel", cost, grid=START_GRID, progress: Callable | None = None):
    """(x, cost) of the best grid point of ``grid`` (other scales 1) at which every angle converges."""
    import itertools
    idx = [[PARAMETER_NAMES.index(n) for n in ((key,) if isinstance(key, str) else key)] for key in grid]
    best = (None, np.inf, None)
    for n, values in enumerate(itertools.product(*grid.values())):
        x = np.ones(len(PARAMETER_NAMES))
        for i, v in zip(idx, values):
            x[i] = v
        tq, trial = model.solve(x)
        c = cost(x, tq, trial)
        if progress:
            progress(n + 1)
        if np.isfinite(c) and c < best[1]:
            best = (x, c, trial)
    return best


def calibrate_muscles(params, muscle_set, pf_geometry, targets, angles=np.arange(0, 91, 10.0),
                      slack_prior_sd=0.05, max_evaluations=60, progress: Callable | None = None,
                      x0=None, max_step=0.1, start_grid=START_GRID, free=None,
                      activity_weight: float = 1.0, slack_bounds=SLACK_BOUNDS) -> MuscleCalibrationResult:
    """Fit the scales (PARAMETER_NAMES) to the torque ``targets`` (load_torque_targets) at ``angles``.

    Start: ``x0`` if given, else the best point of ``start_grid`` (:func:`coarse_start`; ``None``:
    all scales 1). Then Levenberg-Marquardt with the exact torque Jacobian, steps capped at ``max_step`` per scale (a
    trust region, halved on rejection) and projected on the bounds LOWER/UPPER. A trial whose warm
    start fails at some angle is rejected like one that raises the cost. Stops when a step changes
    no scale by more than 1e-5 or the cost by less than 1e-8 relative, or after ``max_evaluations``.
    ``free``: the names (PARAMETER_NAMES) of the scales to fit, the others held at their start
    (default: all). ``activity_weight``: the weight of the agonist-activity penalty rows (1: the
    module's constraint; 0 switches it off, e.g. to test what torques alone identify).
    ``slack_bounds``: (lower, upper) of the slack-length scales.
    """
    lower, upper = LOWER.copy(), UPPER.copy()
    lower[N_FORCE:], upper[N_FORCE:] = slack_bounds
    angles = np.asarray(angles, float)
    x = np.ones(len(PARAMETER_NAMES)) if x0 is None else np.clip(np.asarray(x0, float), lower, upper)
    unknown = sorted(set(free or ()) - set(PARAMETER_NAMES))
    if unknown:
        raise Knee3dError(f"unknown calibration scale(s) {unknown}; valid: {', '.join(PARAMETER_NAMES)}")
    fit = np.array([free is None or n in free for n in PARAMETER_NAMES])
    mean = {t: np.interp(angles, targets[t]["flexion_deg"], targets[t]["mean"]) for t in TASKS}
    sd = {t: np.interp(angles, targets[t]["flexion_deg"], targets[t]["sd"]) for t in TASKS}
    model = TorqueModel(params, muscle_set, pf_geometry, angles)
    t0 = time.perf_counter()
    prior_rows = np.zeros((len(SLACK_GROUPS), len(x)))
    prior_rows[:, N_FORCE:] = np.eye(len(SLACK_GROUPS)) / slack_prior_sd

    def residual(x, tq, trial):
        r = [(tq[t] - mean[t]) / sd[t] for t in TASKS]
        return np.concatenate(r + [(x[N_FORCE:] - 1.0) / slack_prior_sd,
                                   activity_weight * activity_residuals(trial)[0]])

    def jacobian(trial):
        d = model.jacobian(trial)
        return np.concatenate([d[t] / sd[t][:, None] for t in TASKS]
                              + [prior_rows, activity_weight * activity_residuals(trial)[1]])

    def cost_of(x, tq, trial):
        if not all(np.all(np.isfinite(v)) for v in tq.values()):
            return np.inf
        r = residual(x, tq, trial)
        return 0.5 * r @ r if np.all(np.isfinite(r)) else np.inf

    before, trial = model.solve(np.ones(len(x)))
    x_start = x.copy()
    if x0 is not None and not np.allclose(x, 1.0):
        model.accept(trial)
        _, trial = model.solve(x)
    elif x0 is None and start_grid:
        best_x, best_cost, best_trial = coarse_start(model, cost_of, start_grid, progress)
        if best_x is not None and best_cost < cost_of(x, before, trial):
            x, trial, x_start = best_x, best_trial, best_x.copy()
    tq = {t: np.array([r.torque_Nm if r.converged else np.nan for r in trial[2][t]]) for t in TASKS}
    r = residual(x, tq, trial)
    if not np.all(np.isfinite(r)):
        raise Knee3dError("muscle calibration: the starting muscles do not converge at every angle "
                          f"({int(np.sum(~np.isfinite(r)))} failed); cannot start the fit")
    model.accept(trial)
    J = jacobian(trial)
    cost = 0.5 * r @ r
    mu, step_cap = 1e-3, max_step
    evaluations, message, ok = 1, f"stopped after {max_evaluations} evaluations", False
    while evaluations < max_evaluations:
        Jf = J[:, fit]
        A = Jf.T @ Jf
        g = Jf.T @ r
        dx = np.zeros(len(x))
        dx[fit] = np.linalg.solve(A + mu * np.diag(np.diag(A) + 1e-12), -g)
        dx *= min(1.0, step_cap / max(np.abs(dx).max(), 1e-300))
        x_new = np.clip(x + dx, lower, upper)
        tq_new, trial = model.solve(x_new)
        evaluations += 1
        if progress:
            progress(evaluations)
        cost_new = cost_of(x_new, tq_new, trial)
        r_new = residual(x_new, tq_new, trial) if np.isfinite(cost_new) else None
        if cost_new < cost:
            step = np.abs(x_new - x).max()
            decrease = (cost - cost_new) / cost
            x, r, cost = x_new, r_new, cost_new
            model.accept(trial)
            J = jacobian(trial)
            mu, step_cap = max(mu / 3, 1e-9), min(2 * step_cap, max_step)
            if step <= 1e-5 or decrease <= 1e-8:
                message, ok = f"converged after {evaluations} evaluations (last step {step:.1e}, relative cost "\
                    f"decrease {decrease:.1e})", True
                break
        else:
            mu, step_cap = mu * 4, step_cap / 2
            if step_cap < 1e-6:
                message, ok = f"converged after {evaluations} evaluations (no further decrease)", True
                break
    fitted = apply_scales(muscle_set, x)
    after, failed_after = model_torques(params, fitted, pf_geometry, angles)
    if failed_after:
        ok, message = False, f"{message}; {failed_after} angles fail at the fitted muscles by continuation sweeps"
    return MuscleCalibrationResult(fitted, muscle_set, list(PARAMETER_NAMES), x_start, x, angles, targets, before, after, evaluations,
                                   model.failed, time.perf_counter() - t0, ok, message)


def agonist_activity(knee: IsometricKnee, sweeps: dict) -> dict:
    """Per task, per agonist (activation >= 0.5): the smallest active force-length factor f_L over the
    sweep's converged angles and the angle where it occurs (``{task: {muscle: (f_L, angle_deg)}}``).
    f_L < MIN_ACTIVE_FORCE_LENGTH means the fibre is off its active range: the muscle then adds
    only passive force, whatever its activation."""
    out = {}
    for task, sw in sweeps.items():
        best = {}
        for r in sw.results:
            if not r.converged or r.state is None:
                continue
            st = r.state
            fl = knee.hill.active_force_length(st.hill.normalized_fiber_length)
            for n, a, f in zip(knee.muscle_names, st.activation, fl):
                if a < 0.5:
                    continue
                f = 0.0 if not np.isfinite(f) else float(f)
                if n not in best or f < best[n][0]:
                    best[n] = (f, float(np.degrees(r.flexion_rad)))
        out[task] = best
    return out


def write_calibrated_muscles(res: MuscleCalibrationResult, template_path, out_path, targets_name: str):
    """Write the calibrated muscle file: the template's text with each muscle's max isometric
    force and tendon slack length replaced (its comment giving the source value and the scale),
    and a header saying it is this calibration's output."""
    import re
    from pathlib import Path
    text = Path(template_path).read_text()
    by_name = {m.name: m for m in res.muscle_set.muscles}
    start = {m.name: m for m in res.initial.muscles}
    out, table = [], None
    for line in text.splitlines():
        m = re.match(r"^\[muscles\.([A-Za-z0-9_]+)\]", line)
        if m:
            table = m.group(1)
        elif line.startswith("["):
            table = None
        if table in by_name:
            k = re.match(r"^(max_isometric_force|tendon_slack_length)\s*=", line)
            if k:
                key = k.group(1)
                new, old = getattr(by_name[table], key), getattr(start[table], key)
                unit = "N" if key == "max_isometric_force" else "m"
                line = (f"{key} = {new!r}  # {unit}; calibrated by knee3d calibrate-muscles "
                        f"(Lenhart 2015 value {old!r} x {new / old:.4f})")
        out.append(line)
    header = [
        "# knee3d default muscles: OUTPUT of `knee3d calibrate-muscles` (do not edit by hand).",
        "# Max isometric force scales and tendon slack length scales fitted to the human maximum isometric",
        f"# torque data in {targets_name} (Anderson et al. 2007 fit, 68 kg, 1.77 m); normalized RMS",
        f"# {res.rms_normalized(res.before):.3f} -> {res.rms_normalized(res.after):.3f}. Start: the Lenhart 2015 values below.",
        "#",
    ]
    Path(out_path).write_text("\n".join(header + out) + "\n")
    return Path(out_path)


def muscle_calibration_report(res: MuscleCalibrationResult, out_name: str, targets_name: str,
                              activity: dict | None = None) -> str:
    """Markdown report: fitted scales, the torques before and after with their deviation in SD, the
    angles within 1 SD per task and (``activity``, from :func:`agonist_activity`) each agonist's
    smallest active force-length factor over its task."""
    within = res.within_one_sd(res.after)
    n_in = sum(int(v.sum()) for v in within.values())
    n_all = sum(v.size for v in within.values())
    per_task = ", ".join(f"{t} {int(v.sum())} of {v.size}" for t, v in within.items())
    lines = ["# Muscle calibration report", "", f"- muscle file written: `{out_name}`",
             f"- torque data: `{targets_name}` (Anderson et al. 2007 fit, 68 kg, 1.77 m)",
             f"- optimizer: Levenberg-Marquardt with the implicit-function-theorem torque Jacobian, {res.evaluations} trial evaluations (both sweeps), {res.seconds:.0f} s; "
             f"{res.message}", f"- angles that failed during the fit (their trials rejected): {res.failed_solves}",
             f"- normalized RMS (model - mean)/SD: before {res.rms_normalized(res.before):.3f}, after "
             f"{res.rms_normalized(res.after):.3f}",
             f"- angles within 1 SD of the human mean after the fit: {n_in} of {n_all} ({per_task})",
             f"- bounds: force scales [{LOWER[0]:g}, {UPPER[0]:g}], tendon slack length scales "
             f"[{SLACK_BOUNDS[0]:g}, {SLACK_BOUNDS[1]:g}] (prior SD 5 %)", "",
             "| parameter | start | fitted |", "|---|---:|---:|"]
    lines += [f"| {n} | {a:.4f} | {b:.4f} |" for n, a, b in zip(res.names, res.x0, res.x)]
    if activity:
        lines += ["", f"Agonist activity after the fit: the smallest active force-length factor f_L over the task's "
                      f"angles (below {MIN_ACTIVE_FORCE_LENGTH:g} a fibre produces almost no active force; the fit penalizes an agonist below it).", "",
                  "| task | muscle | min f_L | at flexion (deg) | active at every angle? |", "|---|---|---:|---:|---|"]
        for task, d in activity.items():
            for n, (f, a) in d.items():
                verdict = ("yes" if f >= MIN_ACTIVE_FORCE_LENGTH + 1e-3 else
                           "yes, at the bound" if f >= MIN_ACTIVE_FORCE_LENGTH - 1e-3 else "**no**")
                lines.append(f"| {task} | {n} | {f:.3f} | {a:g} | {verdict} |")
    lines += ["", "| task | flexion (deg) | human mean (N m) | SD | model before | model after | after: (model - mean)/SD |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for task in ("extension", "flexion"):
        t = res.targets[task]
        for i, a in enumerate(res.angles):
            mean, sd = np.interp(a, t['flexion_deg'], t['mean']), np.interp(a, t['flexion_deg'], t['sd'])
            lines.append(f"| {task} | {a:g} | {mean:.1f} | {sd:.1f} | {res.before[task][i]:.1f} | "
                         f"{res.after[task][i]:.1f} | {(res.after[task][i] - mean) / sd:+.2f} |")
    return "\n".join(lines) + "\n"
