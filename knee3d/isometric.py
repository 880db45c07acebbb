"""Maximum isometric knee extension and flexion: the full static equilibrium of tibia and patella.

Unknowns at a prescribed flexion angle phi (15): the five other tibial coordinates, the patella's six,
the two patellofemoral contact forces lambda_m, lambda_l, the patellar-ligament tension T and the
dynamometer pad force P. Equations (15, Kim 1998 eq. 6):

* tibia (6): ligaments + tibiofemoral contact + gravity + pad + patellar ligament + muscles = 0
  (the flexion equation is balanced by the pad force);
* patella (6, massless): quadriceps + patellar ligament + patellofemoral contacts (+ the soft
  patellofemoral ligaments mPFL, lPFL) = 0, exactly;
* patellofemoral contact (2, rigid, Kim eq. 3): complementarity gap_i >= 0, lambda_i >= 0,
  gap_i lambda_i = 0, written as the Fischer-Burmeister equation
  phi(kappa gap, lambda) = kappa gap + lambda - sqrt((kappa gap)^2 + lambda^2 + 2 mu^2) = 0 with
  kappa = 1e5 N/m (units) and mu = 1e-6 N (smoothing of the corner; shifts gap lambda by mu^2);
  a facet in lift-off has lambda = 0 and an open gap;
* patellar ligament (1): inextensible, |x_tuberosity - x_apex| = L_PL.

The pad pushes perpendicular to the shank in the sagittal plane at ``pad_distance_m`` below the
knee origin along -y_T; P > 0 pushes the shank anteriorly (it resists flexion), P < 0 posteriorly.
The knee is a :class:`~knee3d.model.KneeModel` of eight elements (muscles, ligaments, tibiofemoral
contact, patellofemoral facets, patellar ligament, patellar stabilizers, pad, gravity); the problem
an :class:`~knee3d.problems.EquilibriumProblem` (free: every coordinate but the tibial flexion;
balanced: all twelve generalized-force rows; multipliers lambda_m, lambda_l, T, P; equations the
two complementarities and the ligament length), solved by :func:`~knee3d.problems.newton` with
the exact Jacobian.

Reported torque (what a dynamometer reports after its gravity correction): the knee's net moment
about the flexion coordinate in the task direction, torque = s (tau_pad + tau_gravity) with
s = +1 for extension and -1 for flexion, i.e. the moment of the pad force about the femoral
flexion axis corrected by the moment of the limb's weight at the same pose.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, replace

import numpy as np

from .elements import (FB_SMOOTHING_N, GAP_TOL_M, KAPPA_GAP, KAPPA_LENGTH, Gravity, Muscles,  # noqa: F401
                       PadReaction, PatellarLigament, PatellofemoralFacets, PathBundles)
from .elements import TibiofemoralContact as TibiofemoralContactElement
from .equilibrium import SEATED_GRAVITY, PassiveKnee
from .errors import ContactError, Knee3dError, WrapError
from .kinematics import FLEXION, NQ
from .limits import check_flexion_rad, isometric_validity
from .ligaments import LigamentSet
from .model import Accumulator, DefaultData, KneeData, KneeModel
from .muscle_parameters import EXTENSORS, FLEXORS  # noqa: F401  (re-exported)
from .hill import check_activation
from .muscles import HillModel, MusclePaths, MuscleSolveError
from .patellofemoral import PatellofemoralContact
from .problems import EquilibriumProblem, SolverOptions, Solution, Status, newton
from .problems import implicit_derivative as _implicit_derivative

# muscles in neither group (TFL) are agonists where their moment arm points in the task direction
TASKS = ("extension", "flexion")
N_UNKNOWNS = 15
PATELLA_COORDINATES = ("patella_anterior", "patella_proximal", "patella_lateral", "patella_flexion",
                       "patella_rotation", "patella_tilt")
MOMENT_SCALE_M = {"tibia": 0.05, "patella": 0.02}  # lever arms turning moment residuals into newtons
RECOVERABLE = (ContactError, MuscleSolveError, WrapError)


@dataclass(frozen=True)
class IsometricTask:
    """Which exercise: ``extension`` (extensors a = 1, flexors passive) or ``flexion`` (the reverse);
    ``cocontraction``: activation of the antagonists (default 0, passive)."""

    name: str = "extension"
    cocontraction: float = 0.0

    def __post_init__(self):
        if self.name not in TASKS:
            raise Knee3dError(f"unknown task {self.name!r}; valid tasks: {', '.join(TASKS)}")
        if not 0.0 <= self.cocontraction <= 1.0:
            raise Knee3dError(f"cocontraction must lie in [0, 1], got {self.cocontraction}")

    @property
    def sign(self) -> float:
        return 1.0 if self.name == "extension" else -1.0


@dataclass
class IsometricState:
    q: np.ndarray
    activation: np.ndarray
    kinematics: object
    ligaments: object
    contact: object
    patellofemoral: object
    stabilizers: object
    muscle_lengths: np.ndarray
    muscle_moment_arms: np.ndarray  # (13, NQ) = -dL/dq
    muscle_forces: np.ndarray
    hill: object
    pf_force: np.ndarray  # (2,)
    patellar_ligament_N: float
    # the pad's force P along ``pad_direction`` (perpendicular to the shank, the tibia's anterior sense):
    # P > 0 pushes the shank anteriorly. The tables' (and knee3d.solve's) pad_force_N is -s P, the pad's
    # push against the contraction (s = +1 extension, -1 flexion), so positive in both tasks.
    pad_force_N: float
    pad_point: np.ndarray
    pad_direction: np.ndarray
    generalized_force: np.ndarray  # (NQ,)
    tau_pad: np.ndarray
    tau_gravity: np.ndarray
    evaluations: dict = field(default_factory=dict, repr=False)  # every element's evaluation, by name


@dataclass(frozen=True)
class IsometricResult:
    task: IsometricTask
    flexion_rad: float
    z: np.ndarray
    q: np.ndarray
    converged: bool
    status: str
    message: str
    iterations: int
    residual: np.ndarray
    residual_norm: float
    tibia_force_residual_N: float
    tibia_moment_residual_Nm: float
    patella_force_residual_N: float
    patella_moment_residual_Nm: float
    gap_residual_m: float
    length_residual_m: float
    jacobian_condition: float
    torque_Nm: float
    log: tuple = field(default=(), repr=False)
    state: IsometricState | None = field(default=None, repr=False)
    patella_unloaded: bool = False
    # the reasons this state is outside the model's range (knee3d.limits: contact depth, strains, tibial
    # pose, agonists off their active range)
    validity_reasons: tuple = ()

    @property
    def valid(self) -> bool:
        """True when the solve converged and no validity reason applies."""
        return bool(self.converged and not self.validity_reasons)

    @property
    def pad_force_N(self) -> float:
        """The pad's push against the contraction (N, positive in both tasks; as the tables):
        -s P with P the state's pad force along the shank's anterior direction (NaN without a state)."""
        return float(-self.task.sign * self.state.pad_force_N) if self.state is not None else float("nan")


class IsometricKnee(DefaultData):
    """Tibia + patella + 12 ligaments + 2 TF contacts + 2 rigid PF contacts + patellar ligament +
    13 muscles + pad; built once (constant) from the knee, muscle and patellofemoral parameters,
    evaluated with a :class:`~knee3d.model.KneeData` (``create_data()``) holding the warm starts."""

    def __init__(self, params, muscle_set, pf_geometry, pad_distance_m: float = 0.35, _paths=None):
        if not 0.1 <= pad_distance_m <= 0.6:
            raise Knee3dError(f"pad distance must lie in [0.1, 0.6] m below the knee, got {pad_distance_m}")
        self.params = params
        self.muscle_set = muscle_set
        self.pf_geometry = pf_geometry
        self.passive = PassiveKnee(params)
        self.kinematics = self.passive.kinematics
        self.paths = MusclePaths(muscle_set) if _paths is None else _paths[0]
        self.hill = HillModel(muscle_set)
        self.muscle_names = tuple(self.paths.names)
        self.pf = PatellofemoralContact(pf_geometry)
        g = pf_geometry
        self.apex = np.asarray(g.patellar_ligament.patella_point_m, float)
        self.tuberosity = np.asarray(g.patellar_ligament.tibia_point_m, float)
        # inextensible, at the length between the mean Lenhart 2015 PT attachments at the zero pose
        # (the strands are within 0-2 % of slack there)
        self.pl_length = float(g.patellar_ligament.length_zero_pose_m)
        st = g.stabilizers
        self.stabilizers = LigamentSet.from_bundles(
            [s.name for s in st], [s.stiffness for s in st], [s.reference_strain for s in st],
            [s.femur_point_m for s in st], [s.patella_point_m for s in st], params.ligament_law.transition_strain,
            reference_length=[s.reference_length_m for s in st], moving_body="patella")
        self.pad_point_body = np.array([0.0, -pad_distance_m, 0.0])
        self.pad_distance_m = pad_distance_m
        self.gravity = SEATED_GRAVITY
        self.extensors = np.array([n in EXTENSORS for n in self.muscle_names])
        self.flexors = np.array([n in FLEXORS for n in self.muscle_names])
        # the muscles of neither group (TFL) on their own, for a role that depends on the angle only
        self.neither = ~(self.extensors | self.flexors)
        self._neither_paths = _paths[1] if _paths is not None else MusclePaths(dataclasses.replace(
            muscle_set, muscles=tuple(m for m, o in zip(muscle_set.muscles, self.neither) if o)))
        self.model = KneeModel(self.kinematics, [
            Muscles("muscles", self.paths, self.hill, EXTENSORS),
            PathBundles("ligaments", self.passive.ligaments),
            TibiofemoralContactElement("tibiofemoral_contact", self.passive.contact),
            PatellofemoralFacets("patellofemoral_contact", self.pf),
            PatellarLigament("patellar_ligament", self.tuberosity, self.apex, self.pl_length),
            PathBundles("patellar_stabilizers", self.stabilizers, prefix="pfl"),
            PadReaction("pad", self.pad_point_body),
            Gravity("gravity", self.kinematics, "tibia", self.gravity),
        ], name="isometric knee")
        self.free_coordinates = tuple(n for n in self.model.coordinate_names if n != "tibia_flexion")
        self._template = EquilibriumProblem(self.model, self.free_coordinates, {"tibia_flexion": 0.0},
                                            balanced=self.model.coordinate_names,
                                            inputs={"activation": np.zeros(len(self.muscle_names)),
                                                    "gravity": self.gravity},
                                            moment_scale_m=MOMENT_SCALE_M, recoverable=RECOVERABLE,
                                            name="isometric equilibrium")
        self.scale = self._template.merit_scale

    def create_data(self) -> KneeData:
        return self.model.create_data()

    def with_muscles(self, muscle_set) -> "IsometricKnee":
        """The same knee with other muscle parameters (forces, slack lengths, fibre lengths): paths,
        which depend only on the attachment and wrap geometry, are shared, not rebuilt (a new model;
        this one is unchanged)."""
        if muscle_set.names != self.muscle_set.names:
            raise Knee3dError(f"with_muscles needs the same muscles {self.muscle_set.names}, got {muscle_set.names}")
        return IsometricKnee(self.params, muscle_set, self.pf_geometry, self.pad_distance_m,
                             _paths=(self.paths, self._neither_paths))

    def problem(self, flexion_rad: float, activation) -> EquilibriumProblem:
        """The isometric equilibrium at ``flexion_rad`` with the muscles at ``activation`` (a copy of one
        problem built with the knee: free every coordinate but the tibial flexion, all twelve rows
        balanced, every multiplier and constraint equation)."""
        a = np.asarray(activation, float)
        if a.shape != (len(self.muscle_names),):
            raise Knee3dError(f"activation: need {len(self.muscle_names)} values ({', '.join(self.muscle_names)}), "
                              f"got shape {a.shape}")
        check_activation(a)
        p = self._template.with_prescribed(tibia_flexion=float(flexion_rad))
        p.inputs = {"activation": a, "gravity": self.gravity}
        return p

    @staticmethod
    def unloaded_problem(problem: EquilibriumProblem, z) -> EquilibriumProblem:
        """``problem`` with the patella unloaded: its pose held at that of ``z``, its facet forces and
        the patellar-ligament tension at 0, its six equations and the three constraint equations
        dropped: the tibia's six equations in its five coordinates and the pad force."""
        fixed = {n: float(v) for n, v in zip(PATELLA_COORDINATES, np.asarray(z)[5:11])}
        fixed.update(pf_medial_N=0.0, pf_lateral_N=0.0, patellar_ligament_N=0.0)
        return problem.reduce(fixed, ("patella_force", "patella_moment", "pf_medial_complementarity",
                                      "pf_lateral_complementarity", "patellar_ligament_length"),
                              name=f"{problem.name}, patella unloaded")

    # ------------------------------------------------------------------------------------------
    def activation(self, task: IsometricTask, moment_arms_flexion: np.ndarray) -> np.ndarray:
        """a = 1 for the task's agonists, ``cocontraction`` for the others, and at least the muscle
        model's ``minimum_activation``. Muscles of neither
        fixed group (TFL) count as agonists where their flexion moment arm (-dL/dphi) points in
        the task's direction at the start pose."""
        ago = self.extensors if task.name == "extension" else self.flexors
        direction = -task.sign  # extension: negative flexion moment arm
        ago = ago | (self.neither & (np.sign(moment_arms_flexion) == direction))
        # the muscle model's activation lower bound (lenhart2015.osim: 0.01) holds for passive muscles too
        return np.maximum(np.where(ago, 1.0, task.cocontraction), self.muscle_set.hill.minimum_activation)

    def task_activation(self, task: IsometricTask, flexion_rad: float) -> np.ndarray:
        """:meth:`activation` with the moment arms of the muscles of neither group (TFL) taken at the
        reference pose of the angle (tibia in pure flexion, every other coordinate 0), so that the
        activation is a function of the task and the angle only, not of a sweep's path (TFL's
        flexion moment arm changes sign near 40 deg). Remembered per (task, angle): a pure function
        of them, asked for at every solve."""
        key = (task.name, task.cocontraction, float(flexion_rad))
        memo = self.__dict__.setdefault("_activation_memo", {})
        a = memo.get(key)
        if a is None:
            if len(memo) >= 4096:
                memo.clear()
            a = memo[key] = self._task_activation(task, flexion_rad)
            a.setflags(write=False)
        return a

    def _task_activation(self, task: IsometricTask, flexion_rad: float) -> np.ndarray:
        q = np.zeros(NQ)
        q[FLEXION] = flexion_rad
        ma = np.zeros(len(self.muscle_names))
        if self.neither.any():
            ev = self._neither_paths.evaluate(self.kinematics.compute(q, derivatives=False), second_order=False)
            ma[self.neither] = -ev.jacobian[:, FLEXION]
        return self.activation(task, ma)

    def q_from_z(self, z, flexion_rad) -> np.ndarray:
        """The configuration of unknowns z at ``flexion_rad`` (the problem's map, by coordinate name)."""
        q = self._template.q_template.copy()
        q[self._template.free] = np.asarray(z, float)[:self._template.n_free]
        q[self.model.coordinate("tibia_flexion")] = flexion_rad
        return q

    def evaluate(self, z, flexion_rad, activation, derivatives=True, details=False, data: KneeData | None = None):
        """Residual (15,), its exact Jacobian (15, 15) and (with ``details``) the state at unknowns
        ``z``, from every element of the model (``problem(...).evaluate``)."""
        data = self.default_data() if data is None else data
        ev = self.problem(flexion_rad, activation).evaluate(data, z, derivatives)
        return ev.r, ev.J, (self.state(ev) if details else None)

    def state(self, ev) -> IsometricState:
        """The named state of an evaluation (contact details filled in)."""
        e = ev.evaluations
        mus, pad, grav = e["muscles"], e["pad"], e["gravity"]
        lam = ev.multipliers
        m = self.model
        pf_force = lam[m.multipliers("patellofemoral_contact")].copy()
        T = float(lam[m.multipliers("patellar_ligament")][0])
        contact = self.passive.contact.with_details(e["tibiofemoral_contact"])
        e = {**e, "tibiofemoral_contact": contact}
        return IsometricState(ev.q, mus.activation, ev.kin, e["ligaments"], contact,
                              e["patellofemoral_contact"].contact, e["patellar_stabilizers"], mus.lengths,
                              mus.moment_arms, mus.forces, mus.hill, pf_force, T, pad.force_N, pad.point,
                              pad.direction, ev.acc.tau.copy(), pad.force_N * pad.unit_generalized_force,
                              grav.generalized_force, e)

    def torque(self, z, flexion_rad, task: "IsometricTask", data: KneeData | None = None) -> float:
        """Dynamometer torque at unknowns ``z``: s (P g_pad + g_gravity)[flexion] (module docstring)."""
        data = self.default_data() if data is None else data
        q = self.q_from_z(z, flexion_rad)
        kin = self.kinematics.compute(q, False, data=data.pin)
        inputs = {"gravity": self.gravity}
        acc = Accumulator(NQ, len(self.model.multiplier_names), len(self.model.equations))
        m = self.model.multipliers("pad")
        pad = self.model.element("pad").add_constraint(kin, np.asarray(z[14:15], float), inputs, None, acc, m.start, 0,
                                                       False)
        grav = self.model.element("gravity").add(kin, inputs, None, acc, False)
        return float(task.sign * (z[14] * pad.unit_generalized_force[FLEXION] + grav.generalized_force[FLEXION]))

    @staticmethod
    def torque_of(state: IsometricState, task: "IsometricTask") -> float:
        """The dynamometer torque of a state (no evaluation)."""
        return float(task.sign * (state.tau_pad[FLEXION] + state.tau_gravity[FLEXION]))

    # ------------------------------------------------------------------------------------------
    def converged(self, r, opts: SolverOptions) -> bool:
        return self._template.converged(r, opts)


