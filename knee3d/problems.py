"""Problems on one knee: named unknowns and equations, one Newton solver, one continuation.

An :class:`EquilibriumProblem` says, for a :class:`~knee3d.model.KneeModel`, which coordinates are
free (the others prescribed), which constraint multipliers are unknowns, which generalized-force
rows and constraint equations must vanish, and with which inputs (activation, loads, gravity).
Its unknowns z = [q_free; lambda] and equations r = [tau_balanced(q, lambda); h(q, lambda)] come
in named blocks with units and tolerances; ``evaluate`` assembles every element through
``model.assemble`` and returns r and its exact Jacobian dr/dz:

    dr/dz = [[dtau/dq[balanced, free], G[balanced, :]], [dh/dq[:, free], dh/dlambda]]

(G: the generalized forces of unit multipliers). ``reduce`` fixes unknowns and drops equation
blocks (e.g. an unloaded patella: its pose and forces fixed, its equations dropped).

:func:`newton` solves any such problem (globalized Newton: step limits per unknown block,
Armijo backtracking on 0.5 |S r|^2 with S the blocks' merit scales, Levenberg-Marquardt steps when
the Newton step does not descend) and returns a :class:`Solution` with a :class:`Status`.
:func:`implicit_derivative` gives dz/dp at a solution; :func:`continuation` follows a solution
along a parameter (secant, tangent or Hermite predictors, step control, an optional fallback).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from . import chain
from .errors import ContactError, Knee3dError
from .model import KneeData, KneeModel


@dataclass(frozen=True)
class SolverOptions:
    force_tol_N: float = 1e-6
    moment_tol_Nm: float = 1e-7
    max_iterations: int = 60
    max_translation_step_m: float = 0.002
    max_rotation_step_rad: float = 0.05
    max_condition: float = 1e8  # healthy equilibria of the default knee sit near 1e3-1e5
    armijo: float = 1e-4
    min_step: float = 1.0 / 256


class Status(enum.StrEnum):
    """How a solve ended (the values are what tables print)."""

    CONVERGED = "converged"
    SINGULAR = "singular"  # the residual meets its tolerance but the Jacobian is singular
    MAX_ITERATIONS = "max_iterations"
    LINE_SEARCH_FAILED = "line_search_failed"
    EVALUATION_FAILED = "contact_failed"  # an element could not be evaluated at the start
    START_FAILED = "start_failed"  # no start could be built
    JUMPED = "jumped"  # converged, but on another branch than predicted (continuation)


@dataclass(frozen=True)
class Block:
    """A named block of unknowns or equations: ``size`` entries from ``start``, in ``unit``.

    Unknown blocks: ``kind`` is "translation", "rotation" (limited per Newton step) or "multiplier".
    Equation blocks: ``kind`` is "force", "moment" (tolerances from the SolverOptions) or
    "constraint" (its own ``tolerance``); ``merit_scale`` converts the residual to newtons in the
    merit function (a moment divided by a lever arm)."""

    name: str
    start: int
    size: int
    unit: str
    kind: str
    tolerance: float | None = None
    merit_scale: float = 1.0

    @property
    def slice(self) -> slice:
        return slice(self.start, self.start + self.size)


@dataclass(frozen=True)
class IterationRecord:
    iteration: int
    residual_norm: float
    step_length: float
    step_kind: str


class Evaluation:
    """The problem at one z: residual, Jacobian (or None), q, multipliers and the elements'
    evaluations (``acc.evaluations``)."""

    __slots__ = ("z", "q", "multipliers", "kin", "acc", "r", "J", "compiled")

    def __init__(self, z, q, multipliers, kin, acc, r, J, compiled: bool = False):
        self.z, self.q, self.multipliers, self.kin, self.acc, self.r, self.J = z, q, multipliers, kin, acc, r, J
        self.compiled = compiled  # True: residual and Jacobian only (no element evaluations)

    @property
    def evaluations(self) -> dict:
        if self.compiled:
            raise Knee3dError("a compiled evaluation has no element evaluations: evaluate with outputs=True")
        return self.acc.evaluations


def _blocks(names, sizes, units, kinds, tolerances=None, scales=None):
    out, start = [], 0
    for i, (n, s, u, k) in enumerate(zip(names, sizes, units, kinds)):
        out.append(Block(n, start, s, u, k, None if tolerances is None else tolerances[i],
                         1.0 if scales is None else scales[i]))
        start += s
    return tuple(out)


class Problem:
    """What :func:`newton` needs of a problem (subclass it for a new kind of problem).

    Attributes: ``model``, ``name``, ``unknown_blocks`` and ``equation_blocks`` (tuples of
    :class:`Block`), ``unknown_names``, ``equation_names``, ``merit_scale`` (n_equations,),
    ``recoverable`` (errors that shorten a Newton step). Methods: ``evaluate(data, z, derivatives)``
    returning an :class:`Evaluation` (``r``, ``J``, the elements' evaluations), ``converged(r,
    options)``, ``limit(dz, options)`` and ``q(z)``. The defaults here: every equation block within
    its ``tolerance``, no step limit.
    """

    model: KneeModel
    name: str = "problem"
    recoverable: tuple = (ContactError,)
    unknown_blocks: tuple = ()
    equation_blocks: tuple = ()

    @property
    def n_unknowns(self) -> int:
        return sum(b.size for b in self.unknown_blocks)

    @property
    def n_equations(self) -> int:
        return sum(b.size for b in self.equation_blocks)

    @property
    def unknown_names(self) -> tuple:
        return tuple(f"{b.name}[{i}]" if b.size > 1 else b.name for b in self.unknown_blocks for i in range(b.size))

    @property
    def equation_names(self) -> tuple:
        return tuple(f"{b.name}[{i}]" if b.size > 1 else b.name for b in self.equation_blocks for i in range(b.size))

    @property
    def merit_scale(self) -> np.ndarray:
        s = np.ones(self.n_equations)
        for b in self.equation_blocks:
            s[b.slice] = b.merit_scale
        return s

    def evaluate(self, data: KneeData, z, derivatives: bool = True, outputs: bool = True) -> Evaluation:
        raise NotImplementedError

    def solver_evaluate(self, data: KneeData, z) -> Evaluation:
        """The evaluation :func:`newton` iterates on (residual and Jacobian; a compiled one without
        outputs where the problem has it: :meth:`with_outputs` then gives the solution's)."""
        return self.evaluate(data, z)

    def with_outputs(self, data: KneeData, ev: Evaluation) -> Evaluation:
        """``ev`` with its elements' evaluations (an evaluation of :meth:`solver_evaluate` may lack them)."""
        return self.evaluate(data, ev.z) if ev.compiled else ev

    def compiled_newton(self, data: KneeData, z0, options: SolverOptions):
        """Newton's steps from ``z0`` in compiled code, or None where the problem has none (see
        :meth:`EquilibriumProblem.compiled_newton`)."""
        return None

    def converged(self, r, options: SolverOptions) -> bool:
        return all(np.abs(r[b.slice]).max() <= b.tolerance for b in self.equation_blocks)

    def limit(self, dz, options: SolverOptions):
        return dz

    def q(self, z) -> np.ndarray:
        raise NotImplementedError

    def named(self, vector, blocks) -> dict:
        return {b.name: np.asarray(vector)[b.slice].copy() for b in blocks}


class EquilibriumProblem(Problem):
    """Static equilibrium of ``model`` (see the module docstring).

    ``free``: names of the coordinates solved for (in z order); ``prescribed``: {coordinate name:
    value} (every other coordinate is 0); ``balanced``: coordinates whose generalized-force rows
    are equations (default: the free ones); ``multipliers``: names of the model's multipliers that
    are unknowns (default: all), the others fixed at ``fixed_multipliers`` (default 0);
    ``equations``: names of the model's constraint equations kept (default: all); ``inputs``: the
    elements' inputs; ``moment_scale_m``: per body, the lever arm that turns its moment residuals
    into newtons in the merit function; ``recoverable``: errors of an element at a trial point that
    shorten a Newton step instead of ending the solve.
    """

    def __init__(self, model: KneeModel, free: Sequence[str], prescribed: dict | None = None,
                 balanced: Sequence[str] | None = None, multipliers: Sequence[str] | None = None,
                 fixed_multipliers: dict | None = None, equations: Sequence[str] | None = None,
                 inputs: dict | None = None, moment_scale_m: dict | None = None,
                 recoverable: tuple = (ContactError,), name: str = "equilibrium"):
        self.model = model
        self.name = name
        self.inputs = dict(inputs or {})
        self.recoverable = tuple(recoverable)
        self.moment_scale_m = dict(moment_scale_m or {})
        self.free_names = tuple(free)
        self.balanced_names = tuple(self.free_names if balanced is None else balanced)
        self.multiplier_unknowns = tuple(model.multiplier_names if multipliers is None else multipliers)
        self.equation_keep = tuple(model.equation_names if equations is None else equations)
        self.prescribed = dict(prescribed or {})
        self.fixed_multipliers = dict(fixed_multipliers or {})
        for n in self.multiplier_unknowns + tuple(self.fixed_multipliers):
            if n not in model.multiplier_names:
                raise Knee3dError(f"{name}: unknown multiplier {n!r}; the model has {', '.join(model.multiplier_names)}")
        for n in self.equation_keep:
            if n not in model.equation_names:
                raise Knee3dError(f"{name}: unknown equation {n!r}; the model has {', '.join(model.equation_names)}")
        self.free = model.coordinates(self.free_names)
        self.balanced = model.coordinates(self.balanced_names)
        both = set(self.free_names) & set(self.prescribed)
        if both:
            raise Knee3dError(f"{name}: coordinates both free and prescribed: {', '.join(sorted(both))}")
        self.q_template = np.zeros(model.nq)
        for n, v in self.prescribed.items():
            self.q_template[model.coordinate(n)] = v
        mnames = model.multiplier_names
        self.multiplier_index = np.array([mnames.index(n) for n in self.multiplier_unknowns], np.int64)
        self.lambda_template = np.zeros(len(mnames))
        for n, v in self.fixed_multipliers.items():
            self.lambda_template[mnames.index(n)] = v
        self.equation_index = np.array([model.equation_names.index(n) for n in self.equation_keep], np.int64)
        self.n_free = len(self.free)
        self.unknown_blocks = self._unknown_blocks()
        self.equation_blocks = self._equation_blocks()
        self._n = (self.n_free + len(self.multiplier_index), len(self.balanced) + len(self.equation_index))
        self._merit_scale = Problem.merit_scale.fget(self)
        self._translation = np.concatenate([np.arange(b.start, b.start + b.size) for b in self.unknown_blocks
                                            if b.kind == "translation"] + [np.zeros(0, np.int64)])
        self._rotation = np.concatenate([np.arange(b.start, b.start + b.size) for b in self.unknown_blocks
                                         if b.kind == "rotation"] + [np.zeros(0, np.int64)])
        nq, nm = model.nq, len(model.multiplier_names)
        rows, eqs, mi = self.balanced, self.equation_index, self.multiplier_index
        # flat indices of the Jacobian's four blocks in the accumulator's arrays (taken once)
        self._take = ((rows[:, None] * nq + self.free[None, :]).ravel(), (rows[:, None] * nm + mi[None, :]).ravel(),
                      (eqs[:, None] * nq + self.free[None, :]).ravel(), (eqs[:, None] * nm + mi[None, :]).ravel())
        self._force_rows = [b.slice for b in self.equation_blocks if b.kind == "force"]
        self._moment_rows = [b.slice for b in self.equation_blocks if b.kind == "moment"]
        self._constraint_rows = [(b.slice, b.tolerance) for b in self.equation_blocks if b.kind == "constraint"]

    @property
    def n_unknowns(self) -> int:
        return self._n[0]

    @property
    def n_equations(self) -> int:
        return self._n[1]

    @property
    def unknown_names(self) -> tuple:
        return self.free_names + self.multiplier_unknowns

    @property
    def equation_names(self) -> tuple:
        return self.balanced_names + self.equation_keep

    @property
    def merit_scale(self) -> np.ndarray:
        return self._merit_scale

    # -- blocks ---------------------------------------------------------------------------------
    def _coordinate_groups(self, names):
        """Contiguous runs of coordinates of one body and kind: [(body, kind, count)]."""
        kin = self.model.kinematics
        groups = []
        for n in names:
            i = self.model.coordinate(n)
            body = next(b for b in kin.body_names[1:] if kin.body_columns(b).start <= i < kin.body_columns(b).stop)
            kind = "translation" if i - kin.body_columns(body).start < 3 else "rotation"
            if groups and groups[-1][:2] == (body, kind):
                groups[-1] = (body, kind, groups[-1][2] + 1)
            else:
                groups.append((body, kind, 1))
        return groups

    def _unknown_blocks(self):
        g = self._coordinate_groups(self.free_names)
        names = [f"{b}_{k}" for b, k, _ in g]
        sizes = [c for _, _, c in g]
        units = ["m" if k == "translation" else "rad" for _, k, _ in g]
        kinds = [k for _, k, _ in g]
        for el in self.model.elements:
            mine = [n for n in el.multipliers if n in self.multiplier_unknowns]
            if mine:
                names.append(el.name)
                sizes.append(len(mine))
                units.append("N")
                kinds.append("multiplier")
        return _blocks(names, sizes, units, kinds)

    def _equation_blocks(self):
        g = self._coordinate_groups(self.balanced_names)
        names = [f"{b}_{'force' if k == 'translation' else 'moment'}" for b, k, _ in g]
        sizes = [c for _, _, c in g]
        units = ["N" if k == "translation" else "N m" for _, k, _ in g]
        kinds = ["force" if k == "translation" else "moment" for _, k, _ in g]
        tols = [None] * len(g)
        scales = [1.0 if k == "translation" else 1.0 / self.moment_scale_m.get(b, 1.0) for b, k, _ in g]
        for el in self.model.elements:
            mine = [eq for eq in el.equations if eq.name in self.equation_keep]
            for eq in mine:
                names.append(eq.name)
                sizes.append(1)
                units.append(eq.unit)
                kinds.append("constraint")
                tols.append(eq.tolerance)
                scales.append(1.0)
        return _blocks(names, sizes, units, kinds, tols, scales)

    def block(self, name: str) -> Block:
        for b in self.unknown_blocks + self.equation_blocks:
            if b.name == name:
                return b
        raise Knee3dError(f"{self.name}: no block {name!r}")

    # -- maps -----------------------------------------------------------------------------------
    def q(self, z) -> np.ndarray:
        q = self.q_template.copy()
        q[self.free] = z[:self.n_free]
        return q

    def multipliers(self, z) -> np.ndarray:
        lam = self.lambda_template.copy()
        lam[self.multiplier_index] = z[self.n_free:]
        return lam

    def z_from(self, q, multipliers=None) -> np.ndarray:
        """The unknowns of this problem taken from a configuration and multipliers."""
        lam = self.lambda_template if multipliers is None else np.asarray(multipliers, float)
        return np.concatenate([np.asarray(q, float)[self.free], lam[self.multiplier_index]])

    def with_inputs(self, **inputs) -> "EquilibriumProblem":
        new = self._copy()
        new.inputs = {**self.inputs, **inputs}
        return new

    def with_prescribed(self, **values) -> "EquilibriumProblem":
        """The same problem with prescribed coordinates at other values (a cheap copy)."""
        new = self._copy()
        new.prescribed = {**self.prescribed, **values}
        new.q_template = self.q_template.copy()
        for n, v in values.items():
            if n not in self.prescribed:
                raise Knee3dError(f"{self.name}: {n!r} is not a prescribed coordinate")
            new.q_template[self.model.coordinate(n)] = v
        return new

    def _copy(self):
        new = EquilibriumProblem.__new__(EquilibriumProblem)
        new.__dict__.update(self.__dict__)
        return new

    def reduce(self, fixed: dict, drop: Sequence[str], name: str | None = None) -> "EquilibriumProblem":
        """This problem with the unknowns in ``fixed`` ({coordinate or multiplier name: value})
        held at their values and removed, and the equation blocks named in ``drop`` removed."""
        free = [n for n in self.free_names if n not in fixed]
        mult = [n for n in self.multiplier_unknowns if n not in fixed]
        prescribed = {**self.prescribed, **{n: v for n, v in fixed.items() if n in self.free_names}}
        fixed_mult = {**self.fixed_multipliers, **{n: v for n, v in fixed.items() if n in self.multiplier_unknowns}}
        unknown = set(fixed) - set(self.free_names) - set(self.multiplier_unknowns)
        if unknown:
            raise Knee3dError(f"{self.name}: cannot fix {', '.join(sorted(unknown))}: not unknowns of this problem")
        dropped = set(drop)
        blocks = {b.name: b for b in self.equation_blocks}
        missing = dropped - set(blocks)
        if missing:
            raise Knee3dError(f"{self.name}: no equation blocks {', '.join(sorted(missing))}")
        rows = set()
        for n in dropped:
            rows.update(range(blocks[n].start, blocks[n].start + blocks[n].size))
        keep_balanced = [n for i, n in enumerate(self.balanced_names) if i not in rows]
        keep_eq = [n for i, n in enumerate(self.equation_keep) if len(self.balanced_names) + i not in rows]
        return EquilibriumProblem(self.model, free, prescribed, keep_balanced, mult, fixed_mult, keep_eq, self.inputs,
                                  self.moment_scale_m, self.recoverable, name or f"{self.name} (reduced)")

    # -- evaluation -----------------------------------------------------------------------------
    def evaluate(self, data: KneeData, z, derivatives: bool = True, outputs: bool = True,
                 compiled: bool | None = None) -> Evaluation:
        """Residual and (with ``derivatives``) its exact Jacobian at ``z``: by the model's compiled
        assembly (``KneeModel.assemble_compiled``: the same sums in one call; with ``outputs`` the
        elements' evaluations built from their kernels' outputs, without them none:
        ``Evaluation.compiled``) or by the elements' methods. ``compiled``: None chooses the faster,
        the compiled assembly without outputs and the elements' methods with them (building the
        outputs from the kernels' buffers costs more than the methods' own evaluation); True or False
        forces one. Where a kernel cannot finish, the elements' methods evaluate (they restart their
        inner solvers or raise)."""
        z = np.asarray(z, float)
        q = self.q(z)
        lam = self.multipliers(z)
        acc = None
        model = self.model
        if compiled is None:
            compiled = not outputs
        if compiled and (model.compiled_outputs if outputs else model.compiled is not None):
            kin, acc, status = model.assemble_compiled(data, q, lam, self.inputs, derivatives, outputs)
            if status:
                acc = None
        if acc is None or outputs:
            if acc is None:
                kin, acc = model.assemble(data, q, lam, self.inputs, derivatives)
            keep = acc
        else:
            keep = None  # (the compiled accumulator is reused by the next call)
        rows, eqs = self.balanced, self.equation_index
        r = np.concatenate([acc.tau[rows], acc.constraint[eqs]])
        J = None
        if derivatives:
            J = np.empty((self.n_equations, self.n_unknowns))
            nb, nf, ne, nm = len(rows), self.n_free, len(eqs), self.n_unknowns - self.n_free
            t0, t1, t2, t3 = self._take
            J[:nb, :nf] = acc.dtau_dq.take(t0).reshape(nb, nf)
            if nm:
                J[:nb, nf:] = acc.unit_force.take(t1).reshape(nb, nm)
            if ne:
                J[nb:, :nf] = acc.dconstraint_dq.take(t2).reshape(ne, nf)
                if nm:
                    J[nb:, nf:] = acc.dconstraint_dmultiplier.take(t3).reshape(ne, nm)
        return Evaluation(z, q, lam, kin, keep, r, J, keep is None)

    def solver_evaluate(self, data: KneeData, z) -> Evaluation:
        return self.evaluate(data, z, True, outputs=False)

    def compiled_newton(self, data: KneeData, z0, options: SolverOptions):
        """:func:`newton`'s Newton steps from ``z0`` in one compiled call (the model's generated
        Newton: its compiled assembly, kinematics and the same step limits, Armijo test and
        convergence test), or None where the model has no compiled assembly. Returns (code, z, r, J,
        accepted, norms, alphas): code 1 converged, 2 out of iterations, 3 handed back at the
        accepted point z (the next step needs what only :func:`newton` does), -1 the first
        evaluation needs the elements' methods; ``accepted`` steps with their norms and step lengths."""
        solve = _compiled_newton(self.model)
        if solve is None:
            return None
        c = self.__dict__.get("_compiled_arrays")
        if c is None or c[0] is not options:
            tol = np.empty(self.n_equations)
            for b in self.equation_blocks:
                tol[b.slice] = (options.force_tol_N if b.kind == "force" else options.moment_tol_Nm
                                if b.kind == "moment" else b.tolerance)
            c = self._compiled_arrays = (options, tol)
        tol = c[1]
        n, m = self.n_unknowns, self.n_equations
        z_out, r_out, J_out = np.empty(n), np.empty(m), np.empty((m, n))
        norms, alphas = np.empty(options.max_iterations + 1), np.empty(options.max_iterations + 1)
        _, acc = data.compiled_accumulator()
        code, accepted = solve(np.asarray(z0, float), self.q_template, self.free, self.lambda_template,
                               self.multiplier_index, self.balanced, self.equation_index, tol, self._merit_scale,
                               self._translation, self._rotation, options.max_translation_step_m,
                               options.max_rotation_step_rad, options.armijo, options.min_step,
                               options.max_iterations, data.compiled_bodies(), acc, norms, alphas, z_out, r_out, J_out,
                               *data.kernel_arguments(self.inputs, self.model))
        if code < 0:
            return (code,)
        return code, z_out, r_out, J_out, accepted, norms, alphas

    def compiled_evaluation(self, data: KneeData, z, r, J) -> Evaluation:
        """The compiled evaluation at ``z`` (its residual and Jacobian given) that :meth:`compiled_newton`
        ended at."""
        q, lam = self.q(z), self.multipliers(z)
        kin = self.model.kinematics.compute(q, True, self.model.patella_derivatives, data=data.pin)
        return Evaluation(z, q, lam, kin, None, r, J, True)

    def with_outputs(self, data: KneeData, ev: Evaluation) -> Evaluation:
        """``ev`` with the elements' evaluations: from the kernels' outputs when ``ev`` is the data's
        last compiled evaluation (nothing is evaluated again), else by evaluating at ``ev.z``."""
        if not ev.compiled:
            return ev
        if not self.model.compiled_outputs:
            return self.evaluate(data, ev.z, ev.J is not None)
        acc = self.model.outputs_of_last(data, ev.kin, ev.multipliers, self.inputs, ev.J is not None)
        return Evaluation(ev.z, ev.q, ev.multipliers, ev.kin, acc, ev.r, ev.J)

    def converged(self, r, options: SolverOptions) -> bool:
        """Every equation block within its tolerance (forces, moments: the options'; constraints: theirs)."""
        for s in self._force_rows:  # (written so that a NaN residual is not converged)
            if not np.abs(r[s]).max() <= options.force_tol_N:
                return False
        for s in self._moment_rows:
            if not np.abs(r[s]).max() <= options.moment_tol_Nm:
                return False
        for s, tol in self._constraint_rows:
            if not np.abs(r[s]).max() <= tol:
                return False
        return True

    def limit(self, dz, options: SolverOptions):
        """A Newton step scaled so that no translation exceeds ``max_translation_step_m`` and no
        rotation ``max_rotation_step_rad`` (multipliers are not limited)."""
        worst = 0.0
        if self._translation.size:
            worst = np.abs(dz[self._translation]).max() / options.max_translation_step_m
        if self._rotation.size:
            worst = max(worst, np.abs(dz[self._rotation]).max() / options.max_rotation_step_rad)
        return dz / worst if worst > 1.0 else dz

    def dresidual_dinput(self, ev: Evaluation, name: str) -> np.ndarray:
        """dr/du (n_equations, n) of the residual with respect to the input ``name`` (e.g. the muscles'
        ``activation``) at fixed z, from an evaluation by the elements' methods with derivatives (the
        accumulator's ``dtau_dinputs``; the constraint equations do not depend on the inputs)."""
        d = None if ev.compiled or ev.acc is None else ev.acc.dtau_dinputs.get(name)
        if d is None:
            raise Knee3dError(f"{self.name}: no d tau/d {name} in this evaluation (an element with that input, "
                              f"evaluated with derivatives by the elements' methods: evaluate(..., compiled=False))")
        return np.vstack([d[self.balanced], np.zeros((len(self.equation_index), d.shape[1]))])

    def tangent(self, at, coordinate: str) -> np.ndarray:
        """dz/dp along the prescribed ``coordinate`` p at a solution: -(dr/dz)^-1 dr/dp (implicit
        function theorem), ``at`` a converged :class:`Solution` or an :class:`Evaluation` with its
        Jacobian. dr/dp is exact and costs no evaluation: the accumulator's column of p
        (``dtau_dq[balanced, p]``, ``dconstraint_dq[kept equations, p]``). Returns (n_unknowns,), each
        unknown's unit per unit of p (rad or m)."""
        if isinstance(at, Solution):
            if not at.converged:
                raise Knee3dError(f"{self.name}: a tangent needs a converged solution (status {at.status})")
            at = at.evaluation
        if at is None or at.J is None:
            raise Knee3dError(f"{self.name}: a tangent needs an evaluation with its Jacobian")
        if coordinate in self.free_names or coordinate not in self.model.coordinate_names:
            raise Knee3dError(f"{self.name}: {coordinate!r} is not a prescribed coordinate; prescribed: "
                              f"{', '.join(n for n in self.model.coordinate_names if n not in self.free_names)}")
        c = self.model.coordinate(coordinate)
        acc = at.acc
        dr_dp = np.concatenate([acc.dtau_dq[self.balanced, c], acc.dconstraint_dq[self.equation_index, c]])
        return -np.linalg.solve(at.J, dr_dp)


@dataclass
class Solution:
    """What :func:`newton` found: ``status``, the unknowns ``z`` and residual ``r`` (also by block:
    ``unknowns()``, ``residuals()``), the iterations' log, the scaled Jacobian's condition number at
    convergence, and the last evaluation (at ``z``), whose element evaluations give the outputs."""

    problem: Problem
    status: Status
    message: str
    z: np.ndarray
    r: np.ndarray
    log: tuple = field(default=(), repr=False)
    condition: float = float("nan")
    evaluation: Evaluation | None = field(default=None, repr=False)

    @property
    def converged(self) -> bool:
        return self.status == Status.CONVERGED

    @property
    def iterations(self) -> int:
        return len(self.log)

    @property
    def q(self) -> np.ndarray:
        return self.problem.q(self.z)

    def unknowns(self) -> dict:
        return self.problem.named(self.z, self.problem.unknown_blocks)

    def residuals(self) -> dict:
        return self.problem.named(self.r, self.problem.equation_blocks)

    def residual_norm(self) -> float:
        """|S r| (N), S the blocks' merit scales; inf where the residual is not finite."""
        return float(np.linalg.norm(self.problem.merit_scale * self.r)) if np.all(np.isfinite(self.r)) else float("inf")

    def outputs(self) -> dict:
        """Every element's named outputs at the solution (the model's columns)."""
        if self.evaluation is None or self.evaluation.compiled:
            return {}
        return self.problem.model.columns(self.evaluation.evaluations)


def newton(problem: Problem, data: KneeData, z0, options: SolverOptions = SolverOptions()) -> Solution:
    """Globalized Newton on ``problem`` from ``z0`` (module docstring).

    The step solves J dz = -r, is limited per unknown block, and is accepted by a backtracking
    Armijo line search on 0.5 |S r|^2; when the Newton step does not descend, Levenberg-Marquardt
    steps with growing damping are tried. A converged point whose scaled Jacobian has a condition
    number above ``options.max_condition`` is reported as ``singular``. Errors in
    ``problem.recoverable`` raised at a trial point shorten the step; raised at the start they end
    the solve (``EVALUATION_FAILED``, with the element's message).
    """
    opts = options
    scale = problem.merit_scale
    z = np.array(z0, float)
    n = z.size
    if n != problem.n_unknowns:
        raise Knee3dError(f"{problem.name}: start has {n} unknowns, the problem {problem.n_unknowns} "
                          f"({', '.join(problem.unknown_names)})")
    log = []
    status, message = Status.MAX_ITERATIONS, f"no convergence in {opts.max_iterations} iterations"
    lam = 0.0
    cond = np.inf
    recoverable = problem.recoverable
    start = 0
    # the Newton steps in one compiled call where the problem has one: it hands back (at the same
    # iteration, with the same accepted point) what only this loop does: LM steps, evaluations that
    # need the elements' methods (restarts, errors), a singular Newton system
    fast = problem.compiled_newton(data, z, opts)
    if fast is not None and fast[0] >= 0:
        code, z, r, Jr, accepted, norms, alphas = fast
        log = [IterationRecord(i + 1, float(norms[i]), float(alphas[i]), "newton") for i in range(accepted)]
        ev = problem.compiled_evaluation(data, z, r, Jr)
        # handed back (3): the kernels' buffers hold a later trial point's outputs, not z's
        last = ev if code != 3 else None
        start = accepted
    else:
        try:
            ev = last = problem.solver_evaluate(data, z)
        except recoverable as exc:
            return Solution(problem, Status.EVALUATION_FAILED, str(exc), z, np.full(problem.n_equations, np.inf), (),
                            cond)
        r, Jr = ev.r, ev.J
    for it in range(start, opts.max_iterations + 1):
        rs = scale * r
        merit = 0.5 * rs @ rs
        if problem.converged(r, opts):
            cond = np.linalg.cond(scale[:, None] * Jr)
            if cond > opts.max_condition:
                status, message = Status.SINGULAR, (f"residual meets tolerance but the Jacobian is singular "
                                                    f"(condition {cond:.2e}): the equilibrium is not unique")
            else:
                status, message = Status.CONVERGED, "converged"
            break
        if it == opts.max_iterations:
            break
        accepted = False
        for kind in ("newton",) + ("lm",) * 6:
            if kind == "newton":
                try:
                    dz = np.linalg.solve(Jr, -r)
                except np.linalg.LinAlgError:
                    continue
                if not np.all(np.isfinite(dz)):
                    continue
            else:
                A = scale[:, None] * Jr
                lam = max(lam * 10.0, 1e-6 * (np.trace(A.T @ A) / n + 1e-12))
                dz = np.linalg.solve(A.T @ A + lam * np.eye(n), -A.T @ rs)
            dz = problem.limit(dz, opts)
            slope = rs @ (scale * (Jr @ dz))
            if slope >= 0:
                continue
            alpha = 1.0
            while alpha >= opts.min_step:
                zt = z + alpha * dz
                last = None
                try:
                    evt = last = problem.solver_evaluate(data, zt)
                except recoverable:
                    alpha *= 0.5
                    continue
                rts = scale * evt.r
                if 0.5 * rts @ rts <= merit + opts.armijo * alpha * slope:
                    accepted = True
                    break
                alpha *= 0.5
            if accepted:
                z, ev = zt, evt
                r, Jr = ev.r, ev.J
                log.append(IterationRecord(it + 1, float(np.linalg.norm(scale * r)), float(alpha), kind))
                if kind == "newton":
                    lam = 0.0
                break
        if not accepted:
            status, message = Status.LINE_SEARCH_FAILED, "no step reduced the residual (line search and LM failed)"
            break
    if ev.compiled:  # the elements' evaluations at z, for the outputs: from the kernels' outputs where z
        # was the last point evaluated, else by evaluating there again (a failed line search)
        try:
            ev = problem.with_outputs(data, ev) if last is ev else problem.evaluate(data, z)
        except recoverable:  # (then the solution has no outputs: Solution.evaluation.compiled)
            pass
        r = ev.r
    return Solution(problem, status, message, z, r, tuple(log), float(cond), ev)


def implicit_derivative(solution, dresidual_dp: np.ndarray) -> np.ndarray:
    """dz/dp = -(dr/dz)^-1 dr/dp (implicit function theorem) at a converged :class:`Solution` (its
    last evaluation's exact Jacobian) or at a given Jacobian dr/dz (an array); ``dresidual_dp``
    (n_equations, n_p): the residual's partial derivatives at fixed z."""
    if isinstance(solution, Solution):
        if not solution.converged:
            raise Knee3dError(f"{solution.problem.name}: dz/dp needs a converged solution (status {solution.status})")
        jacobian = solution.evaluation.J
    else:
        jacobian = np.asarray(solution, float)
    return -np.linalg.solve(jacobian, np.asarray(dresidual_dp, float))


# ----------------------------------------------------------------------------------------------
# continuation: predictor-corrector (the predictors "last", "secant", "tangent" and "hermite", the
# tangents from EquilibriumProblem.tangent, step halving on failure, step control by predicted error)

PREDICTORS = ("last", "secant", "tangent", "hermite")


@dataclass(frozen=True)
class ContinuationRules:
    """How :func:`continuation` steps from a solved parameter value toward a target.

    ``schedule``: fixed intermediate values to visit in order (then no step control: the first
    failure ends the walk); otherwise the first step is ``first_step`` (default: the whole way),
    at most ``max_step``, multiplied by ``grow`` after a success and halved after a failure, at
    most ``max_failures`` times (or until it is below ``min_step``), in at most ``max_steps``
    solves. ``retry_from_last``: a predicted start that fails is retried from the last solution
    before the step counts as failed.

    ``predictor``, the start of each solve: "last" (the last solution), "secant" (the line through
    the last two solutions), "tangent" (first order from the last solution and its tangent dz/dt),
    "hermite" (the cubic Hermite through the last two solutions and their tangents). Where its data
    are missing a predictor falls back to the next simpler one (hermite -> tangent -> secant ->
    last): from one solved point with its tangent, "hermite" takes a tangent step. Tangents come
    from the ``tangent`` callable of :func:`continuation`.

    ``error_tol``: step control by predicted error (None: off; it needs tangents). The error
    estimate of a step to t is e = max |z_hermite(t) - z_tangent(t)| / scale (with one tangent:
    |z_secant(t) - z_tangent(t)| / scale; scale: continuation's ``error_scale``, per unknown),
    which grows as h^2 with the step h (both predictions agree to first order). A step whose
    estimate exceeds ``error_tol`` is shortened to h sqrt(error_tol / e) (not below ``min_step``)
    before it is tried; so a step grows (by ``grow`` after each success) only while the path is
    straight enough for its predictor."""

    schedule: tuple | None = None
    first_step: float | None = None
    max_step: float | None = None
    grow: float = 1.0
    max_failures: int | None = 3
    min_step: float = 0.0
    max_steps: int = 10_000
    predictor: str = "secant"
    retry_from_last: bool = False
    error_tol: float | None = None

    def __post_init__(self):
        if self.predictor not in PREDICTORS:
            raise Knee3dError(f"continuation predictor {self.predictor!r}; valid: {', '.join(PREDICTORS)}")
        if self.error_tol is not None and not self.error_tol > 0:
            raise Knee3dError(f"continuation error_tol must be > 0, got {self.error_tol}")


@dataclass
class ContinuationPath:
    """The walk: ``result`` (the last solve: at the target when ``reached``), the last parameter
    value solved (``t_reached``), the accepted (t, z) history, the tangents dz/dt at those points
    (None where unknown) and the number of solves."""

    result: object
    reached: bool
    t_reached: float
    history: list
    solves: int
    t_failed: float | None = None  # the value of the last failed attempt (None if none failed)
    tangents: list = field(default_factory=list)

    @property
    def last_z(self):
        return self.history[-1][1]

    @property
    def last_tangent(self):
        """dz/dt at the last accepted point (None if unknown)."""
        return self.tangents[-1] if self.tangents else None


def _predictions(history, tangents, t) -> dict:
    """Every prediction of z(t) the data allow: "last", "secant", "tangent", "hermite"."""
    t1, z1 = history[-1]
    m1 = tangents[-1] if tangents else None
    out = {"last": np.array(z1, float)}
    if len(history) >= 2:
        t0, z0 = history[-2]
        h = t1 - t0
        if abs(h) > 1e-15:
            out["secant"] = z1 + (z1 - z0) * (t - t1) / h
            m0 = tangents[-2] if len(tangents) >= 2 else None
            if m0 is not None and m1 is not None:
                # cubic Hermite on [t0, t1] in s = (t - t0) / h, evaluated (extrapolated) at t
                s = (t - t0) / h
                s2, s3 = s * s, s * s * s
                out["hermite"] = ((2 * s3 - 3 * s2 + 1) * z0 + (s3 - 2 * s2 + s) * h * m0
                                  + (-2 * s3 + 3 * s2) * z1 + (s3 - s2) * h * m1)
    if m1 is not None:
        out["tangent"] = z1 + m1 * (t - t1)
    return out


_FALLBACK = {"hermite": ("hermite", "tangent", "secant", "last"), "tangent": ("tangent", "secant", "last"),
             "secant": ("secant", "last"), "last": ("last",)}


def predict(history, t, predictor, tangents=()):
    """z predicted at t by ``predictor`` (or the next simpler one where its data are missing)."""
    preds = _predictions(history, list(tangents), t)
    return next(preds[k] for k in _FALLBACK[predictor] if k in preds)


def _predicted_error(history, tangents, t, scale):
    """The step-control estimate (:class:`ContinuationRules`) at t, or None without a tangent."""
    preds = _predictions(history, tangents, t)
    if "tangent" not in preds:
        return None
    other = preds.get("hermite", preds.get("secant"))
    if other is None:
        return None
    return float(np.max(np.abs(other - preds["tangent"]) / scale))


def continuation(solve: Callable, history: list, target: float, rules: ContinuationRules = ContinuationRules(),
                 accept: Callable | None = None, fallback: Callable | None = None,
                 on_accept: Callable | None = None, tangent: Callable | None = None,
                 error_scale=None) -> ContinuationPath:
    """Follow a solution from the last of ``history`` ([(t, z) or (t, z, dz/dt), ...], solved) to
    ``target``.

    ``solve(t, z_start)`` returns a result with ``converged`` and ``z``; ``accept(result, z_pred)``
    (optional) may refuse a converged result (e.g. one that jumped to another branch): it then
    counts as a failure; ``fallback(t)`` (optional) is tried when the step would fail for the last
    time, and its result used if it converged; ``on_accept(t, result)`` is called after each
    accepted step; ``tangent(t, result)`` (optional) returns dz/dt at an accepted result (or None)
    for the "tangent" and "hermite" predictors and the step control; ``error_scale`` (scalar or per
    unknown, default 1): the unknowns' scale of that control (:class:`ContinuationRules`). Returns a
    :class:`ContinuationPath`.
    """
    hist, tans = [], []
    for entry in history:
        hist.append((float(entry[0]), np.array(entry[1], float)))
        tans.append(None if len(entry) < 3 or entry[2] is None else np.array(entry[2], float))
    if not hist:
        raise Knee3dError("continuation needs a solved start")
    scale = 1.0 if error_scale is None else np.asarray(error_scale, float)
    solves = 0
    result = None

    def path(result, reached, t_failed=None):
        return ContinuationPath(result, reached, hist[-1][0], hist, solves, t_failed, tans)

    def attempt(t):
        nonlocal solves
        z_pred = predict(hist, t, rules.predictor, tans)
        res = solve(t, z_pred)
        solves += 1
        ok = res.converged and (accept is None or accept(res, z_pred))
        if not ok and rules.retry_from_last:
            res2 = solve(t, hist[-1][1])
            solves += 1
            if res2.converged and (accept is None or accept(res2, z_pred)):
                return res2, True
            res = res2
        return res, ok

    def accepted(t, res):
        hist.append((t, res.z.copy()))
        tans.append(None if tangent is None else tangent(t, res))
        if on_accept:
            on_accept(t, res)

    if rules.schedule is not None:
        for t in list(rules.schedule):
            result, ok = attempt(float(t))
            if not ok:
                return path(result, False, float(t))
            accepted(float(t), result)
        return path(result, abs(hist[-1][0] - target) < 1e-12)

    t_last = hist[-1][0]
    span = target - t_last
    if abs(span) < 1e-15:
        return path(None, True)
    direction = np.sign(span)
    step = abs(span) if rules.first_step is None else min(rules.first_step, abs(span))
    failures = 0
    t_failed = None
    while solves < rules.max_steps:
        if rules.max_step is not None:
            step = min(step, rules.max_step)
        if rules.error_tol is not None:
            e = _predicted_error(hist, tans, hist[-1][0] + direction * min(step, abs(target - hist[-1][0])), scale)
            if e is not None and e > rules.error_tol:
                step = max(min(step, abs(target - hist[-1][0])) * np.sqrt(rules.error_tol / e), rules.min_step)
        t = hist[-1][0] + direction * step
        # (past the target, or short of it by round-off: a step-controlled walk would add a tiny step)
        if (direction > 0 and t > target) or (direction < 0 and t < target) or abs(target - t) <= 1e-9 * abs(span):
            t = target
        result, ok = attempt(t)
        last_chance = ((rules.max_failures is not None and failures == rules.max_failures)
                       or step * 0.5 < rules.min_step)
        if not ok and last_chance and fallback is not None:
            alt = fallback(t)
            if alt is not None and alt.converged:
                result, ok = alt, True
        if ok:
            accepted(t, result)
            if abs(t - target) < 1e-15:
                return path(result, True)
            step *= rules.grow
        else:
            failures += 1
            t_failed = t
            if (rules.max_failures is not None and failures > rules.max_failures) or step * 0.5 < rules.min_step:
                break
            step *= 0.5
    return path(result, False, t_failed)


# ----------------------------------------------------------------------------------------------
# Newton compiled together with the model's compiled assembly

_NEWTON_SOURCE = '''"""Generated by knee3d.problems: Newton (the Newton steps of :func:`knee3d.problems.newton`) on
the compiled assembly of one list of element kernels."""
import numba
import numpy as np

from knee3d.kinematics import clinical_bodies_into
from {chain} import assemble

_jit = numba.njit(cache=True, error_model="numpy", nogil=True)


@_jit
def evaluate(z, q0, free, lam0, mi, rows, eqs, bodies, acc, r, Jr, {args}):
    nf, nm, nb, ne = free.shape[0], mi.shape[0], rows.shape[0], eqs.shape[0]
    q = q0.copy()
    for i in range(nf):
        q[free[i]] = z[i]
    lam = lam0.copy()
    for i in range(nm):
        lam[mi[i]] = z[nf + i]
    clinical_bodies_into(q, bodies.rotation, bodies.translation, bodies.jacobian, bodies.jacobian_derivative,
                         bodies.columns, True)
    status = assemble(q, bodies, lam, acc, True, {args})
    if status != 0:
        return status
    for i in range(nb):
        r[i] = acc.tau[rows[i]]
        for j in range(nf):
            Jr[i, j] = acc.dtau_dq[rows[i], free[j]]
        for j in range(nm):
            Jr[i, nf + j] = acc.unit_force[rows[i], mi[j]]
    for i in range(ne):
        r[nb + i] = acc.constraint[eqs[i]]
        for j in range(nf):
            Jr[nb + i, j] = acc.dconstraint_dq[eqs[i], free[j]]
        for j in range(nm):
            Jr[nb + i, nf + j] = acc.dconstraint_dmultiplier[eqs[i], mi[j]]
    return 0


@_jit
def solve(z0, q0, free, lam0, mi, rows, eqs, tol, scale, trans, rot, max_t, max_r, armijo, min_step, max_iter,
          bodies, acc, norms, alphas, z_out, r_out, J_out, {args}):
    n, m = z0.shape[0], tol.shape[0]
    z = z0.copy()
    r, Jr = np.empty(m), np.empty((m, n))
    rt, Jt = np.empty(m), np.empty((m, n))
    zt = np.empty(n)
    if evaluate(z, q0, free, lam0, mi, rows, eqs, bodies, acc, r, Jr, {args}) != 0:
        return -1, 0
    accepted = 0
    code = 2
    for it in range(max_iter + 1):
        merit = 0.0
        for i in range(m):
            merit += (scale[i] * r[i]) ** 2
        merit *= 0.5
        conv = True
        for i in range(m):
            if not (abs(r[i]) <= tol[i]):
                conv = False
                break
        if conv:
            code = 1
            break
        if it == max_iter:
            break
        dz = np.linalg.solve(Jr, -r)
        worst = 0.0
        for i in range(n):
            if not np.isfinite(dz[i]):
                code = 3
                break
        if code == 3:
            break
        for i in trans:
            worst = max(worst, abs(dz[i]) / max_t)
        for i in rot:
            worst = max(worst, abs(dz[i]) / max_r)
        if worst > 1.0:
            dz /= worst
        slope = 0.0
        for i in range(m):
            s = 0.0
            for j in range(n):
                s += Jr[i, j] * dz[j]
            slope += scale[i] * r[i] * scale[i] * s
        if slope >= 0:
            code = 3
            break
        alpha = 1.0
        ok = False
        failed = False
        mt = 0.0
        while alpha >= min_step:
            for i in range(n):
                zt[i] = z[i] + alpha * dz[i]
            if evaluate(zt, q0, free, lam0, mi, rows, eqs, bodies, acc, rt, Jt, {args}) != 0:
                failed = True
                break
            mt = 0.0
            for i in range(m):
                mt += (scale[i] * rt[i]) ** 2
            mt *= 0.5
            if mt <= merit + armijo * alpha * slope:
                ok = True
                break
            alpha *= 0.5
        if not ok or failed:
            code = 3
            break
        z[:] = zt
        r[:] = rt
        Jr[:] = Jt
        norms[accepted] = np.sqrt(2.0 * mt)
        alphas[accepted] = alpha
        accepted += 1
    z_out[:] = z
    r_out[:] = r
    J_out[:] = Jr
    return code, accepted
'''

_NEWTONS: dict = {}


def _compiled_newton(model: KneeModel):
    """The generated Newton of ``model``'s compiled assembly (built once per element list), or None."""
    if model.compiled is None or not getattr(model.kinematics, "clinical_tree", False):
        return None
    key = model.compiled
    fn = _NEWTONS.get(key)
    if fn is None:
        args = ", ".join(f"p{i}, x{i}" for i in range(len(model.elements)))
        text = _NEWTON_SOURCE.format(chain=model.compiled.py_func.__module__, args=args)
        fn = _NEWTONS[key] = chain.generated_module(text, "knee3d_newton_").solve
    return fn
