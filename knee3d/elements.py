"""The knee's force elements on the contract of ``knee3d.model``: each adds its generalized force
and its exact q-derivative into the accumulator, from its own compiled kernel.

Force elements: :class:`PathBundles` (ligament bundles and the patellar stabilizers: path x
Blankevoort law), :class:`Muscles` (path x Hill, activation an input), :class:`TibiofemoralContact`
(elastic layer), :class:`Gravity` (weight and centre of mass from the Pinocchio model),
:class:`TibialRigLoad` (an in vitro rig's force and moments on the tibia). Constraint elements:
:class:`PatellofemoralFacets` (rigid facets, complementarity), :class:`PatellarLigament`
(inextensible), :class:`PadReaction` (the dynamometer pad: a multiplier without an equation,
paired with the prescribed flexion).

Generalized forces follow ``knee3d.kinematics``: a path of length L(q) under tension T gives
tau = -T dL/dq and d tau/dq = -(dT/dL) dL dL^T - T d2L/dq2; point forces f_i at world points x_i
on one body give tau = J^T [sum f; sum x x f] (:func:`~knee3d.kinematics.wrench_kernel`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from .contact import TibiofemoralContact as _ContactGeometry
from .contact import tf_into
from .hill import HillParameters, hill_into
from .kinematics import BODIES, FLEXION, cross, point_jacobians_kernel, wrench_kernel
from .ligaments import LigamentSet, bundles_into, path_accumulate_kernel
from .model import ConstraintElement, Equation, ForceElement
from .muscles import HillModel, MusclePaths
from .paths import PathBuffers, paths_into
from .patellofemoral import PatellofemoralContact, pf_gaps_into

_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

KAPPA_GAP = 1e5  # N/m: units of the complementarity equation (a gap in m times kappa is in N)
KAPPA_LENGTH = 1e5  # N/m: units of the inextensibility equation
FB_SMOOTHING_N = 1e-6  # Fischer-Burmeister smoothing (shifts gap * lambda by mu^2)
GAP_TOL_M = 1e-9  # a constraint holds when its geometric residual is below this


@_jit
def wrench_into_kernel(J, dJ, x, f, df, dx, moment, dmoment, derivatives, tau, dtau):
    """tau += J^T W and (with ``derivatives``) dtau += d(J^T W)/dq (:func:`wrench_kernel`), in place;
    returns the element's own tau."""
    t, dt = wrench_kernel(J, dJ, x, f, df, dx, moment, dmoment, derivatives)
    n = t.shape[0]
    for k in range(n):
        tau[k] += t[k]
    if derivatives:
        for k in range(n):
            for j in range(n):
                dtau[k, j] += dt[k, j]
    return t


_NO_DJ = np.zeros((6, 12, 12))
_NO_D3 = np.zeros((1, 3, 12))
_ZERO3 = np.zeros(3)
_ZERO3N = np.zeros((3, 12))


# ----------------------------------------------------------------------------------------------
# force elements

class PathBundles(ForceElement):
    """Ligament bundles (or the patellar stabilizers) on their paths, Blankevoort (1991) law."""

    def __init__(self, name: str, ligaments: LigamentSet, prefix: str = "lig"):
        self.name = name
        self.ligaments = ligaments
        self.prefix = prefix
        self.uses_patella = ligaments.paths.uses_patella

    def workspace(self):
        return self.ligaments.paths.workspace()

    def add(self, kin, inputs, workspace, acc, derivatives):
        return self.ligaments.evaluate_into(kin, acc.tau, acc.dtau_dq, derivatives, workspace=workspace)

    kernel = ("knee3d.elements", "path_bundles_kernel")

    def kernel_parameters(self, workspace):
        return self.ligaments.kernel_parameters(workspace)

    def evaluation_from(self, p, kin, inputs, multipliers, acc, m, derivatives):
        return self.ligaments.state_from(p, kin.stacked(), derivatives)

    def columns(self, ev) -> dict:
        row = {}
        for n, T, e in zip(self.ligaments.names, ev.tensions, ev.strains):
            row[f"{self.prefix}_{n}_N"] = T
            if self.prefix == "lig":
                row[f"{self.prefix}_{n}_strain"] = e
        return row


_NO_D2L = np.zeros((1, 12, 12))


