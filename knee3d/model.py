"""The knee as a constant model and a per-thread data object, and the one force-element contract.

After Pinocchio's ``algorithm(model, data, q)``: a :class:`KneeModel` holds what never changes
(the multibody tree, its named bodies and coordinates, the force elements and their parameters);
a :class:`KneeData` (``model.create_data()``) holds everything an evaluation writes: Pinocchio's
data, and per element its workspace (scratch buffers and the warm starts of its inner solvers:
contact points, wrap geodesics). One data per thread or Dask worker; ``snapshot``/``restore``
copy the warm starts, so a result can be made independent of what was solved before.

**The element contract** (after OpenSim's ``Force::computeForce``, which adds each element's
generalized forces into a shared vector): every element answers "my generalized force and its
derivative at q" by *adding* into an :class:`Accumulator`:

* a **force element** adds tau_e(q, inputs) to ``acc.tau`` and d tau_e/dq to ``acc.dtau_dq``
  (inputs such as the muscles' activation come from the problem);
* a **constraint element** owns multipliers lambda (a contact force, a ligament tension, a pad
  force) and, optionally, equations h(q, lambda) = 0 (a complementarity, an inextensible length).
  It writes the generalized force of a unit multiplier G (column of ``acc.unit_force``), adds
  G lambda to ``acc.tau`` and lambda dG/dq to ``acc.dtau_dq``, and writes h, dh/dq and dh/dlambda
  into ``acc.constraint``, ``acc.dconstraint_dq``, ``acc.dconstraint_dmultiplier``.

Each element returns its evaluation (named, for outputs and viewers), stored in
``acc.evaluations[name]``. Problems (``knee3d.problems``) choose which coordinates are free,
which generalized-force rows and constraint equations must vanish, and solve; none of them lists
the elements.
"""

from __future__ import annotations

import copy
import threading
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import chain
from .errors import Knee3dError
from .kinematics import BodyStack, KinematicState, KneeKinematics, body_columns_table


class AccumulatorArrays(NamedTuple):
    """An :class:`Accumulator`'s arrays, as compiled kernels take them."""

    tau: np.ndarray
    dtau_dq: np.ndarray
    unit_force: np.ndarray
    constraint: np.ndarray
    dconstraint_dq: np.ndarray
    dconstraint_dmultiplier: np.ndarray


class Accumulator:
    """Generalized forces of every element at one configuration, and their derivatives (SI).

    ``tau`` (nq,), ``dtau_dq`` (nq, nq); for the constraint elements ``unit_force`` (nq, nm): the
    generalized force of a unit multiplier, ``constraint`` (ne,), ``dconstraint_dq`` (ne, nq),
    ``dconstraint_dmultiplier`` (ne, nm); ``evaluations``: element name -> its evaluation.
    """

    __slots__ = ("tau", "dtau_dq", "unit_force", "constraint", "dconstraint_dq", "dconstraint_dmultiplier",
                 "evaluations", "dtau_dinputs")

    def __init__(self, nq: int, n_multipliers: int, n_equations: int):
        self.tau = np.zeros(nq)
        self.dtau_dq = np.zeros((nq, nq))
        self.unit_force = np.zeros((nq, n_multipliers))
        self.constraint = np.zeros(n_equations)
        self.dconstraint_dq = np.zeros((n_equations, nq))
        self.dconstraint_dmultiplier = np.zeros((n_equations, n_multipliers))
        self.evaluations: dict = {}
        # d tau / d input of the elements that have one (input name -> (nq, n)), e.g. the muscles'
        # d tau/d activation: added where the derivatives are asked for
        self.dtau_dinputs: dict = {}

    def copy(self) -> "Accumulator":
        """A copy of the arrays (no evaluations)."""
        new = Accumulator.__new__(Accumulator)
        for name in ("tau", "dtau_dq", "unit_force", "constraint", "dconstraint_dq", "dconstraint_dmultiplier"):
            setattr(new, name, getattr(self, name).copy())
        new.evaluations = {}
        new.dtau_dinputs = {k: v.copy() for k, v in self.dtau_dinputs.items()}
        return new

    def arrays(self) -> AccumulatorArrays:
        return AccumulatorArrays(self.tau, self.dtau_dq, self.unit_force, self.constraint, self.dconstraint_dq,
                                 self.dconstraint_dmultiplier)


@dataclass(frozen=True)
class Equation:
    """One constraint equation of an element: name, unit of its residual, and how its residual maps
    to the physical tolerance: converged when |residual| <= ``tolerance`` (in ``unit``)."""

    name: str
    unit: str
    tolerance: float


