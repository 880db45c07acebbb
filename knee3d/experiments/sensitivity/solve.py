"""Equilibria of perturbed models: the nominal sweep every study starts from, and one sample's
solves.

A study first runs the ordinary continuation sweep (``isometric_sweep``) with the nominal
parameters. Every sample is then solved angle by angle from the nominal solution at that angle
(parameter continuation, not angle continuation), with the nominal activation (the agonist set,
including TFL's classification, is held fixed across samples, as in the derivatives), and with the
inner solvers' warm starts reset to the nominal state: a sample's result is then a function of its
parameters only, whatever process solves it and whatever it solved before. If the direct solve
fails, the parameters are moved from nominal to the sample's values in steps (secant predictor,
halving on failure, down to 1/64); a sample that still fails is a row with its status and message.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ...equilibrium import SolverOptions
from ...errors import Knee3dError, ParameterError
from ...isometric import (RECOVERABLE, UNLOADED_UNKNOWNS, IsometricKnee, IsometricTask, isometric_result,
                          solve_isometric, with_message)
from ...model import KneeData
from ...muscle_parameters import EXTENSORS as QUADRICEPS
from ...muscles import MuscleSolveError
from ...patellofemoral import seat_patella
from ...problems import ContinuationRules, Status, continuation
from ..columns import isometric_columns
from ..isometric import SEAT_TILT_RAD, isometric_sweep
from .model import ModelParameters

SOLVERS = ("newton", "hybr")
MIN_CONTINUATION_STEP = 1.0 / 64
_FAILURES = (Knee3dError, MuscleSolveError, np.linalg.LinAlgError, FloatingPointError)

# bookkeeping columns of a sweep row (and the validity flags, text): stored, but not outputs of a study
_NOT_OUTPUTS = ("flexion_deg", "converged", "valid", "status", "iterations", "residual_norm", "validity_reasons")


def is_output_column(name: str) -> bool:
    return not (name in _NOT_OUTPUTS or "_residual_" in name or name.endswith("_activation"))


def patella_pose_dependent(name: str) -> bool:
    """Columns that, with an unloaded patella, follow its kinematic seat rather than statics."""
    return (name.startswith(("patella_", "pf_", "pfl_"))
            or any(name.startswith(f"mus_{m}_") and not name.endswith("_N") for m in QUADRICEPS))


@dataclass
class NominalSolution:
    """The nominal sweep: per angle the unknowns z (15), the activation, whether the patella was
    unloaded, the inner solvers' warm starts at z and the row of sweep columns."""

    task: str
    angles_deg: np.ndarray
    z: np.ndarray
    activation: np.ndarray
    unloaded: np.ndarray
    warm: list
    rows: list
    columns: list = field(default_factory=list)

    @property
    def output_columns(self) -> list[str]:
        return [c for c in self.columns if is_output_column(c)]


def sweep_output_columns(model: ModelParameters, task: str, flexion_deg: float) -> list[str]:
    """The output columns of the study's sweep rows, without solving: the row of one evaluation at
    a kinematic start (the tibia seated on the femur, the patella seated in its groove), whose names
    are those of any solved row (the values do not matter). For checking ``--outputs`` before work;
    None where that start cannot be evaluated (an element's error)."""
    knee = model.build()
    t = IsometricTask(task)
    phi = math.radians(float(flexion_deg))
    try:
        q = knee.passive.q_from_free(knee.passive.seated_guess(phi), phi)
        q[11] = SEAT_TILT_RAD
        q, _ = seat_patella(knee.pf, knee.kinematics, q, ligament_length_m=knee.pl_length)
        z = np.concatenate([q[[0, 1, 2, 4, 5]], q[6:12], [50.0, 50.0, 100.0, -t.sign * 10.0]])
        row = row_at(knee, t, phi, z, knee.task_activation(t, phi), data=knee.create_data())
    except RECOVERABLE:
        return None
    return [c for c in row if is_output_column(c)]