@dataclass
class MuscleEvaluation:
    """Paths (lengths, dL/dq), the Hill solution and the activation of every muscle."""

    path: object
    hill: object
    activation: np.ndarray

    @property
    def forces(self) -> np.ndarray:
        return self.hill.tendon_force

    @property
    def lengths(self) -> np.ndarray:
        return self.path.length

    @property
    def moment_arms(self) -> np.ndarray:
        """(n, nq) r = -dL/dq."""
        return -self.path.jacobian


class Muscles(ForceElement):
    """Musculotendon units: path x isometric Hill model at the input ``activation`` (n,)."""

    inputs = ("activation",)

    def __init__(self, name: str, paths: MusclePaths, hill: HillModel, extensors=()):
        self.name = name
        self.paths = paths
        self.hill = hill
        self.names = tuple(paths.names)
        self._extensors = np.array([n in extensors for n in self.names])
        self.uses_patella = paths.uses_patella

    def workspace(self):
        return self.paths.workspace()

    def add(self, kin, inputs, workspace, acc, derivatives):
        p = self.paths.evaluate(kin, second_order=derivatives, workspace=workspace)
        act = inputs["activation"]  # (checked once, where the problem took it)
        h = self.hill.solve(p.length, act, check=False)
        path_accumulate_kernel(h.tendon_force, h.dforce_dlength, p.jacobian, p.hessian if derivatives else _NO_D2L,
                               acc.tau, acc.dtau_dq, derivatives)
        if derivatives:  # d tau/d a_m = -(dF_m/da_m) dL_m/dq (a muscle's activation moves only its force)
            d = -(self.hill.dforce_dactivation(h)[:, None] * p.jacobian).T
            prev = acc.dtau_dinputs.get("activation")
            acc.dtau_dinputs["activation"] = d if prev is None else prev + d
        return MuscleEvaluation(p, h, act)

    kernel = ("knee3d.elements", "muscles_kernel")

    def kernel_parameters(self, workspace):
        return MuscleParameters(self.paths.buffers(workspace), self.hill.kernel_parameters())

    def kernel_inputs(self, inputs):
        return np.asarray(inputs["activation"], float)

    def evaluation_from(self, p, kin, inputs, multipliers, acc, m, derivatives):
        path = self.paths.evaluation_from(p.paths, kin.stacked(), derivatives)
        act = inputs["activation"]
        return MuscleEvaluation(path, self.hill.solve(path.length, act, check=False), act)

    def columns(self, ev) -> dict:
        row = {f"mus_{n}_N": F for n, F in zip(self.names, ev.forces)}
        row["quadriceps_N"] = float(ev.forces[self._extensors].sum())
        for n, L, r, a in zip(self.names, ev.lengths, ev.moment_arms[:, FLEXION], ev.activation):
            row[f"mus_{n}_length_mm"] = 1e3 * L
            row[f"mus_{n}_flexion_moment_arm_mm"] = 1e3 * r
            row[f"mus_{n}_activation"] = a
        return row


class TibiofemoralContact(ForceElement):
    """The medial and lateral elastic-layer contacts (``knee3d.contact``): forces along the plateau
    normals at the femoral contact points, which slide (exact dx/dq)."""

    uses_patella = False

    def __init__(self, name: str, contact: _ContactGeometry):
        self.name = name
        self.contact = contact

    def workspace(self):
        return self.contact.workspace()

    def add(self, kin, inputs, workspace, acc, derivatives):
        tib = kin.tibia
        con = self.contact.evaluate(tib, derivatives, details=False, workspace=workspace)
        if derivatives:
            wrench_into_kernel(tib.jacobian, tib.jacobian_derivative, con.femur_points, con.forces_on_tibia,
                               con.dforces_dq, con.dpoints_dq, _ZERO3, _ZERO3N, True, acc.tau, acc.dtau_dq)
        else:
            wrench_into_kernel(tib.jacobian, _NO_DJ, con.femur_points, con.forces_on_tibia, _NO_D3, _NO_D3,
                               _ZERO3, _ZERO3N, False, acc.tau, acc.dtau_dq)
        return con

    kernel = ("knee3d.elements", "tibiofemoral_contact_kernel")

    def kernel_parameters(self, workspace):
        return self.contact.kernel_parameters(workspace, BODIES.index("tibia"))

    def evaluation_from(self, p, kin, inputs, multipliers, acc, m, derivatives):
        return self.contact.state_from(p, derivatives)

    def columns(self, con) -> dict:
        if np.isnan(con.area).all():
            con = self.contact.with_details(con)
        row = {f"tf_{c}_N": con.force[i] for i, c in enumerate(self.contact.names)}
        row["tf_total_N"] = float(con.force.sum())
        for i, c in enumerate(self.contact.names):
            row[f"tf_{c}_depth_mm"] = 1e3 * con.depth[i]
            row[f"tf_{c}_depth_ratio"] = con.depth_ratio[i]
            row[f"tf_{c}_area_mm2"] = 1e6 * con.area[i]
            for axis, v in zip("xyz", con.femur_points[i]):
                row[f"tf_{c}_point_{axis}_mm"] = 1e3 * v
        return row