class ForceElement:
    """Base of the force elements (see the module docstring). Subclasses set ``name`` and implement
    :meth:`add`; ``inputs`` names the problem inputs they read (e.g. ``("activation",)``)."""

    name: str = ""
    inputs: tuple = ()
    uses_patella: bool = True  # False: the element never reads the patella's Jacobian derivative
    multipliers: tuple = ()  # constraint elements: names of their multipliers (with units)
    equations: tuple = ()  # constraint elements: their Equation s

    # the compiled kernel (module, function) of the contract in knee3d.elements (None: the element is
    # added by its methods only, and a model with it is assembled by them)
    kernel: tuple | None = None

    def workspace(self):
        """A new mutable workspace (scratch, warm starts) for one KneeData; None if stateless."""
        return None

    def kernel_parameters(self, workspace):
        """The named structure the kernel reads (constants, and the buffers of ``workspace``)."""
        return None

    def kernel_inputs(self, inputs: dict) -> np.ndarray:
        """The element's inputs packed for its kernel (a float array)."""
        return _NO_INPUTS

    # evaluation_from(parameters, kin, inputs, multipliers, acc, m, derivatives): the element's evaluation
    # (what ``add`` returns) from the outputs its kernel left in ``parameters`` (None: the element
    # has none, and outputs come from its methods)
    evaluation_from = None

    def add(self, kin: KinematicState, inputs: dict, workspace, acc: Accumulator, derivatives: bool):
        """Add the generalized force at ``kin`` (and with ``derivatives`` its q-derivative) into
        ``acc``; return the element's evaluation (any object, read by its ``columns``)."""
        raise NotImplementedError

    def columns(self, evaluation) -> dict:
        """Named outputs of one evaluation (CSV columns: degrees and millimetres at this edge)."""
        return {}


_NO_INPUTS = np.zeros(0)


class ConstraintElement(ForceElement):
    """A force element with multipliers. :meth:`add_constraint` gets the multipliers' values and
    the offsets of its columns (``m``) and equation rows (``e``) in the accumulator."""

    def add(self, kin, inputs, workspace, acc, derivatives):  # pragma: no cover - constraint elements use add_constraint
        raise Knee3dError(f"{self.name} is a constraint element: it is added with its multipliers")

    def add_constraint(self, kin: KinematicState, multipliers: np.ndarray, inputs: dict, workspace,
                       acc: Accumulator, m: int, e: int, derivatives: bool):
        raise NotImplementedError