SLACK_FORCE_N = 1e-6  # = the force tolerance: a quadriceps head below it is slack


# patellar / knee flexion ratios tried for an unloaded seat, nearest the typical 0.7 first, so that
# the reported pose of an unloaded (statically undetermined) patella does not depend on the path
SEAT_FLEXION_RATIOS = sorted(np.round(np.arange(0.6, 1.251, 0.05), 2), key=lambda r: (abs(r - 0.7), r))


def quadriceps_slack(knee, z, flexion_rad, activation, tol_N: float = SLACK_FORCE_N):
    """(True, q) when an admissible unloaded patellar pose exists at the tibial pose of z: every
    quadriceps head and both patellar stabilizers (mPFL, lPFL) below ``tol_N`` (the force
    tolerance) and the patellar ligament not stretched,
    with the patella seated in the groove (both facets touching, ligament at its length). The
    patellar/knee flexion ratios SEAT_FLEXION_RATIOS are tried in turn (an unloaded patella may rest
    at any admissible pose; the first one found is reported); where none is admissible, the patellar
    pose of z itself is checked. q is the admissible configuration found (else the last one checked).
    Every check starts its inner solvers cold (it leaves no warm start behind)."""
    from .patellofemoral import seat_patella
    q_z = knee.q_from_z(z, flexion_rad)
    ratios = [float(x) for x in SEAT_FLEXION_RATIOS]
    candidates = []
    for ratio in ratios:
        try:
            candidates.append(seat_patella(knee.pf, knee.kinematics, q_z, flexion_ratio=ratio,
                                           ligament_length_m=knee.pl_length)[0])
        except ContactError:
            continue
        if _unloaded_at(knee, candidates[-1], activation, tol_N):
            return True, candidates[-1]
    if _unloaded_at(knee, q_z, activation, tol_N):
        return True, q_z
    return False, (candidates[-1] if candidates else None)