@dataclass
class PointForceEvaluation:
    """A body's point force: where (world), how much (N), and its generalized force (nq,)."""

    point: np.ndarray
    force: np.ndarray
    generalized_force: np.ndarray


class Gravity(ForceElement):
    """The weight of ``body`` at its centre of mass, both read from the Pinocchio model's inertia;
    the gravity vector (m/s^2, femoral frame) is the input ``gravity`` (None: no gravity) or, without
    that input, ``gravity_m_s2``."""

    inputs = ("gravity",)

    def __init__(self, name: str, kinematics, body: str = "tibia", gravity_m_s2=None):
        self.name = name
        self.body = body
        self.uses_patella = body == "patella"
        self.mass_kg, self.com_body = kinematics.body_mass(body)
        self.gravity_m_s2 = None if gravity_m_s2 is None else np.asarray(gravity_m_s2, float)

    def add(self, kin, inputs, workspace, acc, derivatives):
        g = inputs.get("gravity", self.gravity_m_s2)
        if g is None:
            return None
        b = kin.body(self.body)
        x, f, tau = _gravity_into_kernel(b.rotation, b.translation, b.jacobian,
                                         b.jacobian_derivative if derivatives else _NO_DJ, self.com_body,
                                         self.mass_kg * np.asarray(g, float), derivatives, acc.tau, acc.dtau_dq)
        return PointForceEvaluation(x[0], f[0], tau)

    kernel = ("knee3d.elements", "gravity_kernel")

    def kernel_parameters(self, workspace):
        return BodyPointParameters(BODIES.index(self.body), np.asarray(self.com_body, float), np.zeros(6 + 12))

    def evaluation_from(self, p, kin, inputs, multipliers, acc, m, derivatives):
        if inputs.get("gravity", self.gravity_m_s2) is None:
            return None
        return PointForceEvaluation(p.out[:3].copy(), p.out[3:6].copy(), p.out[6:].copy())

    def kernel_inputs(self, inputs):
        g = inputs.get("gravity", self.gravity_m_s2)
        if g is None:
            return np.zeros(4)
        return np.concatenate([[1.0], self.mass_kg * np.asarray(g, float)])


@_jit
def _gravity_into_kernel(R, t, J, dJ, com_body, weight, derivatives, tau, dtau):
    """The weight at the body's centre of mass x = R c + t (x moves with the body; the force is constant)."""
    nq = J.shape[1]
    x = np.empty((1, 3))
    f = np.empty((1, 3))
    for a in range(3):
        x[0, a] = (R[a, 0] * com_body[0] + R[a, 1] * com_body[1] + R[a, 2] * com_body[2]) + t[a]
        f[0, a] = weight[a]
    dx = point_jacobians_kernel(x, J) if derivatives else np.zeros((1, 3, nq))
    g = wrench_into_kernel(J, dJ, x, f, np.zeros((1, 3, nq)), dx, np.zeros(3), np.zeros((3, nq)), derivatives,
                           tau, dtau)
    return x, f, g