def nominal_solution(model: ModelParameters, task: str, angles_deg, progress=None,
                     options: SolverOptions = SolverOptions()) -> NominalSolution:
    """Solve the nominal sweep; a study needs every angle converged (ParameterError otherwise)."""
    knee = model.build()
    t = IsometricTask(task)
    angles = np.asarray(angles_deg, float)
    sweep = isometric_sweep(knee, t, angles, options=options, progress=progress)
    bad = [f"{a:g}" for a, r in zip(angles, sweep.results) if not r.converged]
    if bad:
        msg = "; ".join(f"{a:g} deg: {r.message}" for a, r in zip(angles, sweep.results) if not r.converged)
        raise Knee3dError(f"the nominal {task} sweep did not converge at {', '.join(bad)} deg, so no study can "
                          f"start there; choose other angles ({msg})")
    z = np.array([r.z for r in sweep.results])
    act = np.array([r.state.activation for r in sweep.results])
    unloaded = np.array([bool(r.patella_unloaded) for r in sweep.results])
    warm = []
    for i, a in enumerate(angles):
        data = knee.create_data()
        knee.evaluate(z[i], math.radians(a), act[i], derivatives=False, data=data)  # inner solvers at z
        warm.append(data.snapshot())
    rows = [isometric_columns(knee, r) for r in sweep.results]
    columns = list(rows[0])
    for r in rows[1:]:
        columns += [k for k in r if k not in columns]
    return NominalSolution(task, angles, z, act, unloaded, warm, rows, columns)


def nominal_data(knee: IsometricKnee, nominal: "NominalSolution", i: int) -> KneeData:
    """A data for ``knee`` with the inner solvers' warm starts of the nominal solution at angle i
    (a sample's result is then a function of its parameters only)."""
    data = knee.create_data()
    data.restore(nominal.warm[i])
    return data


def row_at(knee: IsometricKnee, task: IsometricTask, flexion_rad: float, z, activation, unloaded=False,
           status="fixed_z", with_residual=False, data: KneeData | None = None):
    """The sweep row of the state at unknowns z (not solved: the residual is whatever it is);
    with ``with_residual`` also the residual (15,)."""
    r, _, st = knee.evaluate(z, flexion_rad, activation, derivatives=False, details=True, data=data)
    res = isometric_result(knee, task, flexion_rad, z, r, status, "", state=st, patella_unloaded=unloaded,
                           iterations=0, converged=True)
    row = isometric_columns(knee, res)
    return (r, row) if with_residual else row


# ----------------------------------------------------------------------------------------------
# one sample

@dataclass
class StudyContext:
    """What a worker needs to solve samples: the nominal model and its sweep, the solver."""

    key: str
    model: ModelParameters
    nominal: NominalSolution
    solver: str = "newton"
    options: SolverOptions = SolverOptions()


# parameter continuation: half of the way first, halved on failure down to 1/64 of it; each step from
# the secant through the last two solutions (from the last one on the first step)
PARAMETER_CONTINUATION = ContinuationRules(first_step=0.5, min_step=MIN_CONTINUATION_STEP, max_failures=None,
                                           predictor="secant")


def _solve_newton(knee, values, ctx, i):
    """Direct solve from the nominal solution, then parameter continuation. Returns
    (knee, result, note)."""
    nom = ctx.nominal
    task = IsometricTask(nom.task)
    phi = math.radians(nom.angles_deg[i])
    res = solve_isometric(knee, task, phi, nom.z[i], activation=nom.activation[i], options=ctx.options,
                          data=nominal_data(knee, nom, i))
    if res.converged:
        return knee, res, "direct"
    base = {p: ctx.model.get_value(p) for p in values}
    warm = {"snapshot": nom.warm[i]}
    knees = {}

    def solve(t, z):
        k = knees[t] = ctx.model.with_values({p: base[p] + t * (v - base[p]) for p, v in values.items()}).build()
        data = k.create_data()
        data.restore(warm["snapshot"])
        r = solve_isometric(k, task, phi, z, activation=nom.activation[i], options=ctx.options, data=data)
        if r.converged:
            warm["snapshot"] = data.snapshot()
        return r

    path = continuation(solve, [(0.0, nom.z[i])], 1.0, PARAMETER_CONTINUATION)
    if path.reached:
        return knees[1.0], path.result, f"parameter continuation ({path.solves} steps)"
    return knee, with_message(res, f"direct solve failed ({res.message}); parameter continuation from the nominal "
                                   f"values stalled at {path.t_reached:.3f} of the way"), "failed"