class KneeModel:
    """The constant part: the multibody tree (``kinematics``) and the force elements, in order.

    ``multiplier_names`` / ``equation_names`` list the constraint elements' multipliers and
    equations in accumulator order; ``coordinate(name)`` maps a coordinate name to its index.
    """

    def __init__(self, kinematics: KneeKinematics, elements, name: str = "knee"):
        self.name = name
        self.kinematics = kinematics
        self.elements = tuple(elements)
        names = [el.name for el in self.elements]
        if len(set(names)) != len(names) or not all(names):
            raise Knee3dError(f"model {name!r}: elements need distinct, non-empty names, got {names}")
        self._by_name = {el.name: el for el in self.elements}
        self.coordinate_names = tuple(kinematics.coordinate_names)
        self.nq = len(self.coordinate_names)
        self._coordinate_index = {n: i for i, n in enumerate(self.coordinate_names)}
        self.multiplier_names, self.equations = [], []
        self._multiplier_offset, self._equation_offset = {}, {}
        for el in self.elements:
            self._multiplier_offset[el.name] = len(self.multiplier_names)
            self._equation_offset[el.name] = len(self.equations)
            self.multiplier_names += list(el.multipliers)
            self.equations += list(el.equations)
        self.multiplier_names = tuple(self.multiplier_names)
        self.equations = tuple(self.equations)
        self.equation_names = tuple(eq.name for eq in self.equations)
        # the assembly's plan, taken once: (element, is a constraint, multiplier and equation offsets, count)
        self._plan = tuple((el, isinstance(el, ConstraintElement), self._multiplier_offset[el.name],
                            self._equation_offset[el.name], len(el.multipliers)) for el in self.elements)
        self._patella_derivatives = any(getattr(el, "uses_patella", True) for el in self.elements)
        self._compiled = None

    @property
    def patella_derivatives(self) -> bool:
        """Whether an element reads the patella's Jacobian derivative (the kinematics then compute it)."""
        return self._patella_derivatives

    @property
    def compiled(self):
        """The compiled assembly of every element's kernel (``knee3d.chain``), or None when an element
        has no kernel (then :meth:`assemble_compiled` is not available)."""
        if self._compiled is None:
            if any(el.kernel is None for el in self.elements):
                self._compiled = False
            else:
                self._compiled = chain.assembly([el.kernel for el in self.elements],
                                                [(m, e) for _, _, m, e, _ in self._plan])
        return self._compiled or None

    def assemble_compiled(self, data: "KneeData", q, multipliers, inputs: dict, derivatives: bool = True,
                          outputs: bool = False):
        """:meth:`assemble` in one compiled call: returns (kin, acc, status). Without ``outputs``, acc is
        the data's reused accumulator (overwritten by the next call) and has no evaluations; with
        ``outputs`` (:attr:`compiled_outputs`), a copy with every element's evaluation built from its
        kernel's outputs. status 0: done; otherwise the number (from 1) of the element whose kernel
        could not finish (nothing of it was committed): evaluate by :meth:`assemble`, which restarts
        its inner solvers or raises."""
        fn = self.compiled
        kin = self.kinematics.compute(q, derivatives, self._patella_derivatives, data=data.pin)
        acc = data.compiled_accumulator()
        args = data.kernel_arguments(inputs, self)
        status = fn(kin.q, kin.stacked(), multipliers, acc[1], derivatives, *args)
        if not outputs or status:
            return kin, acc[0], status
        return kin, self.outputs_of_last(data, kin, multipliers, inputs, derivatives), 0

    def outputs_of_last(self, data: "KneeData", kin, multipliers, inputs: dict, derivatives: bool) -> Accumulator:
        """A copy of the data's compiled accumulator with every element's evaluation built from its
        kernel's outputs: those of the last compiled assembly, which must have been at ``kin`` with
        ``multipliers``, ``inputs``, ``derivatives`` and have finished (no work is repeated)."""
        out = data.compiled_accumulator()[0].copy()
        ev = out.evaluations
        for el, p, (_, _, m, _, _) in zip(self.elements, data.kernel_parameters(self), self._plan):
            ev[el.name] = el.evaluation_from(p, kin, inputs, multipliers, out, m, derivatives)
        return out

    @property
    def compiled_outputs(self) -> bool:
        """True when the compiled assembly can also give every element's evaluation (outputs)."""
        return self.compiled is not None and all(el.evaluation_from is not None for el in self.elements)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_compiled"] = None  # (a dispatcher of a generated module: built again where it is needed)
        return state

    def element(self, name: str) -> ForceElement:
        try:
            return self._by_name[name]
        except KeyError:
            raise Knee3dError(f"model {self.name!r} has no element {name!r}; it has {', '.join(self._by_name)}") from None

    def has_element(self, name: str) -> bool:
        return name in self._by_name

    def coordinate(self, name: str) -> int:
        try:
            return self._coordinate_index[name]
        except KeyError:
            raise Knee3dError(f"unknown coordinate {name!r}; coordinates: {', '.join(self.coordinate_names)}") from None

    def coordinates(self, names) -> np.ndarray:
        return np.array([self.coordinate(n) for n in names], np.int64)

    def multipliers(self, element: str) -> slice:
        """The slice of ``element``'s multipliers in the model's multiplier vector."""
        lo = self._multiplier_offset[element]
        return slice(lo, lo + len(self.element(element).multipliers))

    def equation_rows(self, element: str) -> slice:
        lo = self._equation_offset[element]
        return slice(lo, lo + len(self.element(element).equations))

    def create_data(self) -> "KneeData":
        return KneeData(self)

    def with_element(self, element: ForceElement) -> "KneeModel":
        """The same model with the element of the same name replaced (a new model; this one is unchanged)."""
        self.element(element.name)
        return KneeModel(self.kinematics, [element if el.name == element.name else el for el in self.elements],
                         self.name)

    def assemble(self, data: "KneeData", q, multipliers=None, inputs: dict | None = None, derivatives: bool = True,
                 kin: KinematicState | None = None) -> tuple[KinematicState, Accumulator]:
        """Every element's generalized force (and derivatives) at ``q`` with the constraint
        multipliers ``multipliers`` (default 0): the one accumulation every problem uses."""
        inputs = {} if inputs is None else inputs
        if kin is None:
            kin = self.kinematics.compute(q, derivatives, self._patella_derivatives, data=data.pin)
        acc = Accumulator(self.nq, len(self.multiplier_names), len(self.equations))
        lam = np.zeros(len(self.multiplier_names)) if multipliers is None else multipliers
        ws = data.workspaces
        out = acc.evaluations
        for el, constraint, m, e, n in self._plan:
            if constraint:
                out[el.name] = el.add_constraint(kin, lam[m:m + n], inputs, ws[el.name], acc, m, e, derivatives)
            else:
                out[el.name] = el.add(kin, inputs, ws[el.name], acc, derivatives)
        return kin, acc

    def columns(self, evaluations: dict) -> dict:
        """Every element's named outputs, in element order (an added element adds its columns)."""
        row = {}
        for el in self.elements:
            if el.name in evaluations:
                row.update(el.columns(evaluations[el.name]))
        return row


