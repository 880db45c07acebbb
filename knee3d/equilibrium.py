"""Static equilibrium of the passive knee: residual, exact Jacobian, Newton with line search.

At a prescribed flexion angle phi the unknowns are the five other tibial coordinates
(3 translations, adduction, internal rotation). The equations are the corresponding generalized
forces of everything acting on the tibia (Kim 1998, eq. 6, without muscles):

    r(q) = [tau_ligaments + tau_contact + tau_external + tau_gravity]_free = 0

with tau = J^T f for the point forces, assembled per body through its world wrench (see
``kinematics``), and tau = -T dL/dq for the ligaments on their paths (``ligaments``). The flexion
component is the reaction of the rig that holds phi (reported as ``flexion_moment_Nm``).
The Jacobian dr/dq is exact (analytic force derivatives, exact kinematic derivatives).

The knee is a :class:`~knee3d.model.KneeModel` of four elements (ligament bundles, tibiofemoral
contact, the rig's load, gravity) and the problem an :class:`~knee3d.problems.EquilibriumProblem`
(free: the five tibial coordinates other than flexion; balanced: the same five rows), solved by
:func:`~knee3d.problems.newton`: the step solves J dx = -r; it is limited to 2 mm / 0.05 rad,
globalized by a backtracking (Armijo) line search on 0.5 |S r|^2 (S scales moments by 1/0.05 m to
newtons), and falls back to Levenberg-Marquardt steps when the Newton step does not descend. Convergence means
every force residual <= ``force_tol_N`` and every moment residual <= ``moment_tol_Nm``; a
converged point whose Jacobian is singular (condition number above ``max_condition``) is reported
as not unique. A solve that stops for any other reason returns ``converged=False`` with the
status, the residuals and the iterate where it stopped; it never presents that iterate as an
answer.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .contact import ContactState, TibiofemoralContact
from .elements import Gravity, PathBundles, TibialRigLoad
from .elements import TibiofemoralContact as TibiofemoralContactElement
from .errors import ContactError, EquilibriumNotConverged
from .kinematics import FLEXION, NQ, KneeKinematics, KinematicState
from .limits import TIBIAL_LOAD_LIMITS, check_flexion_rad, check_load_value, passive_validity
from .ligaments import LigamentSet, LigamentState
from .model import DefaultData, KneeData, KneeModel
from .parameters import KneeParameters
from .problems import (ContinuationRules, EquilibriumProblem, IterationRecord, Solution, SolverOptions,  # noqa: F401
                       Status, continuation, newton)

FREE = np.array([0, 1, 2, 4, 5])  # tibial coordinates solved for (flexion prescribed)
TRANSLATIONS = np.array([0, 1, 2])
ROTATIONS = np.array([3, 4])  # positions within FREE
MOMENT_SCALE_M = 0.05
STANDARD_GRAVITY = 9.80665
SEATED_GRAVITY = np.array([-STANDARD_GRAVITY, 0.0, 0.0])  # thigh horizontal: gravity along -x_F
TIBIA_FREE = ("tibia_anterior", "tibia_proximal", "tibia_lateral", "tibia_adduction", "tibia_internal_rotation")


@dataclass(frozen=True)
class TibialLoad:
    """External load on the tibia, applied at the tibial origin (as an in vitro rig would).

    anterior_force_N: along the floating (tibial anterior-posterior) axis e = Rz(-phi) x_F,
        positive anterior (anterior drawer); negative = posterior drawer.
    compression_N: along the tibial long axis, pushing the tibia into the femur.
    varus_moment_Nm: about the floating axis, positive = varus (adduction), negative = valgus.
    internal_moment_Nm: about the tibial long axis, positive = internal rotation.

    A component beyond what any knee carries (``knee3d.limits.TIBIAL_LOAD_LIMITS``: 2000 N, 20 kN,
    100 N m, 50 N m) is refused with a :class:`~knee3d.errors.Knee3dError` naming it and the limit.
    """

    anterior_force_N: float = 0.0
    compression_N: float = 0.0
    varus_moment_Nm: float = 0.0
    internal_moment_Nm: float = 0.0

    def __post_init__(self):
        for f in TIBIAL_LOAD_LIMITS:
            check_load_value(f, getattr(self, f), f"TibialLoad.{f}")

    def scaled(self, s: float) -> "TibialLoad":
        return TibialLoad(s * self.anterior_force_N, s * self.compression_N,
                          s * self.varus_moment_Nm, s * self.internal_moment_Nm)

    def __add__(self, other: "TibialLoad") -> "TibialLoad":
        return TibialLoad(self.anterior_force_N + other.anterior_force_N,
                          self.compression_N + other.compression_N,
                          self.varus_moment_Nm + other.varus_moment_Nm,
                          self.internal_moment_Nm + other.internal_moment_Nm)


@dataclass
class KneeState:
    """Everything evaluated at one configuration."""

    q: np.ndarray
    kinematics: KinematicState
    ligaments: LigamentState
    contact: ContactState
    generalized_force: np.ndarray  # (NQ,) total on the tibia
    generalized_force_derivative: np.ndarray | None  # (NQ, NQ)
    energy: float  # ligaments + contact (J)


@dataclass(frozen=True)
class EquilibriumResult:
    """One passive solve. ``converged``: the equations hold to tolerance; ``valid``: converged and no
    ``validity_reasons`` (short strings: a contact layer past half its depth, a ligament strain past
    failure, a tibial pose or a load beyond the model's range; ``knee3d.limits``). Angles in radians, the
    pose ``q`` in the model's coordinates (m, rad); named, tabulated values (degrees and millimetres) come
    from :func:`knee3d.solve` or ``knee3d.experiments.columns.state_columns``."""

    flexion_rad: float
    q: np.ndarray
    converged: bool
    status: str  # a Status: "converged", "singular", "max_iterations", "line_search_failed", "contact_failed"
    message: str
    iterations: int
    residual: np.ndarray  # (5,) N for translations, N m for rotations
    residual_norm: float  # |S r| (N)
    force_residual_N: float
    moment_residual_Nm: float
    jacobian_condition: float
    log: tuple = field(default=(), repr=False)
    state: KneeState | None = field(default=None, repr=False)
    load: TibialLoad = TibialLoad()
    validity_reasons: tuple = ()

    @property
    def valid(self) -> bool:
        """True when the solve converged and no validity reason applies."""
        return bool(self.converged and not self.validity_reasons)

    @property
    def z(self) -> np.ndarray:
        """The problem's unknowns: the five free tibial coordinates."""
        return self.q[FREE]

    @property
    def flexion_moment_Nm(self) -> float:
        """Generalized force on the flexion coordinate: minus the moment the rig applies."""
        return float(self.state.generalized_force[FLEXION]) if self.state is not None else float("nan")


class PassiveKnee(DefaultData):
    """Femur, tibia, 12 ligaments and two elastic contacts; built once (constant), evaluated with a
    :class:`~knee3d.model.KneeData` (``create_data()``) that holds the warm starts."""

    def __init__(self, params: KneeParameters):
        self.params = params
        self.ligaments = LigamentSet(params)
        self.contact = TibiofemoralContact(params)
        frames = {f"lig_{n}_femur": ("femur", p) for n, p in zip(self.ligaments.names, self.ligaments.femur_points)}
        frames.update({f"lig_{n}_tibia": ("tibia", p)
                       for n, p in zip(self.ligaments.names, self.ligaments.tibia_points_body)})
        self.kinematics = KneeKinematics(params.shank.mass_kg, params.shank.com_m, frames,
                                         getattr(params.shank, "inertia_kg_m2", None))
        self.model = KneeModel(self.kinematics, [
            PathBundles("ligaments", self.ligaments),
            TibiofemoralContactElement("tibiofemoral_contact", self.contact),
            TibialRigLoad("rig_load"),
            Gravity("gravity", self.kinematics, "tibia"),
        ], name="passive knee")
        self._template = EquilibriumProblem(self.model, TIBIA_FREE, {"tibia_flexion": 0.0},
                                            inputs={"load": TibialLoad(), "gravity": None},
                                            moment_scale_m={"tibia": MOMENT_SCALE_M}, name="passive equilibrium")

    def create_data(self) -> KneeData:
        return self.model.create_data()

    def problem(self, flexion_rad: float, load: TibialLoad = TibialLoad(), gravity=None) -> EquilibriumProblem:
        """The passive equilibrium at ``flexion_rad`` under ``load`` (and ``gravity``, m/s^2, or none)."""
        p = self._template.with_prescribed(tibia_flexion=float(flexion_rad))
        p.inputs = {"load": load, "gravity": gravity}
        return p

    def evaluate(self, q, load: TibialLoad = TibialLoad(), gravity=None, derivatives: bool = True,
                 details: bool = True, data: KneeData | None = None) -> KneeState:
        """Generalized forces on the tibia (and their q-derivative) at configuration ``q``."""
        data = self.default_data() if data is None else data
        kin, acc = self.model.assemble(data, np.asarray(q, float), None, {"load": load, "gravity": gravity},
                                       derivatives)
        return self.state_of(np.asarray(q, float), kin, acc, derivatives, details)

    def state_of(self, q, kin, acc, derivatives, details) -> KneeState:
        """The named state of an assembly at q (contact details filled in when ``details``)."""
        lig = acc.evaluations["ligaments"]
        con = acc.evaluations["tibiofemoral_contact"]
        if details:
            con = self.contact.with_details(con)
        return KneeState(q.copy(), kin, lig, con, acc.tau.copy(), acc.dtau_dq.copy() if derivatives else None,
                         lig.energy + con.energy)

    # ------------------------------------------------------------------------------------------
    def residual(self, x, flexion_rad, load=TibialLoad(), gravity=None, derivatives=True, details=False,
                 data: KneeData | None = None):
        data = self.default_data() if data is None else data
        ev = self.problem(flexion_rad, load, gravity).evaluate(data, x, derivatives)
        return ev.r, ev.J, self.state_of(ev.q, ev.kin, ev.acc, derivatives, details)

    @staticmethod
    def q_from_free(x, flexion_rad) -> np.ndarray:
        q = np.zeros(NQ)
        q[FREE] = x
        q[FLEXION] = flexion_rad
        return q

    def seated_guess(self, flexion_rad: float, x=None, depth_m: float = 3e-4) -> np.ndarray:
        """A start with both compartments touching: shift the tibia along its long axis until the
        deeper compartment overlaps by ``depth_m`` (keeps the first Newton step well posed)."""
        x = np.zeros(5) if x is None else np.array(x, float)
        q = self.q_from_free(x, flexion_rad)
        kin = self.kinematics.compute(q, derivatives=False)
        con = self.contact.evaluate(kin.tibia, derivatives=False, details=False)
        shift = depth_m - con.depth.max()
        q[self.kinematics.body_columns("tibia")][:3] += shift * kin.tibia.rotation[:, 1]
        return q[FREE]


def solve_equilibrium(knee: PassiveKnee, flexion_rad: float, load: TibialLoad = TibialLoad(), x0=None,
                      gravity=None, options: SolverOptions = SolverOptions(), strict: bool = False,
                      data: KneeData | None = None) -> EquilibriumResult:
    """Newton solve of the passive tibial equilibrium at ``flexion_rad`` (see module docstring).

    ``x0``: start for the five free coordinates (a warm start from a neighbouring solution);
    by default the tibia is seated on the femur at this angle. ``data``: the warm starts to use
    (default: ``knee.default_data()``, this thread's). ``strict=True`` raises
    :class:`EquilibriumNotConverged` instead of returning a non-converged result. ``flexion_rad``
    outside 0-120 deg (0-2.09 rad) is refused before any work (:class:`~knee3d.errors.Knee3dError`).
    Returns an :class:`EquilibriumResult` (``converged``, ``valid`` and ``validity_reasons`` say how far to
    trust it).
    """
    flexion_rad = check_flexion_rad(flexion_rad, "passive")
    data = knee.default_data() if data is None else data
    problem = knee.problem(flexion_rad, load, gravity)
    if x0 is None:
        try:
            x = knee.seated_guess(flexion_rad)
        except ContactError as exc:  # the seated start itself cannot be evaluated: a failed solve, said so
            sol = Solution(problem, Status.EVALUATION_FAILED, f"no seated start: {exc}", np.zeros(5),
                           np.full(5, np.inf))
            return equilibrium_result(knee, sol, flexion_rad, load, strict)
    else:
        x = np.array(x0, float)
    return equilibrium_result(knee, newton(problem, data, x, options), flexion_rad, load, strict)


def equilibrium_result(knee: PassiveKnee, sol, flexion_rad: float, load: TibialLoad, strict: bool = False,
                       message_prefix: str = "") -> EquilibriumResult:
    """The passive result of a :class:`~knee3d.problems.Solution` (its state from the last evaluation)."""
    r = sol.r
    ev = sol.evaluation
    state = knee.state_of(ev.q, ev.kin, ev.acc, ev.J is not None, True) if ev is not None and not ev.compiled else None
    f_res = float(np.abs(r[TRANSLATIONS]).max())
    m_res = float(np.abs(r[ROTATIONS]).max())
    message = sol.message if sol.converged else (
        f"{message_prefix}{sol.message}; stopped after {sol.iterations} iterations at max force residual "
        f"{f_res:.3e} N, max moment residual {m_res:.3e} N m")
    result = EquilibriumResult(
        flexion_rad=float(flexion_rad), q=knee.q_from_free(sol.z, flexion_rad), converged=sol.converged,
        status=sol.status, message=message, iterations=sol.iterations, residual=r.copy(),
        residual_norm=sol.residual_norm(), force_residual_N=f_res, moment_residual_Nm=m_res,
        jacobian_condition=sol.condition, log=sol.log, state=state, load=load,
        validity_reasons=tuple(passive_validity(knee, state, load=load)))
    if strict and not result.converged:
        raise EquilibriumNotConverged(f"equilibrium at {np.degrees(flexion_rad):.2f} deg flexion: {result.message}",
                                      result)
    return result


# load continuation: a quarter of the extra load first, doubled after a success, halved after a
# failure down to 1e-3 of it, at most 64 solves
LOAD_CONTINUATION = ContinuationRules(first_step=0.25, max_step=1.0, grow=2.0, max_failures=None, min_step=1e-3,
                                      max_steps=64, predictor="last")


def solve_with_continuation(knee: PassiveKnee, flexion_rad: float, load: TibialLoad = TibialLoad(),
                            x0=None, gravity=None, options: SolverOptions = SolverOptions(),
                            max_substeps: int = 64, data: KneeData | None = None) -> EquilibriumResult:
    """Apply ``load`` in increments (halving on failure) from a converged start.

    Each increment starts from the last converged pose (:func:`~knee3d.problems.continuation`
    with ``LOAD_CONTINUATION``). Returns the final solve (which says whether it converged; a
    failure names the load fraction reached).
    """
    flexion_rad = check_flexion_rad(flexion_rad, "passive")
    data = knee.default_data() if data is None else data
    res = solve_equilibrium(knee, flexion_rad, load, x0, gravity, options, data=data)
    if res.converged or load == TibialLoad():
        return res
    # continuation from the pose under the compression alone
    base_load = TibialLoad(compression_N=load.compression_N)
    start = solve_equilibrium(knee, flexion_rad, base_load, x0, gravity, options, data=data)
    if not start.converged:
        return start
    extra = TibialLoad(load.anterior_force_N, 0.0, load.varus_moment_Nm, load.internal_moment_Nm)
    path = continuation(
        lambda t, x: solve_equilibrium(knee, flexion_rad, base_load + extra.scaled(t), x, gravity, options, data=data),
        [(0.0, start.q[FREE])], 1.0, replace(LOAD_CONTINUATION, max_steps=max_substeps))
    last = path.result if path.result is not None else start
    if path.reached:
        return last
    status = Status.MAX_ITERATIONS if last.status == Status.CONVERGED else last.status
    return replace(last, converged=False, status=status,
                   message=f"load continuation reached {path.t_reached:.3f} of the load: {last.message}")
