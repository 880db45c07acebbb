"""Isometric torque-angle sweeps: maximum isometric knee extension and flexion.

Continuation (:func:`knee3d.problems.continuation`): at the first angle the agonists' activation
is raised from a start with the tibia at its passive equilibrium and the patella seated on the
groove (``ACTIVATION_CONTINUATION``: all of it at once, a failed step halved); along the
sweep each angle starts from the cubic Hermite prediction through the two previous solutions and
their tangents dz/dphi (taken from each solve's last Newton evaluation), with the angle step halved
(down to 1/8 of it, ``ANGLE_CONTINUATION``) when a solve fails and shortened beforehand where the
predicted error is large. Both directions of a sweep start from the warm starts (contact points,
wrap geodesics) the first angle left.
Where both fail, the antagonist homotopy is tried: the equilibrium with the antagonists at a small
activation (0.05, which loads a slack quadriceps in the flexion task), followed down to the task's own
activation; only that final equilibrium counts. A failed angle is reported as such (its row says
``converged=false``) and the sweep goes on from the last converged solution.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ..equilibrium import FREE, SolverOptions, TibialLoad, solve_equilibrium
from ..isometric import (RECOVERABLE, IsometricKnee, IsometricResult, IsometricTask, failed_result,
                         solve_isometric, solve_isometric_solution)
from ..model import KneeData
from ..patellofemoral import seat_patella
from ..problems import ContinuationRules, Status, continuation, predict
from .passive import check_flexion_angles

# the first angle's activation: all of it at once; a failed step is halved (and doubled after a
# success), down to 1 % of the activation; each solve starts from the last pose with its forces
# re-guessed. (Both tasks at 0-100 deg: one solve of 7-14 Newton iterations; half and then all of it
# took 10-24, the former fixed schedule of 8 steps 41-58.)
ACTIVATION_CONTINUATION = ContinuationRules(grow=2.0, max_failures=None, min_step=0.01, predictor="last")
MAX_FLEXION_DEG = 100.0


@dataclass
class IsometricSweep:
    task: IsometricTask
    flexion_deg: np.ndarray
    results: list
    knee: IsometricKnee | None = field(default=None, repr=False)


SEAT_TILT_RAD = 0.1  # lateral patellar tilt of the seated start (any of about -0.1..0.12 rad seats, docs/patellofemoral.md)


def _start(knee: IsometricKnee, task: IsometricTask, flexion_rad: float) -> np.ndarray:
    """Tibia at its passive equilibrium (20 N preload); patella seated kinematically on the groove
    (both facets touching, patellar ligament at its length, patellar flexion 0.7 of the knee's,
    lateral tilt 0.1 rad); guesses for the forces."""
    passive = solve_equilibrium(knee.passive, flexion_rad, TibialLoad(compression_N=20.0))  # (its own data)
    x_t = passive.q[FREE] if passive.converged else knee.passive.seated_guess(flexion_rad)
    q = knee.passive.q_from_free(x_t, flexion_rad)
    q[11] = SEAT_TILT_RAD
    q, _ = seat_patella(knee.pf, knee.kinematics, q, ligament_length_m=knee.pl_length)
    z = np.zeros(15)
    z[:5] = x_t
    z[5:11] = q[6:12]
    z[11:13] = 50.0
    z[13] = 100.0
    z[14] = -task.sign * 10.0
    return z




def solve_with_tangent(knee: IsometricKnee, task: IsometricTask, flexion_rad: float, z0, activation,
                       options: SolverOptions = SolverOptions(), data: KneeData | None = None):
    """:func:`~knee3d.isometric.solve_isometric` and the tangent dz/dphi of its solution (rad^-1 in
    the unknowns' units), from the last Newton evaluation (no evaluation of its own:
    :meth:`~knee3d.problems.EquilibriumProblem.tangent`). Returns (result, tangent); the tangent is
    None where the result is not a converged full equilibrium (e.g. an unloaded patella)."""
    res, problem, sol = solve_isometric_solution(knee, task, flexion_rad, z0, activation, options, data)
    return res, (problem.tangent(sol, "tibia_flexion") if sol is not None else None)


def _force_guess(knee, z, flexion_rad, activation, data=None):
    """Contact, ligament and pad forces that best balance tibia and patella at the pose of ``z``
    (the residual is linear in them): scaled linear least squares, lambda and T kept >= 0."""
    z = z.copy()
    z[11:15] = 0.0
    r, J, _ = knee.evaluate(z, flexion_rad, activation, data=data)
    S = knee.scale[:12]
    x, *_ = np.linalg.lstsq(S[:, None] * J[:12, 11:15], -S * r[:12], rcond=None)
    x[:3] = np.maximum(x[:3], 1.0)
    z[11:15] = x
    return z


def solve_first_angle(knee: IsometricKnee, task: IsometricTask, flexion_rad: float,
                      options: SolverOptions = SolverOptions(), homotopy: bool = True,
                      data: KneeData | None = None) -> IsometricResult:
    """The first angle of a sweep: activation continuation from a passive start; where that fails,
    the antagonist homotopy (:func:`antagonist_homotopy`)."""
    return _seed(knee, task, flexion_rad, options, homotopy, data)[0]


def _seed(knee, task, flexion_rad, options, homotopy=True, data=None):
    """:func:`solve_first_angle` and the tangent dz/dphi of its result (None if unknown)."""
    data = knee.default_data() if data is None else data
    res, dz = _activation_continuation(knee, task, flexion_rad, options, data, with_tangent=True)
    if not res.converged and homotopy:
        alt = antagonist_homotopy(knee, task, flexion_rad, options, data)
        if alt is not None:
            return alt, None
    return res, dz


# antagonist activations followed down to the task's own (0): the first loads a slack quadriceps
# (flexion task) enough for a well-conditioned patellar equilibrium
ANTAGONIST_HOMOTOPY = (0.05, 0.02, 0.01, 0.005, 0.002, 0.001, 5e-4, 2e-4, 1e-4, 5e-5, 2e-5, 1e-5)


def antagonist_homotopy(knee: IsometricKnee, task: IsometricTask, flexion_rad: float,
                        options: SolverOptions = SolverOptions(), data: KneeData | None = None):
    """Solve with the antagonists at a small activation eps, then follow eps down to the task's
    co-contraction (each solve warm-started from the last: a scheduled continuation) and solve
    there. Only the final equilibrium, at the task's own activation, is returned (None if any step
    fails): the intermediate states only start the next solve (eps stays above the muscles'
    activation lower bound, the final solve is at max(co-contraction, that bound)). Helps where
    passive antagonists are near slack and the patella, held by a few newtons, is nearly singular."""
    data = knee.default_data() if data is None else data
    target = max(task.cocontraction, knee.muscle_set.hill.minimum_activation)
    steps = [eps for eps in ANTAGONIST_HOMOTOPY if eps > target]
    if not steps:
        return None
    first = _activation_continuation(knee, IsometricTask(task.name, steps[0]), flexion_rad, options, data)
    if not first.converged:
        return None
    act = first.state.activation
    antagonists = act < 1.0

    def solve(eps, z):
        t = task if eps == target else IsometricTask(task.name, eps)
        return solve_isometric(knee, t, flexion_rad, z, activation=np.where(antagonists, eps, act), options=options,
                               data=data)

    path = continuation(solve, [(steps[0], first.z)], target,
                        ContinuationRules(schedule=tuple(steps[1:]) + (target,), predictor="last"))
    if not path.reached:
        return None
    res = path.result
    return replace(res, message=f"{res.message} (reached by antagonist homotopy from activation {steps[0]})")


def _activation_continuation(knee, task, flexion_rad, options, data=None, with_tangent=False):
    """Raise the agonists' activation from a passive start to the task's (:data:`ACTIVATION_CONTINUATION`).
    Returns the result at full activation (or the failed one); with ``with_tangent``, (result, dz/dphi
    of it or None)."""
    data = knee.default_data() if data is None else data
    try:
        z = _start(knee, task, flexion_rad)
        act = knee.task_activation(task, flexion_rad)
    except RECOVERABLE as exc:
        res = failed_result(knee, task, flexion_rad, np.full(15, np.nan), f"no start: {exc}")
        return (res, None) if with_tangent else res
    tangents = {}

    def solve(s, z):
        start = _force_guess(knee, z, flexion_rad, act * s, data)
        res, tangents[s] = solve_with_tangent(knee, task, flexion_rad, start, act * s, options, data)
        return res

    path = continuation(solve, [(0.0, z)], 1.0, ACTIVATION_CONTINUATION)
    res, dz = path.result, None
    if path.reached:
        dz = tangents.get(path.t_reached)
    else:
        res = replace(res, message=f"activation continuation stopped at {path.t_failed:.2f} of full activation: "
                                   f"{res.message}")
    return (res, dz) if with_tangent else res


START_DEG = 45.0  # sweeps start mid-range, where both tasks load the patella, and continue outward


def isometric_sweep(knee: IsometricKnee, task: IsometricTask, flexion_deg, options: SolverOptions = SolverOptions(),
                    progress: Callable | None = None, start_deg: float = START_DEG) -> IsometricSweep:
    """Solve ``task`` at every angle (deg, within [0, 100]) by continuation: first at ``start_deg``
    (activation continuation; reported only if it is one of the angles), then outward in both
    directions through the requested angles, each direction from the warm starts the first angle
    left (so that the down branch does not depend on the up branch)."""
    angles = check_flexion_angles(flexion_deg)
    if angles.max() > MAX_FLEXION_DEG:
        from ..errors import Knee3dError
        raise Knee3dError(f"isometric sweeps cover 0-{MAX_FLEXION_DEG:g} deg (the fitted patellar track); "
                          f"got {angles.max():g} deg")
    results = [None] * len(angles)
    data = knee.create_data()
    seed, seed_tangent = _seed(knee, task, np.radians(start_deg), options, data=data)
    seed_warm = data.snapshot()
    up = [i for i in np.argsort(angles) if angles[i] >= start_deg]
    down = [i for i in np.argsort(angles)[::-1] if angles[i] < start_deg]
    for branch, order in enumerate((up, down)):
        if branch:
            data.restore(seed_warm)
        history = [(seed.flexion_rad, seed.z.copy(), seed_tangent)] if seed.converged else []
        for i in order:
            rad = np.radians(angles[i])
            dz = None
            if not history:
                res, dz = _seed(knee, task, rad, options, data=data)
            elif abs(rad - history[-1][0]) < 1e-12:
                res, dz = seed, seed_tangent
            else:
                res, dz = _continue(knee, task, history, rad, options, data=data)
            if res.converged:
                history.append((rad, res.z.copy(), dz))
            results[i] = res
            if progress:
                progress(1)
    return IsometricSweep(task, angles, results, knee)


# A continuation step whose solution lands farther than this from its prediction has jumped to another
# branch (e.g. a tibia dislocated by 60 deg of adduction, which the contact surfaces admit as an
# equilibrium far outside their fitted range): it counts as a failed step and the step is halved.
# Genuine transitions of the packaged knee stay below 2 mm and 2 deg per degree of flexion.
JUMP_TRANSLATION_M = 0.005
JUMP_ROTATION_RAD = np.radians(10.0)


def jumped(z_new, z_predicted) -> bool:
    """Has a solution left the branch it was predicted on (tibial translation or rotation)?"""
    d = np.asarray(z_new, float) - np.asarray(z_predicted, float)
    return bool(np.abs(d[:3]).max() > JUMP_TRANSLATION_M or np.abs(d[3:5]).max() > JUMP_ROTATION_RAD)


# angle steps: the whole way to the next angle from the cubic Hermite prediction through the two
# previous solutions and their tangents (retried from the last solution), halved at most three
# times; the antagonist homotopy before the last failure. Step control: a step whose predicted
# error (Hermite against tangent prediction) exceeds twice a Newton step's limit (ANGLE_ERROR_SCALE:
# 2 mm, 0.05 rad, and 100 N for the forces) is shortened before it is tried, and doubled after a
# success. (0-90 deg, both tasks: at 1- and 5-deg spacing it changes nothing; at 10-deg spacing it
# trades failed steps for shorter ones: 148 -> 116 Newton iterations.)
ANGLE_CONTINUATION = ContinuationRules(max_failures=3, predictor="hermite", retry_from_last=True, grow=2.0,
                                       error_tol=2.0)
ANGLE_ERROR_SCALE = np.array([2e-3] * 3 + [0.05] * 2 + [2e-3] * 3 + [0.05] * 3 + [100.0] * 4)


def _continue(knee, task, history, rad, options, max_halvings=3, data: KneeData | None = None):
    """From the last converged angle to ``rad`` (:data:`ANGLE_CONTINUATION`; ``history``: the sweep's
    [(angle, z, dz/dphi or None)]; a solution that jumps off its predicted branch, :func:`jumped`, is
    a failure). Returns (result at ``rad``, its tangent dz/dphi or None)."""
    data = knee.default_data() if data is None else data
    solved = []  # (result, its tangent): looked up by identity

    def solve(a, z0):
        res, dz = solve_with_tangent(knee, task, a, z0, knee.task_activation(task, a), options, data)
        solved.append((res, dz))
        return res

    rules = replace(ANGLE_CONTINUATION, max_failures=max_halvings)
    path = continuation(solve, list(history[-2:]), rad, rules,
                        accept=lambda res, z_pred: not jumped(res.z, z_pred),
                        fallback=lambda a: antagonist_homotopy(knee, task, a, options, data),
                        tangent=lambda a, res: next((dz for r, dz in reversed(solved) if r is res), None),
                        error_scale=ANGLE_ERROR_SCALE)
    res = path.result
    if path.reached:
        return res, path.last_tangent
    if res.converged:  # converged, but refused: it jumped off the branch it was predicted on
        z_pred = predict(path.history, path.t_failed, rules.predictor, path.tangents)
        res = replace(res, converged=False, status=Status.JUMPED,
                      message=f"the solution left its branch: tibial pose {np.round(1e3 * (res.z[:3] - z_pred[:3]), 1)} "
                              f"mm, {np.round(np.degrees(res.z[3:5] - z_pred[3:5]), 1)} deg from the prediction")
    if abs(path.t_failed - rad) > 1e-12:
        res = replace(res, flexion_rad=float(rad), converged=False,
                      message=f"continuation toward {np.degrees(rad):.1f} deg stalled at "
                              f"{np.degrees(path.t_reached):.2f} deg: {res.message}")
    return res, None


def default_torque_targets_path():
    from importlib import resources
    from pathlib import Path
    return Path(str(resources.files("knee3d") / "data" / "isometric-torque-targets.csv"))


def load_torque_targets(path=None) -> dict:
    """Human maximum isometric torque (Anderson, Madigan & Nussbaum 2007 fit, 68 kg, 1.77 m):
    ``{"extension": {"flexion_deg", "mean", "sd", "source"}, "flexion": {...}}``: angles (deg), mean and
    SD (N m), and ``source``, the Path of the file read (figures name the data by it)."""
    import csv
    from pathlib import Path

    from ..errors import Knee3dError
    path = Path(path) if path is not None else default_torque_targets_path()
    try:
        rows = list(csv.DictReader(path.open()))
    except OSError as exc:
        raise Knee3dError(f"{path}: cannot read torque targets ({exc.strerror})") from None
    need = ["flexion_deg", "extension_mean_Nm", "extension_sd_Nm", "flexion_mean_Nm", "flexion_sd_Nm"]
    if not rows or any(k not in rows[0] for k in need):
        raise Knee3dError(f"{path}: torque targets need the columns {', '.join(need)}")
    try:
        f = np.array([float(r["flexion_deg"]) for r in rows])
        out = {}
        for task in ("extension", "flexion"):
            mean = np.array([float(r[f"{task}_mean_Nm"]) for r in rows])
            sd = np.array([float(r[f"{task}_sd_Nm"]) for r in rows])
            if np.any(~np.isfinite(mean)) or np.any(sd <= 0):
                raise ValueError
            out[task] = {"flexion_deg": f, "mean": mean, "sd": sd, "source": path}
    except ValueError:
        raise Knee3dError(f"{path}: torque targets must be finite numbers with positive SD") from None
    return out
