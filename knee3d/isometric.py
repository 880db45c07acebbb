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
The Jacobian is exact and the solver is :func:`~knee3d.equilibrium.newton_solve`.

Reported torque (what a dynamometer reports after its gravity correction): the knee's net moment
about the flexion coordinate in the task direction, torque = s (tau_pad + tau_gravity) with
s = +1 for extension and -1 for flexion, i.e. the moment of the pad force about the femoral
flexion axis corrected by the moment of the limb's weight at the same pose.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from .equilibrium import SEATED_GRAVITY, PassiveKnee, SolverOptions, newton_solve
from .errors import ContactError, Knee3dError
from .kinematics import FLEXION, NQ, point_jacobians, wrench_generalized_force
from .ligaments import LigamentSet
from .muscles import HillModel, MusclePaths, MuscleSolveError
from .patellofemoral import PatellofemoralContact

EXTENSORS = ("RF", "VMED", "VINT", "VLAT")
FLEXORS = ("BFSH", "BFLH", "TEN", "MEM", "GASLAT", "GASMED", "GRA", "SAR")
# muscles in neither group (TFL) are agonists where their moment arm points in the task direction
TASKS = ("extension", "flexion")
Q_FREE = np.array([0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 11])
N_UNKNOWNS = 15
KAPPA_GAP = 1e5  # N/m
KAPPA_LENGTH = 1e5  # N/m
FB_SMOOTHING_N = 1e-6
GAP_TOL_M = 1e-9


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
    pad_force_N: float
    pad_point: np.ndarray
    pad_direction: np.ndarray
    generalized_force: np.ndarray  # (NQ,)
    tau_pad: np.ndarray
    tau_gravity: np.ndarray


@dataclass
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