class TibialRigLoad(ForceElement):
    """An in vitro rig's load on the tibia (input ``load``, a :class:`~knee3d.equilibrium.TibialLoad`)
    at the tibial origin: anterior force along the floating axis e = Rz(-phi) x_F, compression along
    the tibial long axis y_T, varus moment about e, internal moment about y_T."""

    inputs = ("load",)
    uses_patella = False

    def __init__(self, name: str = "rig_load"):
        self.name = name

    def add(self, kin, inputs, workspace, acc, derivatives):
        load = inputs.get("load")
        if load is None:
            return None
        tib = kin.tibia
        R, t, J = tib.rotation, tib.translation, tib.jacobian
        nq = J.shape[1]
        phi = kin.q[FLEXION]
        e = np.array([np.cos(phi), -np.sin(phi), 0.0])
        de = np.zeros((3, nq))
        de[:, FLEXION] = (-np.sin(phi), -np.cos(phi), 0.0)
        y = R[:, 1]
        dy = cross(J[3:].T, y).T  # (3, nq)
        f = (load.anterior_force_N * e + load.compression_N * y)[None]
        moment = load.varus_moment_Nm * e + load.internal_moment_Nm * y
        if derivatives:
            df = (load.anterior_force_N * de + load.compression_N * dy)[None]
            dmoment = load.varus_moment_Nm * de + load.internal_moment_Nm * dy
            tau = wrench_into_kernel(J, tib.jacobian_derivative, t[None], f, df, point_jacobians_kernel(t[None], J),
                                     moment, dmoment, True, acc.tau, acc.dtau_dq)
        else:
            tau = wrench_into_kernel(J, _NO_DJ, t[None], f, _NO_D3, _NO_D3, moment, _ZERO3N, False, acc.tau,
                                     acc.dtau_dq)
        return PointForceEvaluation(t.copy(), f[0], tau)

    kernel = ("knee3d.elements", "rig_load_kernel")

    def kernel_parameters(self, workspace):
        return BodyPointParameters(BODIES.index("tibia"), np.zeros(3), np.zeros(6 + 12))

    def evaluation_from(self, p, kin, inputs, multipliers, acc, m, derivatives):
        if inputs.get("load") is None:
            return None
        return PointForceEvaluation(p.out[:3].copy(), p.out[3:6].copy(), p.out[6:].copy())

    def kernel_inputs(self, inputs):
        load = inputs.get("load")
        if load is None:
            return np.zeros(5)
        return np.array([1.0, load.anterior_force_N, load.compression_N, load.varus_moment_Nm,
                         load.internal_moment_Nm])


# ----------------------------------------------------------------------------------------------
# constraint elements

@_jit
def _two_point_unit_kernel(Jt, dJt, Jp, dJp, xt, xa, derivatives):
    """The patellar ligament's unit tension: u = (xt - xa)/L; forces -u on the tibia at xt and +u on
    the patella at xa. Returns L, dL/dq, G (nq) and dG/dq (nq, nq)."""
    nq = Jt.shape[1]
    d0, d1, d2 = xt[0, 0] - xa[0, 0], xt[0, 1] - xa[0, 1], xt[0, 2] - xa[0, 2]
    L = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    u = np.array([d0 / L, d1 / L, d2 / L])
    dxt = point_jacobians_kernel(xt, Jt)
    dxa = point_jacobians_kernel(xa, Jp)
    grad = np.empty(nq)
    du = np.empty((3, nq))
    for k in range(nq):
        dd0, dd1, dd2 = dxt[0, 0, k] - dxa[0, 0, k], dxt[0, 1, k] - dxa[0, 1, k], dxt[0, 2, k] - dxa[0, 2, k]
        grad[k] = u[0] * dd0 + u[1] * dd1 + u[2] * dd2
        for a in range(3):
            du[a, k] = ((dd0 if a == 0 else dd1 if a == 1 else dd2) - u[a] * grad[k]) / L
    ft = np.empty((1, 3))
    fp = np.empty((1, 3))
    dft = np.empty((1, 3, nq))
    dfp = np.empty((1, 3, nq))
    for a in range(3):
        ft[0, a] = -u[a]
        fp[0, a] = u[a]
        for k in range(nq):
            dft[0, a, k] = -du[a, k]
            dfp[0, a, k] = du[a, k]
    zero3 = np.zeros(3)
    zero3n = np.zeros((3, nq))
    gt, dgt = wrench_kernel(Jt, dJt, xt, ft, dft, dxt, zero3, zero3n, derivatives)
    gp, dgp = wrench_kernel(Jp, dJp, xa, fp, dfp, dxa, zero3, zero3n, derivatives)
    return L, grad, gt + gp, dgt + dgp