def _unloaded_at(knee, q, activation, tol_N):
    try:
        kin = knee.kinematics.compute(q, False)
        F = knee.hill.solve(knee.paths.evaluate(kin, second_order=False).length, activation).tendon_force
    except RECOVERABLE:
        return False
    xt = kin.tibia.points_to_world(knee.tuberosity[None])[0]
    xa = kin.patella.points_to_world(knee.apex[None])[0]
    not_stretched = np.linalg.norm(xt - xa) <= knee.pl_length + GAP_TOL_M
    stabilizers_slack = np.all(knee.stabilizers.evaluate(kin, False).tensions < tol_N)
    return bool(np.all(F[knee.extensors] < tol_N) and not_stretched and stabilizers_slack)


UNLOADED_UNKNOWNS = np.array([0, 1, 2, 3, 4, 14])  # tibia (5) + pad: the unknowns of the unloaded problem


def implicit_derivative(jacobian: np.ndarray, dresidual_dp: np.ndarray, patella_unloaded: bool) -> np.ndarray:
    """dz/dp = -(dR/dz)^-1 dR/dp (implicit function theorem) from the full Jacobian (15, 15) and
    dR/dp (15, n). With an unloaded patella only the tibial sub-system holds (6 equations in
    UNLOADED_UNKNOWNS); the patella's unknowns then do not move (their rows are zero)."""
    dR = np.asarray(dresidual_dp, float)
    dz = np.zeros((N_UNKNOWNS,) + dR.shape[1:])
    if patella_unloaded:
        dz[UNLOADED_UNKNOWNS] = _implicit_derivative(jacobian[:6][:, UNLOADED_UNKNOWNS], dR[:6])
    else:
        dz[:] = _implicit_derivative(jacobian, dR)
    return dz


