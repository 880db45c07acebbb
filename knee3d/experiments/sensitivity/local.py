"""Local sensitivities at the nominal equilibrium, from the implicit function theorem.

At a converged equilibrium R(z*, p) = 0 (the 15 isometric equations at a fixed flexion angle and a
fixed activation) the solution moves with a parameter x as

    dz*/dx = -J^{-1} dR/dx,   J = dR/dz (the solver's exact Jacobian at z*),

and an output y(z, p) (any sweep column) as dy/dx = dy/dz dz*/dx + dy/dx|_z. Nothing is re-solved:

* dR/dx: central difference of the residual at the fixed z* with knees built at x0 +- h;
* dy/dx: one central difference of y along the tangent of the solution curve,
  (y(z* + h dz*/dx, x0 + h) - y(z* - h dz*/dx, x0 - h)) / 2h, i.e. both terms at once;

with h = ``rel_step`` (hi - lo) of the parameter's range. Where the nominal patella is unloaded
(flexion near extension, quadriceps slack) the equilibrium is the tibial sub-system (5 tibial
coordinates + pad force, ``UNLOADED_UNKNOWNS``) and its 6 x 6 Jacobian is used; columns that follow the
patella's kinematic seat there (patella pose, patellofemoral points, quadriceps lengths) are not
differentiated (NaN) and the angle's status says so.

The check: :func:`fd_sensitivities`, central differences of equilibria re-solved at x0 +- h.
Elasticity: e = (dy/dx) (dx/d lambda) / y for p = p0 (1 + lambda), i.e. the relative change of y per
relative change of the parameter (NaN where y = 0).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ...equilibrium import SolverOptions
from ...isometric import IsometricTask, implicit_derivative, solve_isometric
from ..columns import isometric_columns
from .model import ModelParameters
from .solve import UNLOADED_UNKNOWNS, NominalSolution, nominal_data, patella_pose_dependent, row_at
from .space import ParameterSpace

DEFAULT_REL_STEP = 1e-4
MAX_CONDITION = SolverOptions().max_condition  # the solver's own limit for a healthy equilibrium


@dataclass
class LocalSensitivities:
    space: ParameterSpace
    nominal: NominalSolution
    columns: list
    values: np.ndarray  # (n_angles, n_columns) nominal outputs
    derivative: np.ndarray  # (D, n_angles, n_columns): d column / d x
    status: list  # per angle
    steps: np.ndarray  # (D,) h in the unit of each parameter
    method: str = "ift"
    seconds: float = 0.0
    evaluations: int = 0
    notes: dict = field(default_factory=dict)


def _vector(row, columns):
    return np.array([float(row.get(c, np.nan)) if not isinstance(row.get(c), str) else np.nan for c in columns])


def _knees(model, space, j, h):
    p = space.parameters[j]
    x0 = p.nominal_x
    return [model.with_values(p.model_values(x0 + s * h)).build() for s in (1.0, -1.0)]


def _setup(space, nominal, rel_step):
    """(task, columns, nominal values (n_a, n_c), NaN derivative array (D, n_a, n_c), steps (D,),
    mask of the columns that follow the patella's pose) shared by both methods."""
    columns = nominal.output_columns
    values = np.array([_vector(r, columns) for r in nominal.rows])
    deriv = np.full((space.dimension, len(nominal.angles_deg), len(columns)), np.nan)
    steps = np.array([rel_step * (p.upper - p.lower) for p in space.parameters])
    pose_cols = np.array([patella_pose_dependent(c) for c in columns])
    return IsometricTask(nominal.task), columns, values, deriv, steps, pose_cols


def _central(ys, h, unloaded, pose_cols):
    """(y(+h) - y(-h)) / 2h; NaN in the patella-pose columns of an unloaded patella (not differentiated)."""
    d = (ys[0] - ys[1]) / (2 * h)
    if unloaded:
        d[pose_cols] = np.nan
    return d


def local_sensitivities(model: ModelParameters, space: ParameterSpace, nominal: NominalSolution,
                        rel_step: float = DEFAULT_REL_STEP, progress=None) -> LocalSensitivities:
    """d(every output column)/d(every parameter) at every angle of ``nominal``, by the IFT."""
    t_start = time.perf_counter()
    task, columns, values, deriv, steps, pose_cols = _setup(space, nominal, rel_step)
    knee0 = model.build()
    jac, status = [], []
    n_eval = 0
    for i, a in enumerate(nominal.angles_deg):
        phi = math.radians(a)
        _, J, _ = knee0.evaluate(nominal.z[i], phi, nominal.activation[i], data=nominal_data(knee0, nominal, i))
        n_eval += 1
        if nominal.unloaded[i]:
            cond = np.linalg.cond(knee0.scale[:6, None] * J[:6][:, UNLOADED_UNKNOWNS])
        else:
            cond = np.linalg.cond(knee0.scale[:, None] * J)
        if not np.isfinite(cond) or cond > MAX_CONDITION:
            jac.append(None)
            status.append(f"not differentiated: Jacobian condition {cond:.2e}")
            continue
        jac.append(J)
        status.append("ok (patella unloaded: tibial sub-system; patella-pose columns not differentiated)"
                      if nominal.unloaded[i] else "ok")
    for j in range(space.dimension):
        h = steps[j]
        kp, km = _knees(model, space, j, h)
        for i, a in enumerate(nominal.angles_deg):
            if jac[i] is None:
                continue
            phi = math.radians(a)
            z, act = nominal.z[i], nominal.activation[i]
            R, ys = [], []
            for k in (kp, km):
                r, row = row_at(k, task, phi, z, act, bool(nominal.unloaded[i]), with_residual=True,
                                data=nominal_data(k, nominal, i))
                R.append(r)
                ys.append(_vector(row, columns))
            n_eval += 2
            eqs = slice(0, 6) if nominal.unloaded[i] else slice(0, 15)
            if not np.array_equal(R[0][eqs], R[1][eqs]):
                # the equilibrium moves: outputs along the solution's tangent (z* +- h dz*/dx, x0 +- h)
                v = implicit_derivative(jac[i], (R[0] - R[1]) / (2 * h), bool(nominal.unloaded[i]))
                ys = []
                for k, s in ((kp, 1.0), (km, -1.0)):
                    ys.append(_vector(row_at(k, task, phi, z + s * h * v, act, bool(nominal.unloaded[i]),
                                             data=nominal_data(k, nominal, i)), columns))
                n_eval += 2
            # else: the parameter does not enter the equations here (e.g. a slack bundle's stiffness),
            # dz*/dx = 0 exactly and the rows at z* are already the answer
            deriv[j, i] = _central(ys, h, nominal.unloaded[i], pose_cols)
        if progress:
            progress(1)
    return LocalSensitivities(space, nominal, columns, values, deriv, status, steps, "ift",
                              time.perf_counter() - t_start, n_eval)


def fd_sensitivities(model: ModelParameters, space: ParameterSpace, nominal: NominalSolution,
                     rel_step: float = DEFAULT_REL_STEP, progress=None, options=None) -> LocalSensitivities:
    """The check and baseline: central differences of equilibria re-solved (Newton, from the nominal
    solution, nominal activation) at x0 +- h."""
    from ...equilibrium import SolverOptions
    options = options or SolverOptions()
    t_start = time.perf_counter()
    task, columns, values, deriv, steps, pose_cols = _setup(space, nominal, rel_step)
    status = ["ok"] * len(nominal.angles_deg)
    iterations = 0
    for j in range(space.dimension):
        h = steps[j]
        kp, km = _knees(model, space, j, h)
        for i, a in enumerate(nominal.angles_deg):
            phi = math.radians(a)
            ys = []
            for k in (kp, km):
                res = solve_isometric(k, task, phi, nominal.z[i], activation=nominal.activation[i], options=options,
                                      data=nominal_data(k, nominal, i))
                iterations += res.iterations
                if not res.converged:
                    status[i] = f"re-solve failed for {space.parameters[j].name}: {res.message}"
                    ys = None
                    break
                ys.append(_vector(isometric_columns(k, res), columns))
            if ys is None:
                continue
            deriv[j, i] = _central(ys, h, nominal.unloaded[i], pose_cols)
        if progress:
            progress(1)
    out = LocalSensitivities(space, nominal, columns, values, deriv, status, steps, "fd",
                             time.perf_counter() - t_start, iterations)
    out.notes["newton_iterations"] = iterations
    return out


def local_table(ls: LocalSensitivities, outputs, fd: LocalSensitivities | None = None) -> list[dict]:
    """One row per (output, parameter): nominal output, dy/dx, dy/dp (single-path parameters),
    elasticity, the linearized change over the parameter's range, status (and the FD check)."""
    rows = []
    col_index = {c: k for k, c in enumerate(ls.columns)}
    for o in outputs:
        c = col_index[o.column]
        nominal_series = ls.values[:, c]
        angles = o.nominal_angle_index(nominal_series)
        y0 = float(o.evaluate(nominal_series[None])[0])
        st = "; ".join(sorted({ls.status[i] for i in angles}))
        for j, p in enumerate(ls.space.parameters):
            d = float(np.mean(ls.derivative[j, angles, c]))
            e = d * p.dx_dlog / y0 if (y0 != 0 and np.isfinite(y0)) else float("nan")
            row = {"output": o.name, "parameter": p.name, "paths": " ".join(p.paths), "mode": p.mode,
                   "nominal_output": y0, "nominal_value": p.nominal[0] if len(p.paths) == 1 else float("nan"),
                   "derivative": d,
                   "derivative_per_unit": d / p.nominal[0] if (p.mode == "relative" and len(p.paths) == 1)
                   else (d if len(p.paths) == 1 else float("nan")),
                   "elasticity": e, "range_effect": d * (p.upper - p.lower),
                   "at_flexion_deg": " ".join(f"{ls.nominal.angles_deg[i]:g}" for i in angles),
                   "status": st if y0 != 0 else f"{st}; output is 0 at the nominal point (elasticity undefined)"}
            if fd is not None:
                f = float(np.mean(fd.derivative[j, angles, c]))
                row["fd_derivative"] = f
                scale = max(abs(f), abs(d))
                row["fd_rel_diff"] = abs(d - f) / scale if scale > 0 else 0.0
            rows.append(row)
    return rows