@_jit
def _patellar_ligament_into(Rt, tt, Jt, dJt, Rp, tp, Jp, dJp, tuberosity, apex, derivatives, T, length, m, e, tau, dtau,
                            G_out, h, dh):
    """Writes G (column m), h (row e), dh/dq and adds T G, T dG/dq (in place); returns L and the two
    attachments (world)."""
    xt = np.empty((1, 3))
    xa = np.empty((1, 3))
    for a in range(3):
        xt[0, a] = (Rt[a, 0] * tuberosity[0] + Rt[a, 1] * tuberosity[1] + Rt[a, 2] * tuberosity[2]) + tt[a]
        xa[0, a] = (Rp[a, 0] * apex[0] + Rp[a, 1] * apex[1] + Rp[a, 2] * apex[2]) + tp[a]
    L, grad, G, dG = _two_point_unit_kernel(Jt, dJt, Jp, dJp, xt, xa, derivatives)
    nq = G.shape[0]
    for k in range(nq):
        G_out[k, m] = G[k]
        tau[k] += T * G[k]
    h[e] = KAPPA_LENGTH * (L - length)
    if derivatives:
        for k in range(nq):
            dh[e, k] = KAPPA_LENGTH * grad[k]
            for j in range(nq):
                dtau[k, j] += T * dG[k, j]
    return L, xt, xa


class PatellarLigament(ConstraintElement):
    """Inextensible patellar ligament from the tibial tuberosity to the patellar apex, of length
    ``length_m``: multiplier T (N, tension), equation kappa (|x_tuberosity - x_apex| - L) = 0
    (kappa = KAPPA_LENGTH, so the residual is in N; holds when the length is within GAP_TOL_M)."""

    multipliers = ("patellar_ligament_N",)
    equations = (Equation("patellar_ligament_length", "N", KAPPA_LENGTH * GAP_TOL_M),)

    def __init__(self, name: str, tuberosity_m, apex_m, length_m: float):
        self.name = name
        self.tuberosity = np.asarray(tuberosity_m, float)
        self.apex = np.asarray(apex_m, float)
        self.length_m = float(length_m)

    def add_constraint(self, kin, multipliers, inputs, workspace, acc, m, e, derivatives):
        tib, pat = kin.tibia, kin.patella
        dJt = tib.jacobian_derivative if derivatives else _NO_DJ
        dJp = pat.jacobian_derivative if derivatives else _NO_DJ
        T = float(multipliers[0])
        L, xt, xa = _patellar_ligament_into(tib.rotation, tib.translation, tib.jacobian, dJt, pat.rotation,
                                            pat.translation, pat.jacobian, dJp, self.tuberosity, self.apex, derivatives,
                                            T, self.length_m, m, e, acc.tau, acc.dtau_dq, acc.unit_force,
                                            acc.constraint, acc.dconstraint_dq)
        return PatellarLigamentEvaluation(T, float(L), xt[0], xa[0])

    kernel = ("knee3d.elements", "patellar_ligament_kernel")

    def kernel_parameters(self, workspace):
        return LigamentLineParameters(BODIES.index("tibia"), BODIES.index("patella"), self.tuberosity, self.apex,
                                      self.length_m, np.zeros(7))

    def evaluation_from(self, p, kin, inputs, multipliers, acc, m, derivatives):
        return PatellarLigamentEvaluation(float(multipliers[m]), float(p.out[0]), p.out[1:4].copy(),
                                          p.out[4:7].copy())

    def columns(self, ev) -> dict:
        return {"patellar_ligament_N": ev.tension_N}


@dataclass
class PatellarLigamentEvaluation:
    tension_N: float
    length_m: float
    tuberosity: np.ndarray
    apex: np.ndarray


_NO_D2G = np.zeros((2, 12, 12))


@_jit
def _facets_into(gap, dgap, d2gap, lam, derivatives, m, e, tau, dtau, G, h, dh, dh_dlam):
    """The facets' G = dg/dq (columns m, m+1), their Fischer-Burmeister rows (e, e+1) and the forces
    lambda dg/dq with derivative lambda d2g/dq2, in place."""
    nq = dgap.shape[1]
    for c in range(2):
        a = KAPPA_GAP * gap[c]
        root = np.sqrt(a * a + lam[c] * lam[c] + 2 * FB_SMOOTHING_N ** 2)
        h[e + c] = a + lam[c] - root
        for k in range(nq):
            G[k, m + c] = dgap[c, k]
            tau[k] += lam[c] * dgap[c, k]
        if derivatives:
            dphi_da = 1 - a / root
            for k in range(nq):
                dh[e + c, k] = dphi_da * KAPPA_GAP * dgap[c, k]
                for j in range(nq):
                    dtau[k, j] += lam[c] * d2gap[c, k, j]
            dh_dlam[e + c, m + c] = 1 - lam[c] / root