def equilibrium_sensitivity(knee: IsometricKnee, result: "IsometricResult", dresidual_dp: np.ndarray,
                            data: KneeData | None = None) -> np.ndarray:
    """dz/dp at a converged equilibrium (:func:`implicit_derivative` with the solver's exact Jacobian
    at the solution); ``dresidual_dp`` (15, n): partial derivatives of the residual at fixed z."""
    if not result.converged:
        raise Knee3dError(f"sensitivity needs a converged equilibrium (status {result.status!r} at "
                          f"{np.degrees(result.flexion_rad):.1f} deg)")
    _, J, _ = knee.evaluate(result.z, result.flexion_rad, result.state.activation, data=data)
    return implicit_derivative(J, dresidual_dp, result.patella_unloaded)


def torque_gradient(knee: IsometricKnee, result: "IsometricResult", step_m: float = 1e-7) -> np.ndarray:
    """d(torque)/dz (15,): exact in the pad force (the torque is linear in it), central differences
    (step ``step_m``, rad for rotations) in the five tibial coordinates; zero for the rest."""
    z, phi, task = result.z, result.flexion_rad, result.task
    data = knee.create_data()
    g = np.zeros(N_UNKNOWNS)
    for i in range(5):
        zp, zm = z.copy(), z.copy()
        zp[i] += step_m
        zm[i] -= step_m
        g[i] = (knee.torque(zp, phi, task, data) - knee.torque(zm, phi, task, data)) / (2 * step_m)
    z1 = z.copy()
    z1[14] = z[14] + 1.0
    g[14] = knee.torque(z1, phi, task, data) - knee.torque(z, phi, task, data)
    return g