class IsometricKnee:
    """Tibia + patella + 12 ligaments + 2 TF contacts + 2 rigid PF contacts + patellar ligament +
    13 muscles + pad; built once from the knee, muscle and patellofemoral parameters."""

    def __init__(self, params, muscle_set, pf_geometry, pad_distance_m: float = 0.35):
        if not 0.1 <= pad_distance_m <= 0.6:
            raise Knee3dError(f"pad distance must lie in [0.1, 0.6] m below the knee, got {pad_distance_m}")
        self.params = params
        self.muscle_set = muscle_set
        self.pf_geometry = pf_geometry
        self.passive = PassiveKnee(params)
        self.kinematics = self.passive.kinematics
        self.paths = MusclePaths(muscle_set)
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
            reference_length=[s.reference_length_m for s in st])
        self.pad_point_body = np.array([0.0, -pad_distance_m, 0.0])
        self.pad_distance_m = pad_distance_m
        self.gravity = SEATED_GRAVITY
        self._ext = np.array([n in EXTENSORS for n in self.muscle_names])
        self._flex = np.array([n in FLEXORS for n in self.muscle_names])
        self.scale = np.ones(N_UNKNOWNS)
        self.scale[3:6] = 1 / 0.05  # tibial moments -> N
        self.scale[9:12] = 1 / 0.02  # patellar moments -> N

    def with_muscles(self, muscle_set) -> "IsometricKnee":
        """The same knee with other muscle parameters (forces, slack lengths, fibre lengths): paths,
        which depend only on the attachment and wrap geometry, are shared, not rebuilt."""
        if muscle_set.names != self.muscle_set.names:
            raise Knee3dError(f"with_muscles needs the same muscles {self.muscle_set.names}, got {muscle_set.names}")
        new = copy.copy(self)
        new.muscle_set = muscle_set
        new.hill = HillModel(muscle_set)
        return new

    def warm_state(self):
        """A copy of the inner solvers' warm starts (muscle wrap paths, patellofemoral and
        tibiofemoral contact points), which start from their last solution."""
        return (copy.deepcopy(self.paths._warm), [None if w is None else w.copy() for w in self.pf._warm],
                [None if w is None else w.copy() for w in self.passive.contact._warm])

    def set_warm_state(self, state) -> None:
        """Restore warm starts taken by :meth:`warm_state` (results then do not depend on what was solved before)."""
        paths, pf, tf = state
        self.paths._warm = copy.deepcopy(paths)
        self.pf._warm = [None if w is None else w.copy() for w in pf]
        self.passive.contact._warm = [None if w is None else w.copy() for w in tf]

    # ------------------------------------------------------------------------------------------
    def activation(self, task: IsometricTask, moment_arms_flexion: np.ndarray) -> np.ndarray:
        """a = 1 for the task's agonists, ``cocontraction`` for the others. Muscles of neither
        fixed group (TFL) count as agonists where their flexion moment arm (-dL/dphi) points in
        the task's direction at the start pose."""
        ago = self._ext if task.name == "extension" else self._flex
        other = ~(self._ext | self._flex)
        direction = -task.sign  # extension: negative flexion moment arm
        ago = ago | (other & (np.sign(moment_arms_flexion) == direction))
        return np.where(ago, 1.0, task.cocontraction)

    def q_from_z(self, z, flexion_rad) -> np.ndarray:
        q = np.zeros(NQ)
        q[Q_FREE] = z[:11]
        q[FLEXION] = flexion_rad
        return q

    def evaluate(self, z, flexion_rad, activation, derivatives=True, details=False):
        """Residual (15,), its exact Jacobian (15, 15) and the state at unknowns ``z``."""
        q = self.q_from_z(z, flexion_rad)
        lam = z[11:13]
        T = z[13]
        P = z[14]
        kin = self.kinematics.compute(q, derivatives)
        tib, pat = kin.tibia, kin.patella
        lig = self.passive.ligaments.evaluate(tib, derivatives)
        con = self.passive.contact.evaluate(tib, derivatives, details)
        stab = self.stabilizers.evaluate(pat, derivatives)
        paths = self.paths.evaluate(kin, second_order=derivatives)
        hill = self.hill.solve(paths.length, activation)
        F = hill.tendon_force
        pf = self.pf.evaluate(kin, derivatives)
        if pf.dgap_dq is None:  # first derivative by the envelope theorem: -J^T [n; x x n]
            Jp = pat.jacobian
            dgap = -(pf.normals @ Jp[:3] + np.cross(pf.groove_points, pf.normals) @ Jp[3:])
        else:
            dgap = pf.dgap_dq
        nq = NQ
        # patellar ligament (inextensible): forces -T u on the tibia, +T u on the patella
        xt = tib.points_to_world(self.tuberosity[None])[0]
        xa = pat.points_to_world(self.apex[None])[0]
        d = xt - xa
        L = np.sqrt(d @ d)
        u = d / L
        Jt = point_jacobians(xt[None], tib.jacobian)[0]
        Ja = point_jacobians(xa[None], pat.jacobian)[0]
        dd = Jt - Ja
        grad_c = u @ dd  # (nq,)
        du = (np.eye(3) - np.outer(u, u)) @ dd / L
        # pad: perpendicular to the shank in the sagittal plane
        y_t = tib.rotation[:, 1]
        w = np.array([y_t[1], -y_t[0], 0.0])  # y_T x z_F
        nw = np.sqrt(w @ w)
        e_pad = w / nw
        x_pad = tib.points_to_world(self.pad_point_body[None])[0]
        com = tib.points_to_world(np.asarray(self.params.shank.com_m, float)[None])[0]
        f_grav = self.params.shank.mass_kg * self.gravity

        # tibia: every point force in one wrench
        dy = np.cross(tib.jacobian[3:].T, y_t).T  # (3, nq)
        dw = np.array([dy[1], -dy[0], np.zeros(nq)])
        de = (np.eye(3) - np.outer(e_pad, e_pad)) @ dw / nw
        x_T = np.concatenate([lig.tibia_points, con.femur_points, [com, x_pad, xt]])
        f_T = np.concatenate([lig.forces_on_tibia, con.forces_on_tibia, [f_grav, P * e_pad, -T * u]])
        x_P = np.concatenate([stab.tibia_points, [xa]])
        f_P = np.concatenate([stab.forces_on_tibia, [T * u]])
        J = None
        if derivatives:
            df_T = np.concatenate([lig.dforces_dq, con.dforces_dq, np.zeros((1, 3, nq)), (P * de)[None],
                                   (-T * du)[None]])
            dx_T = np.concatenate([point_jacobians(lig.tibia_points, tib.jacobian), con.dpoints_dq,
                                   point_jacobians(np.array([com, x_pad, xt]), tib.jacobian)])
            df_P = np.concatenate([stab.dforces_dq, (T * du)[None]])
            tau_T, dtau_T = wrench_generalized_force(tib, x_T, f_T, df_T, dx_dq=dx_T)
            tau_P, dtau_P = wrench_generalized_force(pat, x_P, f_P, df_P)
        else:
            tau_T, _ = wrench_generalized_force(tib, x_T, f_T)
            tau_P, _ = wrench_generalized_force(pat, x_P, f_P)
        tau_m = -F @ paths.jacobian
        tau_pf = lam @ dgap
        tau = tau_T + tau_P + tau_m + tau_pf
        # residual
        a_fb = KAPPA_GAP * pf.gap
        root = np.sqrt(a_fb**2 + lam**2 + 2 * FB_SMOOTHING_N**2)
        r = np.concatenate([tau[:6], tau[6:], a_fb + lam - root, [KAPPA_LENGTH * (L - self.pl_length)]])
        if derivatives:
            dtau = dtau_T + dtau_P
            dtau -= np.einsum("m,mi,mj->ij", hill.dforce_dlength, paths.jacobian, paths.jacobian)
            dtau -= np.einsum("m,mij->ij", F, paths.hessian)
            dtau += np.einsum("c,cij->ij", lam, pf.d2gap_dq2)
            J = np.zeros((N_UNKNOWNS, N_UNKNOWNS))
            J[:12, :11] = dtau[:, Q_FREE]
            J[:12, 11:13] = pf.dgap_dq.T
            J[:12, 13] = -self._unit_generalized(tib, pat, xt, xa, u)
            J[:12, 14] = self._pad_generalized(tib, x_pad, e_pad)
            dphi_da = 1 - a_fb / root
            dphi_db = 1 - lam / root
            J[12:14, :11] = (dphi_da * KAPPA_GAP)[:, None] * pf.dgap_dq[:, Q_FREE]
            J[12, 11] = dphi_db[0]
            J[13, 12] = dphi_db[1]
            J[14, :11] = KAPPA_LENGTH * grad_c[Q_FREE]
        state = None
        if details:
            tau_pad = self._pad_generalized(tib, x_pad, e_pad) * P
            tau_grav, _ = wrench_generalized_force(tib, com[None], f_grav[None])
            state = IsometricState(q, activation, kin, lig, con, pf, stab, paths.length, -paths.jacobian, F, hill,
                                   lam.copy(), float(T), float(P), x_pad, e_pad, tau, tau_pad, tau_grav)
        return r, J, state

    def evaluate_tibia_only(self, z, flexion_rad, activation):
        """The 6 tibial equations with an unloaded patella (T = lambda = 0) and their Jacobian
        (6, 15); muscles act on the tibia through their tibial attachments only."""
        r, J, st = self.evaluate(z, flexion_rad, activation)
        return r[:6], J[:6], st

    def torque(self, z, flexion_rad, task: "IsometricTask") -> float:
        """Dynamometer torque at unknowns ``z``: s (P g_pad + g_gravity)[flexion] (module docstring)."""
        kin = self.kinematics.compute(self.q_from_z(z, flexion_rad), False)
        tib = kin.tibia
        y_t = tib.rotation[:, 1]
        w = np.array([y_t[1], -y_t[0], 0.0])
        e_pad = w / np.sqrt(w @ w)
        x_pad = tib.points_to_world(self.pad_point_body[None])[0]
        com = tib.points_to_world(np.asarray(self.params.shank.com_m, float)[None])[0]
        g_pad = self._pad_generalized(tib, x_pad, e_pad)
        g_grav, _ = wrench_generalized_force(tib, com[None], (self.params.shank.mass_kg * self.gravity)[None])
        return float(task.sign * (z[14] * g_pad[FLEXION] + g_grav[FLEXION]))

    @staticmethod
    def _unit_generalized(tib, pat, xt, xa, u):
        """Generalized force of a unit tension: -u on the tibia at xt, +u on the patella at xa."""
        a, _ = wrench_generalized_force(tib, xt[None], -u[None])
        b, _ = wrench_generalized_force(pat, xa[None], u[None])
        return -(a + b)

    @staticmethod
    def _pad_generalized(tib, x_pad, e_pad):
        t, _ = wrench_generalized_force(tib, x_pad[None], e_pad[None])
        return t

    # ------------------------------------------------------------------------------------------
    def converged(self, r, opts: SolverOptions) -> bool:
        ok = (np.all(np.abs(r[[0, 1, 2, 6, 7, 8]]) <= opts.force_tol_N)
              and np.all(np.abs(r[[3, 4, 5, 9, 10, 11]]) <= opts.moment_tol_Nm)
              and abs(r[14]) / KAPPA_LENGTH <= GAP_TOL_M)
        if not ok:
            return False
        # complementarity within tolerance: |FB| in N <-> gap of active facets <= 1e-9 m
        return bool(np.all(np.abs(r[12:14]) <= KAPPA_GAP * GAP_TOL_M))

    @staticmethod
    def limit(dz, opts: SolverOptions):
        trans = np.abs(dz[[0, 1, 2, 5, 6, 7]]).max() / opts.max_translation_step_m
        rot = np.abs(dz[[3, 4, 8, 9, 10]]).max() / opts.max_rotation_step_rad
        worst = max(trans, rot)
        return dz / worst if worst > 1.0 else dz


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
    pose of z itself is checked. q is the admissible configuration found (else the last one checked)."""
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
    except (ContactError, MuscleSolveError):
        return False
    xt = kin.tibia.points_to_world(knee.tuberosity[None])[0]
    xa = kin.patella.points_to_world(knee.apex[None])[0]
    not_stretched = np.linalg.norm(xt - xa) <= knee.pl_length + GAP_TOL_M
    stabilizers_slack = np.all(knee.stabilizers.evaluate(kin.patella, False).tensions < tol_N)
    return bool(np.all(F[knee._ext] < tol_N) and not_stretched and stabilizers_slack)


def _solve_unloaded(knee, task, flexion_rad, z, activation, options):
    """Tibia + pad when the quadriceps are slack: the patella then carries no load (patellar
    ligament, contacts and stabilizers at zero force) and acts on nothing, and statics leave its
    pose undetermined. Solves the 6 tibial equations for the 5 tibial coordinates and the pad."""
    idx = np.array([0, 1, 2, 3, 4, 14])
    z = z.copy()
    z[11:14] = 0.0

    def fun(y):
        w = z.copy()
        w[idx] = y
        r, J, st = knee.evaluate_tibia_only(w, flexion_rad, activation)
        return r, J[:, idx], st

    out = newton_solve(fun, z[idx], knee.scale[:6],
                       lambda r: (np.all(np.abs(r[:3]) <= options.force_tol_N)
                                  and np.all(np.abs(r[3:6]) <= options.moment_tol_Nm)),
                       lambda dy: np.concatenate([knee.limit(np.concatenate([dy[:5], np.zeros(10)]), options)[:5],
                                                  dy[5:]]),
                       options, recoverable=(ContactError, MuscleSolveError))
    z[idx] = out.z
    return z, out


UNLOADED_UNKNOWNS = np.array([0, 1, 2, 3, 4, 14])  # tibia (5) + pad: the unknowns of _solve_unloaded


def equilibrium_sensitivity(knee: IsometricKnee, result: "IsometricResult", dresidual_dp: np.ndarray) -> np.ndarray:
    """dz/dp at a converged equilibrium by the implicit function theorem: R(z(p), p) = 0 gives
    dz/dp = -(dR/dz)^-1 dR/dp, with the solver's exact Jacobian dR/dz at the solution.

    ``dresidual_dp`` (15, n): partial derivatives of the residual at fixed z. With an unloaded
    patella only the tibial sub-system (6 equations in the tibial coordinates and the pad) holds;
    the patella's unknowns then do not move (their rows are zero).
    """
    if not result.converged:
        raise Knee3dError(f"sensitivity needs a converged equilibrium (status {result.status!r} at "
                          f"{np.degrees(result.flexion_rad):.1f} deg)")
    _, J, _ = knee.evaluate(result.z, result.flexion_rad, result.state.activation)
    dR = np.asarray(dresidual_dp, float)
    dz = np.zeros((N_UNKNOWNS, dR.shape[1]))
    if result.patella_unloaded:
        idx = UNLOADED_UNKNOWNS
        dz[idx] = -np.linalg.solve(J[:6][:, idx], dR[:6])
    else:
        dz[:] = -np.linalg.solve(J, dR)
    return dz


def torque_gradient(knee: IsometricKnee, result: "IsometricResult", step_m: float = 1e-7) -> np.ndarray:
    """d(torque)/dz (15,): exact in the pad force (the torque is linear in it), central differences
    (step ``step_m``, rad for rotations) in the five tibial coordinates; zero for the rest."""
    z, phi, task = result.z, result.flexion_rad, result.task
    g = np.zeros(N_UNKNOWNS)
    for i in range(5):
        zp, zm = z.copy(), z.copy()
        zp[i] += step_m
        zm[i] -= step_m
        g[i] = (knee.torque(zp, phi, task) - knee.torque(zm, phi, task)) / (2 * step_m)
    z1 = z.copy()
    z1[14] = z[14] + 1.0
    g[14] = knee.torque(z1, phi, task) - knee.torque(z, phi, task)
    return g


def solve_isometric(knee: IsometricKnee, task: IsometricTask, flexion_rad: float, z0, activation=None,
                    options: SolverOptions = SolverOptions()) -> IsometricResult:
    """Newton solve of the isometric equilibrium at ``flexion_rad`` from ``z0`` (15 unknowns).

    If the full solve fails because the patella is unloaded (the quadriceps are slack, as in
    maximum flexion near extension: statics then cannot fix the patella's pose), the tibia and
    pad are solved with the patella at a pose where every patellar force is exactly zero, and
    the result says ``patella_unloaded=True``.
    """
    z0 = np.asarray(z0, float)
    if activation is None:
        q0 = knee.q_from_z(z0, flexion_rad)
        try:
            ma = -knee.paths.evaluate(knee.kinematics.compute(q0), second_order=False).jacobian[:, FLEXION]
        except MuscleSolveError as exc:
            raise Knee3dError(f"cannot classify agonists at the start pose: {exc}") from exc
        activation = knee.activation(task, ma)
    unloaded = False
    passive_quads = not np.any(activation[knee._ext])  # only passive quadriceps can be slack

    def try_unloaded(z_start):
        z_u, o = _solve_unloaded(knee, task, flexion_rad, z_start, activation, options)
        if o.status != "converged":
            return None
        again = quadriceps_slack(knee, z_u, flexion_rad, activation)
        if not again[0]:
            return None
        z_u[5:11] = again[1][6:12]  # reported at the seated pose
        r = np.zeros(N_UNKNOWNS)
        r[:6] = o.r
        return type(o)(z_u, r, o.state, "converged", "converged (quadriceps slack: patella unloaded)", o.log,
                       o.condition)

    out = None
    if passive_quads and quadriceps_slack(knee, z0, flexion_rad, activation)[0]:
        out = try_unloaded(z0)
    if out is None:
        out = newton_solve(lambda z: knee.evaluate(z, flexion_rad, activation), z0, knee.scale,
                           lambda r: knee.converged(r, options), lambda dz: knee.limit(dz, options), options,
                           recoverable=(ContactError, MuscleSolveError))
        if out.status != "converged" and passive_quads:
            alt = try_unloaded(z0)
            out = alt if alt is not None else out
    unloaded = out.message.startswith("converged (quadriceps slack")
    r = out.r
    state = None
    torque = float("nan")
    if out.state is not None or np.all(np.isfinite(r)):
        try:
            _, _, state = knee.evaluate(out.z, flexion_rad, activation, derivatives=False, details=True)
            torque = knee.torque(out.z, flexion_rad, task)
        except (ContactError, MuscleSolveError):
            state = None
    status = out.status
    fin = np.isfinite(r)
    res = IsometricResult(
        task=task, flexion_rad=float(flexion_rad), z=out.z.copy(), q=knee.q_from_z(out.z, flexion_rad),
        converged=status == "converged", status=status,
        message=out.message if status == "converged" else
        f"{out.message}; stopped after {len(out.log)} iterations at scaled residual "
        f"{np.linalg.norm(knee.scale * r) if fin.all() else float('inf'):.3e}",
        iterations=len(out.log), residual=r.copy(),
        residual_norm=float(np.linalg.norm(knee.scale * r)) if fin.all() else float("inf"),
        tibia_force_residual_N=float(np.abs(r[0:3]).max()), tibia_moment_residual_Nm=float(np.abs(r[3:6]).max()),
        patella_force_residual_N=float(np.abs(r[6:9]).max()),
        patella_moment_residual_Nm=float(np.abs(r[9:12]).max()),
        gap_residual_m=float(np.abs(r[12:14]).max() / KAPPA_GAP), length_residual_m=float(abs(r[14]) / KAPPA_LENGTH),
        jacobian_condition=out.condition, torque_Nm=torque, log=out.log, state=state, patella_unloaded=unloaded)
    return res