class PatellofemoralFacets(ConstraintElement):
    """The two rigid patellar facets on the femoral groove (``knee3d.patellofemoral``): multipliers
    lambda_i >= 0 (N, along the facet normals), equations the smoothed Fischer-Burmeister function
    phi(kappa g, lambda) = kappa g + lambda - sqrt((kappa g)^2 + lambda^2 + 2 mu^2) = 0 (Kim 1998
    eq. 3: g >= 0, lambda >= 0, g lambda = 0), kappa = KAPPA_GAP, mu = FB_SMOOTHING_N. The
    generalized force of a unit facet force is dg/dq (envelope theorem) and its derivative d2g/dq2."""

    multipliers = ("pf_medial_N", "pf_lateral_N")
    equations = (Equation("pf_medial_complementarity", "N", KAPPA_GAP * GAP_TOL_M),
                 Equation("pf_lateral_complementarity", "N", KAPPA_GAP * GAP_TOL_M))

    def __init__(self, name: str, contact: PatellofemoralContact):
        self.name = name
        self.contact = contact

    def workspace(self):
        return self.contact.workspace()

    def add_constraint(self, kin, multipliers, inputs, workspace, acc, m, e, derivatives):
        pf = self.contact.evaluate(kin, derivatives, workspace=workspace)
        if pf.dgap_dq is None:  # first derivative by the envelope theorem: -J^T [n; x x n]
            Jp = kin.patella.jacobian
            dgap = -(pf.normals @ Jp[:3] + np.cross(pf.groove_points, pf.normals) @ Jp[3:])
        else:
            dgap = pf.dgap_dq
        lam = np.array(multipliers, float)
        _facets_into(pf.gap, dgap, pf.d2gap_dq2 if derivatives else _NO_D2G, lam, derivatives, m, e, acc.tau,
                     acc.dtau_dq, acc.unit_force, acc.constraint, acc.dconstraint_dq, acc.dconstraint_dmultiplier)
        return FacetEvaluation(pf, lam)

    kernel = ("knee3d.elements", "facets_kernel")

    def kernel_parameters(self, workspace):
        return self.contact.kernel_parameters(workspace, BODIES.index("patella"))

    def evaluation_from(self, p, kin, inputs, multipliers, acc, m, derivatives):
        return FacetEvaluation(self.contact.state_from(p, derivatives), np.array(multipliers[m:m + 2], float))

    def columns(self, ev) -> dict:
        names = self.contact.names
        row = {f"pf_{c}_N": ev.forces[i] for i, c in enumerate(names)}
        # the resultant on the patella: the magnitude of the vector sum of the two facet forces (each
        # along its facet normal), not the sum of their magnitudes
        row["pf_total_N"] = float(np.linalg.norm(ev.forces @ ev.contact.normals))
        for i, c in enumerate(names):
            for axis, v in zip("xyz", ev.contact.groove_points[i]):
                row[f"pf_{c}_point_{axis}_mm"] = 1e3 * v
        return row


@dataclass
class FacetEvaluation:
    contact: object  # PatellofemoralContactState
    forces: np.ndarray  # (2,) N


@_jit
def _pad_unit_kernel(Rt, tt, Jt, dJt, pad_body, derivatives):
    """The pad's unit force on the tibia: at x = R p + t along e = w/|w|, w = (y_1, -y_0, 0) with y the
    tibial long axis (perpendicular to the shank in the sagittal plane). Returns x, e, G, dG/dq."""
    nq = Jt.shape[1]
    x = np.empty((1, 3))
    for a in range(3):
        x[0, a] = (pad_body[0] * Rt[a, 0] + pad_body[1] * Rt[a, 1] + pad_body[2] * Rt[a, 2]) + tt[a]
    y0, y1, y2 = Rt[0, 1], Rt[1, 1], Rt[2, 1]
    nw = np.sqrt(y1 * y1 + y0 * y0)
    e = np.empty((1, 3))
    e[0, 0], e[0, 1], e[0, 2] = y1 / nw, -y0 / nw, 0.0
    de = np.zeros((1, 3, nq))
    for k in range(nq):
        w0, w1, w2 = Jt[3, k], Jt[4, k], Jt[5, k]
        dy0, dy1 = w1 * y2 - w2 * y1, w2 * y0 - w0 * y2
        dw = (dy1, -dy0, 0.0)
        for a in range(3):
            s = 0.0
            for b in range(3):
                s += ((1.0 if a == b else 0.0) - e[0, a] * e[0, b]) * dw[b]
            de[0, a, k] = s / nw
    dx = point_jacobians_kernel(x, Jt)
    G, dG = wrench_kernel(Jt, dJt, x, e, de, dx, np.zeros(3), np.zeros((3, nq)), derivatives)
    return x[0], e[0], G, dG