def isometric_result(knee: IsometricKnee, task: IsometricTask, flexion_rad: float, z, r, status, message: str,
                     log=(), condition: float = float("nan"), state: IsometricState | None = None,
                     patella_unloaded: bool = False, iterations: int | None = None,
                     converged: bool | None = None) -> IsometricResult:
    """The one constructor of an :class:`IsometricResult` (residual blocks, norm, torque from the state);
    ``converged`` defaults to ``status == "converged"``."""
    r = np.asarray(r, float)
    z = np.asarray(z, float)
    fin = bool(np.all(np.isfinite(r)))
    torque = IsometricKnee.torque_of(state, task) if state is not None else float("nan")
    q = knee.q_from_z(z, flexion_rad) if np.all(np.isfinite(z)) else np.full(NQ, np.nan)
    return IsometricResult(
        task=task, flexion_rad=float(flexion_rad), z=z.copy(), q=q, converged=(status == Status.CONVERGED) if converged is None else converged,
        status=status, message=message, iterations=len(log) if iterations is None else iterations, residual=r.copy(),
        residual_norm=float(np.linalg.norm(knee.scale * r)) if fin else float("inf"),
        tibia_force_residual_N=float(np.abs(r[0:3]).max()), tibia_moment_residual_Nm=float(np.abs(r[3:6]).max()),
        patella_force_residual_N=float(np.abs(r[6:9]).max()),
        patella_moment_residual_Nm=float(np.abs(r[9:12]).max()),
        gap_residual_m=float(np.abs(r[12:14]).max() / KAPPA_GAP), length_residual_m=float(abs(r[14]) / KAPPA_LENGTH),
        jacobian_condition=float(condition), torque_Nm=torque, log=tuple(log), state=state,
        patella_unloaded=patella_unloaded, validity_reasons=tuple(isometric_validity(knee, state)))