class DefaultData:
    """For the knees (``PassiveKnee``, ``IsometricKnee``): ``default_data()``, this thread's data for
    the calls that pass none, so that their warm starts carry over from call to call as a solver's
    evaluations do. Pass ``data=`` (``create_data()``) for results independent of what was
    evaluated before, or to share warm starts deliberately (a sweep makes its own)."""

    def default_data(self) -> "KneeData":
        local = self.__dict__.get("_thread_data")
        if local is None:
            local = self.__dict__.setdefault("_thread_data", threading.local())
        d = getattr(local, "data", None)
        if d is None:
            d = local.data = self.create_data()
        return d

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_thread_data", None)  # (per-thread data: never pickled or copied)
        return state


class KneeData:
    """Everything an evaluation of ``model`` writes: Pinocchio's data and one workspace per element.

    Not shared between threads (make one per thread or worker: ``model.create_data()``).
    ``snapshot()`` returns a copy of the warm starts; ``restore(snapshot)`` puts them back (also into
    the data of another model with the same elements, e.g. a perturbed copy)."""

    def __init__(self, model: KneeModel):
        self.model = model
        self.pin = model.kinematics.create_pin_data()
        self.workspaces = {el.name: el.workspace() for el in model.elements}
        self._bound = None
        self._acc = None
        self._args = None

    def kernel_parameters(self, model: KneeModel | None = None) -> tuple:
        """The kernel parameters of every element of ``model`` (default: this data's; another model
        with the same elements may evaluate with this data, e.g. a perturbed copy) on this data's
        workspaces, built once per model."""
        model = self.model if model is None else model
        if self._bound is None or self._bound[0] is not model:
            self._bound = (model, tuple(el.kernel_parameters(self.workspaces[el.name]) for el in model.elements))
            self._args = None
        return self._bound[1]

    def kernel_arguments(self, inputs: dict, model: KneeModel | None = None) -> tuple:
        """(p0, x0, p1, x1, ...): every element's kernel parameters and packed ``inputs``, kept for the
        last model and inputs seen (the same dict holding the same objects: a problem's Newton iterations)."""
        model = self.model if model is None else model
        key = (model, inputs, tuple(inputs.values()))  # (references: the objects stay alive, their ids unique)
        last = self._args
        if last is not None and last[0][0] is model and last[0][1] is inputs and len(last[0][2]) == len(key[2]) \
                and all(a is b for a, b in zip(last[0][2], key[2])):
            return last[1]
        args = []
        for el, p in zip(model.elements, self.kernel_parameters(model)):
            args.append(p)
            args.append(el.kernel_inputs(inputs))
        self._args = (key, tuple(args))
        return self._args[1]

    def compiled_bodies(self):
        """The BodyStack buffers that compiled kinematics write (kinematics.clinical_bodies_into)."""
        b = self.__dict__.get("_bodies")
        if b is None:
            nq, nb = self.model.nq, len(self.model.kinematics.body_names)
            b = self._bodies = BodyStack(np.zeros((nb, 3, 3)), np.zeros((nb, 3)), np.zeros((nb, 6, nq)),
                                         np.zeros((nb, 6, nq, nq)), body_columns_table(), (True,) * nb)
        return b

    def compiled_accumulator(self):
        """(Accumulator, its AccumulatorArrays) reused by every compiled assembly of this data."""
        if self._acc is None:
            m = self.model
            acc = Accumulator(m.nq, len(m.multiplier_names), len(m.equations))
            self._acc = (acc, acc.arrays())
        return self._acc

    def snapshot(self) -> dict:
        return {name: (None if ws is None else ws.snapshot()) for name, ws in self.workspaces.items()}

    def restore(self, snapshot: dict) -> None:
        for name, snap in snapshot.items():
            ws = self.workspaces.get(name)
            if ws is not None and snap is not None:
                ws.restore(snap)

    def reset(self) -> None:
        """Forget every warm start (the next evaluation starts its inner solvers cold)."""
        self.workspaces = {el.name: el.workspace() for el in self.model.elements}
        self.forget_kernel_arguments()

    def forget_kernel_arguments(self) -> None:
        """Drop the kernels' bindings to the workspaces (after the workspaces are replaced)."""
        self._bound = self._acc = self._args = None

    def __deepcopy__(self, memo) -> "KneeData":
        return self.copy()

    def copy(self) -> "KneeData":
        new = KneeData.__new__(KneeData)
        new.model = self.model
        new.pin = self.model.kinematics.create_pin_data()
        new.workspaces = {k: copy.deepcopy(v) for k, v in self.workspaces.items()}
        new.forget_kernel_arguments()
        return new