@_jit
def _pad_into(Rt, tt, Jt, dJt, pad_body, derivatives, P, m, tau, dtau, G_out):
    x, e, G, dG = _pad_unit_kernel(Rt, tt, Jt, dJt, pad_body, derivatives)
    nq = G.shape[0]
    for k in range(nq):
        G_out[k, m] = G[k]
        tau[k] += P * G[k]
        if derivatives:
            for j in range(nq):
                dtau[k, j] += P * dG[k, j]
    return x, e, G


class PadReaction(ConstraintElement):
    """The dynamometer pad at ``pad_point_m`` (tibial frame): multiplier P (N; > 0 pushes the shank
    anteriorly, resisting flexion), along e perpendicular to the shank in the sagittal plane. It has
    no equation of its own: it balances the flexion coordinate, which the problem prescribes."""

    multipliers = ("pad_force_N",)
    equations = ()
    uses_patella = False

    def __init__(self, name: str, pad_point_m):
        self.name = name
        self.pad_point_m = np.asarray(pad_point_m, float)

    def add_constraint(self, kin, multipliers, inputs, workspace, acc, m, e, derivatives):
        tib = kin.tibia
        P = float(multipliers[0])
        x, d, G = _pad_into(tib.rotation, tib.translation, tib.jacobian,
                            tib.jacobian_derivative if derivatives else _NO_DJ, self.pad_point_m, derivatives, P, m,
                            acc.tau, acc.dtau_dq, acc.unit_force)
        return PadEvaluation(P, x, d, G)

    kernel = ("knee3d.elements", "pad_kernel")

    def kernel_parameters(self, workspace):
        return BodyPointParameters(BODIES.index("tibia"), self.pad_point_m, np.zeros(6))

    def evaluation_from(self, p, kin, inputs, multipliers, acc, m, derivatives):
        return PadEvaluation(float(multipliers[m]), p.out[:3].copy(), p.out[3:6].copy(), acc.unit_force[:, m].copy())


@dataclass
class PadEvaluation:
    force_N: float
    point: np.ndarray
    direction: np.ndarray
    unit_generalized_force: np.ndarray



# ----------------------------------------------------------------------------------------------
# the elements' compiled kernels: one signature for every element,
#     kernel(parameters, inputs, q, bodies, multipliers, acc, m, e, derivatives) -> status,
# adding into the accumulator's arrays (``acc``: a :class:`~knee3d.model.AccumulatorArrays`) what the
# element's ``add``/``add_constraint`` adds; ``parameters`` from its ``kernel_parameters(workspace)``,
# ``inputs`` from its ``kernel_inputs(inputs)`` (float array). Status 0: added; otherwise nothing
# is committed and the model evaluates by the elements' methods (which restart, or raise the error).

class MuscleParameters(NamedTuple):
    paths: PathBuffers
    hill: HillParameters


class BodyPointParameters(NamedTuple):
    """A body's row in the BodyStack, a point on it (body frame, m) and the kernel's outputs (``out``:
    the element's point, force and own generalized force, as its evaluation reports them)."""

    body: int
    point: np.ndarray
    out: np.ndarray


class LigamentLineParameters(NamedTuple):
    tibia: int
    patella: int
    tuberosity: np.ndarray
    apex: np.ndarray
    length: float
    out: np.ndarray  # (7,): the length (m) and the two attachments (world) at the last evaluation


@_jit
def path_bundles_kernel(p, x, q, bodies, lam, acc, m, e, derivatives):
    return bundles_into(p, bodies, acc.tau, acc.dtau_dq, derivatives)


@_jit
def muscles_kernel(p, x, q, bodies, lam, acc, m, e, derivatives):
    if paths_into(p.paths, bodies, derivatives):
        return 1
    if not hill_into(p.hill, p.paths.L, x):
        return 2
    path_accumulate_kernel(p.hill.tendon_force, p.hill.dforce_dlength, p.paths.dL, p.paths.d2L, acc.tau, acc.dtau_dq,
                           derivatives)
    return 0


@_jit
def tibiofemoral_contact_kernel(p, x, q, bodies, lam, acc, m, e, derivatives):
    return tf_into(p, bodies, acc.tau, acc.dtau_dq, derivatives)