def _solve_hybr(knee, values, ctx, i):
    """Baseline: scipy.optimize.root (hybr, finite-difference Jacobian) on the scaled residual from
    the nominal solution (the tibial sub-system where the nominal patella is unloaded)."""
    from scipy.optimize import root
    nom = ctx.nominal
    task = IsometricTask(nom.task)
    phi = math.radians(nom.angles_deg[i])
    act = nom.activation[i]
    data = nominal_data(knee, nom, i)
    unloaded = bool(nom.unloaded[i])
    z0 = nom.z[i].copy()
    idx = UNLOADED_UNKNOWNS if unloaded else np.arange(15)
    scale = knee.scale[:len(idx)] if unloaded else knee.scale
    n_eq = 6 if unloaded else 15

    def f(y):
        z = z0.copy()
        z[idx] = y
        return scale * knee.evaluate(z, phi, act, derivatives=False, data=data)[0][:n_eq]

    sol = root(f, z0[idx], method="hybr", options={"xtol": 1e-12})
    z = z0.copy()
    z[idx] = sol.x
    r, _, st = knee.evaluate(z, phi, act, derivatives=False, details=True, data=data)
    if unloaded:
        r = np.concatenate([r[:6], np.zeros(9)])
        opts = ctx.options
        ok = bool(np.all(np.abs(r[:3]) <= opts.force_tol_N) and np.all(np.abs(r[3:6]) <= opts.moment_tol_Nm))
    else:
        ok = knee.converged(r, ctx.options)
    res = isometric_result(knee, task, phi, z, r, Status.CONVERGED if ok else "hybr_failed",
                           "hybr" if ok else f"hybr: {sol.message}", state=st, patella_unloaded=unloaded,
                           iterations=int(sol.nfev))
    return knee, res, "hybr"


def solve_sample(ctx: StudyContext, sample: int, values: dict) -> list[dict]:
    """Rows (one per angle) of one sample: the sweep columns plus sample, status and message. The
    perturbed knee is built once and solved at every angle (inner warm starts reset per angle)."""
    nom = ctx.nominal
    rows = []
    t0 = time.perf_counter()
    try:
        knee = ctx.model.with_values(values).build()
    except ParameterError as exc:
        return [_failed_row(sample, a, "invalid_parameters", str(exc)) for a in nom.angles_deg]
    build = time.perf_counter() - t0
    solver = _solve_hybr if ctx.solver == "hybr" else _solve_newton
    for i, a in enumerate(nom.angles_deg):
        t0 = time.perf_counter()
        try:
            k, res, note = solver(knee, values, ctx, i)
            row = isometric_columns(k, res)
            row["patella_unloaded"] = bool(res.patella_unloaded)
            row["start"] = note
            row["message"] = res.message
        except _FAILURES as exc:
            row = _failed_row(sample, a, "error", f"{type(exc).__name__}: {exc}")
        row["sample"] = sample
        row["flexion_deg"] = float(a)
        row["solve_time_s"] = time.perf_counter() - t0 + build / len(nom.angles_deg)
        rows.append(row)
    return rows


def _failed_row(sample, angle, status, message):
    return {"sample": sample, "flexion_deg": float(angle), "converged": False, "status": status, "message": message}


# ----------------------------------------------------------------------------------------------
# per-process registry (each worker receives a study once, through a dask worker plugin)

_STUDIES: dict[str, StudyContext] = {}


def register_study(ctx: StudyContext) -> None:
    _STUDIES[ctx.key] = ctx


def unregister_study(key: str) -> None:
    _STUDIES.pop(key, None)


def run_batch(key: str, batch: list) -> list[dict]:
    """Solve ``batch`` = [(sample index, {path: value}), ...] of the registered study ``key``."""
    ctx = _STUDIES.get(key)
    if ctx is None:
        raise Knee3dError(f"study {key[:12]} is not registered in this process (worker plugin missing)")
    rows = []
    for sample, values in batch:
        rows += solve_sample(ctx, sample, values)
    return rows