def failed_result(knee: IsometricKnee, task: IsometricTask, flexion_rad: float, z, message: str,
                  status: Status = Status.START_FAILED) -> IsometricResult:
    """A result for an angle where no solve could run (no start, or not tried)."""
    return isometric_result(knee, task, flexion_rad, np.asarray(z, float), np.full(N_UNKNOWNS, np.nan), status,
                            message)


def solve_isometric(knee: IsometricKnee, task: IsometricTask, flexion_rad: float, z0, activation=None,
                    options: SolverOptions = SolverOptions(), data: KneeData | None = None) -> IsometricResult:
    """Newton solve of the isometric equilibrium at ``flexion_rad`` from ``z0`` (15 unknowns)
    (:func:`solve_isometric_solution`, its result)."""
    return solve_isometric_solution(knee, task, flexion_rad, z0, activation, options, data)[0]


def solve_isometric_solution(knee: IsometricKnee, task: IsometricTask, flexion_rad: float, z0, activation=None,
                             options: SolverOptions = SolverOptions(), data: KneeData | None = None):
    """Newton solve of the isometric equilibrium at ``flexion_rad`` from ``z0`` (15 unknowns).
    Returns (result, problem, solution): the full problem's :class:`~knee3d.problems.Solution` where
    the full equilibrium converged (its last evaluation gives e.g. the tangent along the flexion,
    ``problem.tangent``), else None.

    If the full solve fails because the patella is unloaded (the quadriceps are slack, as in
    maximum flexion near extension: statics then cannot fix the patella's pose), the tibia and
    pad are solved with the patella at a pose where every patellar force is exactly zero
    (:meth:`IsometricKnee.unloaded_problem`), and the result says ``patella_unloaded=True``.
    ``data``: the warm starts to use (default: ``knee.default_data()``, this thread's).
    ``flexion_rad`` outside 0-100 deg (0-1.75 rad) is refused before any work.
    """
    flexion_rad = check_flexion_rad(flexion_rad, "isometric")
    data = knee.default_data() if data is None else data
    z0 = np.asarray(z0, float)
    if activation is None:
        activation = knee.task_activation(task, flexion_rad)
    problem = knee.problem(flexion_rad, activation)
    # only quadriceps that are not agonists can be slack (passive: at most the activation lower bound)
    passive_quads = bool(np.all(activation[knee.extensors] <= knee.muscle_set.hill.minimum_activation))

    def try_unloaded(z_start):
        reduced = knee.unloaded_problem(problem, z_start)
        lam = np.zeros(len(knee.model.multiplier_names))
        lam[knee.model.multipliers("pad")] = z_start[14]
        sol = newton(reduced, data, reduced.z_from(knee.q_from_z(z_start, flexion_rad), lam), options)
        if not sol.converged:
            return None
        z_u = np.zeros(N_UNKNOWNS)
        z_u[:5], z_u[14] = sol.z[:5], sol.z[5]
        z_u[5:11] = z_start[5:11]
        again = quadriceps_slack(knee, z_u, flexion_rad, activation)
        if not again[0]:
            return None
        z_u[5:11] = again[1][6:12]  # reported at the seated pose
        return sol, z_u

    unloaded = None
    # the unloaded mode first only from an unloaded start (T = lambda = 0, as an unloaded solution
    # leaves them); from a loaded start Newton first, the unloaded mode where it fails
    if passive_quads and not np.any(z0[11:14]) and quadriceps_slack(knee, z0, flexion_rad, activation)[0]:
        unloaded = try_unloaded(z0)
    sol = None
    if unloaded is None:
        sol = newton(problem, data, z0, options)
        if not sol.converged and passive_quads:
            unloaded = try_unloaded(z0)
    if unloaded is not None:
        red, z_u = unloaded
        r = np.zeros(N_UNKNOWNS)
        r[:6] = red.r
        state = None
        try:  # the state at the seated patellar pose
            state = knee.state(problem.evaluate(data, z_u, derivatives=False))
        except RECOVERABLE:
            pass
        return isometric_result(knee, task, flexion_rad, z_u, r, Status.CONVERGED,
                                "converged (quadriceps slack: patella unloaded)", red.log, red.condition, state,
                                patella_unloaded=True), problem, None
    return _result_of(knee, task, flexion_rad, sol), problem, (sol if sol.converged else None)


def _result_of(knee, task, flexion_rad, sol: Solution) -> IsometricResult:
    ev = sol.evaluation
    state = knee.state(ev) if ev is not None and not ev.compiled else None
    message = sol.message if sol.converged else (
        f"{sol.message}; stopped after {sol.iterations} iterations at scaled residual {sol.residual_norm():.3e}")
    return isometric_result(knee, task, flexion_rad, sol.z, sol.r, sol.status, message, sol.log, sol.condition, state)


def with_message(result: IsometricResult, message: str, **changes) -> IsometricResult:
    """A copy of ``result`` with another message (and other fields changed)."""
    return replace(result, message=message, **changes)