@_jit
def gravity_kernel(p, x, q, bodies, lam, acc, m, e, derivatives):
    if x[0] == 0.0:
        return 0
    b = p.body
    xw, f, g = _gravity_into_kernel(bodies.rotation[b], bodies.translation[b], bodies.jacobian[b],
                                    bodies.jacobian_derivative[b], p.point, x[1:4], derivatives, acc.tau, acc.dtau_dq)
    _point_force_out(p.out, xw[0], f[0], g)
    return 0


@_jit
def _point_force_out(out, x, f, g):
    for a in range(3):
        out[a] = x[a]
        out[3 + a] = f[a]
    for k in range(g.shape[0]):
        out[6 + k] = g[k]


@_jit
def rig_load_kernel(p, x, q, bodies, lam, acc, m, e, derivatives):
    """:meth:`TibialRigLoad.add` (x = [on, anterior N, compression N, varus N m, internal N m])."""
    if x[0] == 0.0:
        return 0
    b = p.body
    R, t, J, dJ = bodies.rotation[b], bodies.translation[b], bodies.jacobian[b], bodies.jacobian_derivative[b]
    nq = J.shape[1]
    phi = q[FLEXION]
    ant, comp, varus, internal = x[1], x[2], x[3], x[4]
    ee = np.array([np.cos(phi), -np.sin(phi), 0.0])
    de = np.zeros((3, nq))
    de[0, FLEXION] = -np.sin(phi)
    de[1, FLEXION] = -np.cos(phi)
    y = np.array([R[0, 1], R[1, 1], R[2, 1]])
    dy = np.empty((3, nq))
    for k in range(nq):
        w0, w1, w2 = J[3, k], J[4, k], J[5, k]
        dy[0, k] = w1 * y[2] - w2 * y[1]
        dy[1, k] = w2 * y[0] - w0 * y[2]
        dy[2, k] = w0 * y[1] - w1 * y[0]
    f = np.empty((1, 3))
    moment = np.empty(3)
    df = np.empty((1, 3, nq))
    dmoment = np.empty((3, nq))
    for a in range(3):
        f[0, a] = ant * ee[a] + comp * y[a]
        moment[a] = varus * ee[a] + internal * y[a]
        for k in range(nq):
            df[0, a, k] = ant * de[a, k] + comp * dy[a, k]
            dmoment[a, k] = varus * de[a, k] + internal * dy[a, k]
    x0 = np.empty((1, 3))
    for a in range(3):
        x0[0, a] = t[a]
    g = wrench_into_kernel(J, dJ, x0, f, df, point_jacobians_kernel(x0, J), moment, dmoment, derivatives, acc.tau,
                           acc.dtau_dq)
    _point_force_out(p.out, x0[0], f[0], g)
    return 0


@_jit
def patellar_ligament_kernel(p, x, q, bodies, lam, acc, m, e, derivatives):
    bt, bp = p.tibia, p.patella
    L, xt, xa = _patellar_ligament_into(bodies.rotation[bt], bodies.translation[bt], bodies.jacobian[bt],
                                        bodies.jacobian_derivative[bt], bodies.rotation[bp], bodies.translation[bp],
                                        bodies.jacobian[bp], bodies.jacobian_derivative[bp], p.tuberosity, p.apex,
                                        derivatives, lam[m], p.length, m, e, acc.tau, acc.dtau_dq, acc.unit_force,
                                        acc.constraint, acc.dconstraint_dq)
    p.out[0] = L
    for a in range(3):
        p.out[1 + a] = xt[0, a]
        p.out[4 + a] = xa[0, a]
    return 0


@_jit
def facets_kernel(p, x, q, bodies, lam, acc, m, e, derivatives):
    status = pf_gaps_into(p, bodies, derivatives)
    if status:
        return status
    _facets_into(p.gap, p.dgap, p.d2gap, lam[m:m + 2], derivatives, m, e, acc.tau, acc.dtau_dq, acc.unit_force,
                 acc.constraint, acc.dconstraint_dq, acc.dconstraint_dmultiplier)
    return 0


@_jit
def pad_kernel(p, x, q, bodies, lam, acc, m, e, derivatives):
    b = p.body
    xp, d, G = _pad_into(bodies.rotation[b], bodies.translation[b], bodies.jacobian[b], bodies.jacobian_derivative[b],
                         p.point, derivatives, lam[m], m, acc.tau, acc.dtau_dq, acc.unit_force)
    for a in range(3):
        p.out[a] = xp[a]
        p.out[3 + a] = d[a]
    return 0
