"""The knee's kinematic tree in Pinocchio (the only module that imports ``pinocchio``).

The femur is the universe (frame F = Lenhart 2015 ``femur_distal_r``; x anterior, y proximal,
z lateral for the right knee). Two bodies hang from it by composite 6-DOF joints:

* the **tibia** (shank + foot, ankle neutral; frame T = ``tibia_proximal_r``) with the clinical
  coordinates of Grood & Suntay (1983): translations of the tibial origin along F's axes, then
  flexion about -z_F (phi >= 0 flexed), ab/adduction about the floating axis (positive =
  adduction / varus), internal/external rotation about the tibial long axis y_T (positive =
  internal rotation of the right tibia);
* the massless **patella** (frame P = ``patella_r``) with the same joint structure.

q has 12 entries: ``q[0:6]`` the tibia, ``q[6:12]`` the patella, each ordered
(x_m, y_m, z_m, flexion_rad, adduction_rad, internal_rotation_rad).

Generalized forces of point forces are J^T f with J the point (frame) Jacobian. For speed, the
equilibrium code assembles them from the world-frame joint Jacobian J (6 x nv, Pinocchio's
``WORLD`` convention: linear part = velocity of the body point at F's origin) through the body
wrench about the origin, tau = J^T [sum f; sum x x f]. Its exact derivative uses
dJ_k/dq_j = J_j x J_k (spatial motion cross product, j < k in the same chain; 0 otherwise),
which holds for any serial chain of 1-DOF joints expressed in the world frame.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np
import pinocchio as pin

# compiled kernels: cached on disk (a fresh checkout compiles them once); IEEE division semantics
_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

TIBIA = slice(0, 6)
PATELLA = slice(6, 12)
NQ = 12
COORDINATE_NAMES = (
    "tibia_anterior", "tibia_proximal", "tibia_lateral",
    "tibia_flexion", "tibia_adduction", "tibia_internal_rotation",
    "patella_anterior", "patella_proximal", "patella_lateral",
    "patella_flexion", "patella_rotation", "patella_tilt",  # about -z, x_P (anterior), y_P (long axis)
)
FLEXION = 3  # index of the tibial flexion coordinate

BODIES = ("femur", "tibia", "patella")
# the q columns [lo, hi) that move each body (the femur is fixed: none), as in KneeKinematics.body_columns
BODY_COLUMNS = {"femur": (0, 0), "tibia": (TIBIA.start, TIBIA.stop), "patella": (PATELLA.start, PATELLA.stop)}
_BODY_COLUMN_TABLE = np.array([BODY_COLUMNS[name] for name in BODIES], np.int64)


def _clinical_joint() -> pin.JointModelComposite:
    joint = pin.JointModelComposite()
    joint.addJoint(pin.JointModelPX())
    joint.addJoint(pin.JointModelPY())
    joint.addJoint(pin.JointModelPZ())
    # flexion phi >= 0 is a rotation of -phi about +z (docs/model.md, section 1)
    joint.addJoint(pin.JointModelRevoluteUnaligned(np.array([0.0, 0.0, -1.0])))
    joint.addJoint(pin.JointModelRX())
    joint.addJoint(pin.JointModelRY())
    return joint


@dataclass
class BodyState:
    """Pose and world-frame Jacobians of one moving body at a configuration."""

    rotation: np.ndarray  # (3, 3) body -> F
    translation: np.ndarray  # (3,) body origin in F
    jacobian: np.ndarray  # (6, NQ) WORLD convention [v_O; omega]
    jacobian_derivative: np.ndarray | None  # (6, NQ, NQ): [:, k, j] = dJ_k / dq_j

    def points_to_world(self, points_body: np.ndarray) -> np.ndarray:
        """x = R p + t for an (m, 3) array of body-fixed points."""
        return points_body @ self.rotation.T + self.translation


@dataclass
class KinematicState:
    q: np.ndarray
    tibia: BodyState
    patella: BodyState

    def body(self, name: str) -> BodyState | None:
        if name == "femur":
            return None
        return getattr(self, name)

    def stacked(self) -> "BodyStack":
        """Every body as stacked arrays (:func:`body_stack`), built on the first call and kept: the
        compiled kernels of every element evaluated at this state share one copy (a state is not
        modified after it is computed)."""
        stack = self.__dict__.get("_stack")
        if stack is None:
            stack = self.__dict__["_stack"] = body_stack(self)
        return stack


class BodyStack(NamedTuple):
    """The bodies of a :class:`KinematicState` as stacked arrays, row b = body ``BODIES[b]`` (0: the
    fixed femur, as identity rotation and zero translation and Jacobians; 1: tibia; 2: patella),
    for compiled kernels that index a body by number instead of taking each body's arrays."""

    rotation: np.ndarray  # (nb, 3, 3) body -> F
    translation: np.ndarray  # (nb, 3)
    jacobian: np.ndarray  # (nb, 6, nq) WORLD convention [v_O; omega]
    jacobian_derivative: np.ndarray  # (nb, 6, nq, nq), [b, :, k, j] = dJ_k/dq_j; zero rows where none
    columns: np.ndarray  # (nb, 2) int64: the q columns [lo, hi) that move the body (lo = hi: fixed)
    has_derivative: tuple  # (nb,) bool: jacobian_derivative computed (fixed bodies: True, it is 0)


def body_columns_table() -> np.ndarray:
    """(nb, 2) int64: the q columns [lo, hi) that move each body of BODIES (a copy)."""
    return _BODY_COLUMN_TABLE.copy()


def body_stack(state: KinematicState) -> BodyStack:
    """:class:`BodyStack` of ``state`` (new arrays: :meth:`KinematicState.stacked` keeps one per state)."""
    tib, pat = state.tibia, state.patella
    nq = tib.jacobian.shape[1]
    dJt, dJp = tib.jacobian_derivative, pat.jacobian_derivative
    R, t = np.empty((3, 3, 3)), np.empty((3, 3))
    J, dJ = np.empty((3, 6, nq)), np.empty((3, 6, nq, nq))
    _stack_into(R, t, J, dJ, tib.rotation, tib.translation, tib.jacobian, _NO_DJ if dJt is None else dJt,
                dJt is not None, pat.rotation, pat.translation, pat.jacobian, _NO_DJ if dJp is None else dJp,
                dJp is not None)
    return BodyStack(R, t, J, dJ, _BODY_COLUMN_TABLE, (True, dJt is not None, dJp is not None))


@_jit
def _stack_into(R, t, J, dJ, Rt, tt, Jt, dJt, has_t, Rp, tp, Jp, dJp, has_p):
    """Rows 0 (the fixed femur: identity, zeros), 1 (tibia) and 2 (patella) of a BodyStack; a body
    without a Jacobian derivative (``has_*`` False) gets a zero row."""
    for a in range(3):
        t[0, a] = 0.0
        for c in range(3):
            R[0, a, c] = 1.0 if a == c else 0.0
    J[0] = 0.0
    dJ[0] = 0.0
    R[1] = Rt
    t[1] = tt
    J[1] = Jt
    R[2] = Rp
    t[2] = tp
    J[2] = Jp
    if has_t:
        dJ[1] = dJt
    else:
        dJ[1] = 0.0
    if has_p:
        dJ[2] = dJp
    else:
        dJ[2] = 0.0


class KneeKinematics:
    """Pinocchio model of femur (fixed), tibia and patella, built once; constant after construction.

    Parameters: shank+foot mass (kg), centre of mass in T (m) and rotational inertia about it in T
    (kg m^2, a 3 x 3 matrix or (Ixx, Iyy, Izz, Ixy, Ixz, Iyz); by default a sphere of radius 0.1 m
    of that mass, used only where no inertia is given), and named attachment points
    ``{name: (body, point_in_body_m)}`` that become Pinocchio operational frames. Bodies and
    coordinates are found by name: ``body_columns("tibia")``, ``coordinate_names``.
    """

    coordinate_names = COORDINATE_NAMES
    body_names = BODIES
    # every moving body on a _clinical_joint from the femur: clinical_bodies_into computes the same
    # poses and Jacobians in compiled code (a tree of other joints must not claim this)
    clinical_tree = True

    def __init__(self, shank_mass_kg: float, shank_com_m, frames: dict | None = None, shank_inertia_kg_m2=None):
        model = pin.Model()
        model.name = "knee3d"
        self.tibia_joint = model.addJoint(0, _clinical_joint(), pin.SE3.Identity(), "tibia")
        com = np.asarray(shank_com_m, dtype=float)
        inertia = pin.Inertia(float(shank_mass_kg), com, _inertia_matrix(shank_mass_kg, shank_inertia_kg_m2))
        model.appendBodyToJoint(self.tibia_joint, inertia, pin.SE3.Identity())
        self.patella_joint = model.addJoint(0, _clinical_joint(), pin.SE3.Identity(), "patella")
        model.appendBodyToJoint(self.patella_joint, pin.Inertia.Zero(), pin.SE3.Identity())
        model.gravity = pin.Motion.Zero()
        self.frame_ids: dict[str, int] = {}
        for name, (body, point) in (frames or {}).items():
            parent = {"femur": 0, "tibia": self.tibia_joint, "patella": self.patella_joint}[body]
            frame = pin.Frame(name, parent, 0, pin.SE3(np.eye(3), np.asarray(point, float)),
                              pin.FrameType.OP_FRAME)
            self.frame_ids[name] = model.addFrame(frame)
        self.model = model
        self.shank_mass_kg = float(shank_mass_kg)
        self.shank_com_m = com
        self._joints = {"tibia": self.tibia_joint, "patella": self.patella_joint}
        self._scratch = threading.local()

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_scratch", None)  # (per-thread scratch: never copied)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._scratch = threading.local()

    def create_pin_data(self):
        """Pinocchio's data for this model (one per thread: see :class:`knee3d.model.KneeData`)."""
        return self.model.createData()

    def _pin_data(self, data):
        """``data`` or, without one, this thread's scratch data (it holds no state between calls:
        every call overwrites it)."""
        if data is not None:
            return data
        d = getattr(self._scratch, "data", None)
        if d is None:
            d = self._scratch.data = self.model.createData()
        return d

    @property
    def data(self):
        """This thread's scratch Pinocchio data (for callers that use pin directly)."""
        return self._pin_data(None)

    def body_columns(self, body: str) -> slice:
        """The columns of q (and of the Jacobians) that move ``body`` (empty for the femur)."""
        if body == "femur":
            return slice(0, 0)
        jid = self._joints[body]
        lo = self.model.idx_qs[jid]
        return slice(lo, lo + self.model.nqs[jid])

    @staticmethod
    def neutral() -> np.ndarray:
        return np.zeros(NQ)

    def compute(self, q, derivatives: bool = True, patella: bool = True, data=None) -> KinematicState:
        """Forward kinematics and world Jacobians (and their exact q-derivatives); with
        ``patella=False`` the patella's Jacobian derivative is skipped (passive knee). ``data``:
        Pinocchio's data to write (default: this thread's scratch)."""
        q = np.asarray(q, dtype=float)
        model, data = self.model, self._pin_data(data)
        pin.computeJointJacobians(model, data, q)  # also runs forward kinematics
        states = []
        for jid, cols in ((self.tibia_joint, TIBIA), (self.patella_joint, PATELLA)):
            J = pin.getJointJacobian(model, data, jid, pin.ReferenceFrame.WORLD)
            dJ = _jacobian_derivative(J, cols) if derivatives and (patella or jid == self.tibia_joint) else None
            M = data.oMi[jid]
            states.append(BodyState(M.rotation.copy(), M.translation.copy(), J, dJ))
        return KinematicState(q.copy(), *states)

    def frame_position(self, q, name: str, data=None) -> np.ndarray:
        data = self._pin_data(data)
        pin.forwardKinematics(self.model, data, np.asarray(q, float))
        return pin.updateFramePlacement(self.model, data, self.frame_ids[name]).translation.copy()

    def frame_jacobian(self, q, name: str, data=None) -> np.ndarray:
        """3 x NQ translational Jacobian of a named attachment frame (LOCAL_WORLD_ALIGNED)."""
        J = pin.computeFrameJacobian(self.model, self._pin_data(data), np.asarray(q, float), self.frame_ids[name],
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return J[:3].copy()

    def body_mass(self, body: str) -> tuple[float, np.ndarray]:
        """Mass (kg) and centre of mass in the body frame (m) of ``body``, from the Pinocchio model."""
        inertia = self.model.inertias[self._joints[body]]
        return float(inertia.mass), np.array(inertia.lever)

    def gravity_generalized_force(self, q, gravity_m_s2, data=None) -> np.ndarray:
        """Generalized force of gravity on every body via Pinocchio (tau = -g(q)), with the
        model's gravity set to ``gravity_m_s2`` on a copy of the model (the model is constant)."""
        model = self.model.copy()
        model.gravity = pin.Motion(np.asarray(gravity_m_s2, float), np.zeros(3))
        return -pin.computeGeneralizedGravity(model, model.createData(), np.asarray(q, float)).copy()


def _inertia_matrix(mass_kg, inertia) -> np.ndarray:
    """3 x 3 rotational inertia about the centre of mass from a matrix or (Ixx, Iyy, Izz, Ixy, Ixz, Iyz);
    without one, a uniform sphere of radius 0.1 m (2/5 m r^2)."""
    if inertia is None:
        return np.eye(3) * 0.4 * max(float(mass_kg), 1e-6) * 0.1**2
    a = np.asarray(inertia, float)
    if a.shape == (6,):
        xx, yy, zz, xy, xz, yz = a
        a = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    return a


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product along the last axis (broadcasting); much faster than np.cross for small arrays."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


@_jit
def _jacobian_derivative_kernel(J, c0):
    n = J.shape[1]
    dJ = np.zeros((6, n, n))
    for k in range(c0, c0 + 6):
        for j in range(c0, k):  # dJ_k/dq_j = J_j x J_k for j < k within one chain
            vj0, vj1, vj2, wj0, wj1, wj2 = J[0, j], J[1, j], J[2, j], J[3, j], J[4, j], J[5, j]
            vk0, vk1, vk2, wk0, wk1, wk2 = J[0, k], J[1, k], J[2, k], J[3, k], J[4, k], J[5, k]
            dJ[0, k, j] = (wj1 * vk2 - wj2 * vk1) + (vj1 * wk2 - vj2 * wk1)
            dJ[1, k, j] = (wj2 * vk0 - wj0 * vk2) + (vj2 * wk0 - vj0 * wk2)
            dJ[2, k, j] = (wj0 * vk1 - wj1 * vk0) + (vj0 * wk1 - vj1 * wk0)
            dJ[3, k, j] = wj1 * wk2 - wj2 * wk1
            dJ[4, k, j] = wj2 * wk0 - wj0 * wk2
            dJ[5, k, j] = wj0 * wk1 - wj1 * wk0
    return dJ


def _jacobian_derivative(J: np.ndarray, cols: slice) -> np.ndarray:
    """dJ[:, k, j] = dJ_k/dq_j = J_j x J_k (spatial motion cross) for j < k within one chain."""
    return _jacobian_derivative_kernel(J, cols.start)


@_jit
def point_jacobians_kernel(x, J):
    """Compiled :func:`point_jacobians` (callable from other numba kernels): x (m, 3) -> (m, 3, n)."""
    m, n = x.shape[0], J.shape[1]
    out = np.empty((m, 3, n))
    for i in range(m):
        x0, x1, x2 = x[i, 0], x[i, 1], x[i, 2]
        for k in range(n):
            w0, w1, w2 = J[3, k], J[4, k], J[5, k]
            out[i, 0, k] = J[0, k] + (w1 * x2 - w2 * x1)
            out[i, 1, k] = J[1, k] + (w2 * x0 - w0 * x2)
            out[i, 2, k] = J[2, k] + (w0 * x1 - w1 * x0)
    return out


def point_jacobians(points_world: np.ndarray, J: np.ndarray) -> np.ndarray:
    """dx/dq of body-fixed points, (m, 3, n): v_k + omega_k x x."""
    return point_jacobians_kernel(np.asarray(points_world, float).reshape(-1, 3), J)


@_jit
def wrench_kernel(J, dJ, x, f, df, dx, moment, dmoment, derivatives):
    """Compiled :func:`wrench_generalized_force` (callable from other numba kernels): tau = J^T W,
    W = [sum f; sum x x f + moment], and with ``derivatives`` dtau = J^T dW + dJ^T W, dW from df
    (m, 3, n), dx (m, 3, n) and dmoment (3, n); otherwise df, dx, dmoment, dJ are not read."""
    m, n = x.shape[0], J.shape[1]
    W = np.zeros(6)
    for i in range(m):
        for a in range(3):
            W[a] += f[i, a]
    for i in range(m):
        W[3] += x[i, 1] * f[i, 2] - x[i, 2] * f[i, 1]
        W[4] += x[i, 2] * f[i, 0] - x[i, 0] * f[i, 2]
        W[5] += x[i, 0] * f[i, 1] - x[i, 1] * f[i, 0]
    for a in range(3):
        W[3 + a] += moment[a]
    tau = np.zeros(n)
    for k in range(n):
        s = 0.0
        for a in range(6):
            s += J[a, k] * W[a]
        tau[k] = s
    dtau = np.zeros((n, n))
    if not derivatives:
        return tau, dtau
    dW = np.zeros((6, n))
    for i in range(m):
        for j in range(n):
            for a in range(3):
                dW[a, j] += df[i, a, j]
    for i in range(m):
        f0, f1, f2 = f[i, 0], f[i, 1], f[i, 2]
        x0, x1, x2 = x[i, 0], x[i, 1], x[i, 2]
        for j in range(n):
            a0, a1, a2 = dx[i, 0, j], dx[i, 1, j], dx[i, 2, j]
            b0, b1, b2 = df[i, 0, j], df[i, 1, j], df[i, 2, j]
            dW[3, j] += (a1 * f2 - a2 * f1) + (x1 * b2 - x2 * b1)
            dW[4, j] += (a2 * f0 - a0 * f2) + (x2 * b0 - x0 * b2)
            dW[5, j] += (a0 * f1 - a1 * f0) + (x0 * b1 - x1 * b0)
    for a in range(3):
        for j in range(n):
            dW[3 + a, j] += dmoment[a, j]
    for k in range(n):
        for j in range(n):
            s = 0.0
            for a in range(6):
                s += J[a, k] * dW[a, j]
            t = 0.0
            for a in range(6):
                t += dJ[a, k, j] * W[a]
            dtau[k, j] = s + t
    return tau, dtau


@_jit
def lu_solve_kernel(M, B):
    """Solve M X = B (small, dense) in place (Gaussian elimination with partial pivoting, as LAPACK gesv);
    returns False for an exactly singular M."""
    n, r = M.shape[0], B.shape[1]
    for k in range(n):
        p = k
        for i in range(k + 1, n):
            if abs(M[i, k]) > abs(M[p, k]):
                p = i
        if M[p, k] == 0.0:
            return False
        if p != k:
            for j in range(n):
                M[k, j], M[p, j] = M[p, j], M[k, j]
            for j in range(r):
                B[k, j], B[p, j] = B[p, j], B[k, j]
        for i in range(k + 1, n):
            l = M[i, k] / M[k, k]
            for j in range(k + 1, n):
                M[i, j] -= l * M[k, j]
            for j in range(r):
                B[i, j] -= l * B[k, j]
    for k in range(n - 1, -1, -1):
        for j in range(r):
            s = B[k, j]
            for i in range(k + 1, n):
                s -= M[k, i] * B[i, j]
            B[k, j] = s / M[k, k]
    return True


_ZERO3 = np.zeros(3)


def wrench_generalized_force(body: BodyState, x: np.ndarray, f: np.ndarray,
                             df_dq: np.ndarray | None = None, moment: np.ndarray | None = None,
                             dmoment_dq: np.ndarray | None = None, dx_dq: np.ndarray | None = None):
    """Generalized force of point forces f_i at world points x_i on one body, and its derivative.

    tau = J^T W with W = [sum f_i; sum x_i x f_i (+ pure moments)]. With ``df_dq`` (m, 3, n) the
    exact dtau/dq = dJ^T W + J^T dW/dq is returned as well; dx/dq comes from the body's Jacobian
    (body-fixed points) unless ``dx_dq`` (m, 3, n) is given (points that slide, e.g. contact).
    """
    J = body.jacobian
    x = np.asarray(x, float).reshape(-1, 3)
    f = np.asarray(f, float).reshape(-1, 3)
    mom = _ZERO3 if moment is None else np.asarray(moment, float)
    if df_dq is None:
        tau, _ = wrench_kernel(J, _NO_DJ, x, f, _NO_D3, _NO_D3, mom, _NO_DM, False)
        return tau, None
    n = J.shape[1]
    dx = point_jacobians_kernel(x, J) if dx_dq is None else np.asarray(dx_dq, float)
    dm = np.zeros((3, n)) if dmoment_dq is None else np.asarray(dmoment_dq, float)
    return wrench_kernel(J, body.jacobian_derivative, x, f, np.asarray(df_dq, float), dx, mom, dm, True)


_NO_DJ = np.zeros((6, NQ, NQ))
_NO_D3 = np.zeros((1, 3, NQ))
_NO_DM = np.zeros((3, NQ))


# ----------------------------------------------------------------------------------------------
# Lenhart 2015 coordinates -> knee3d q (the source model's knee_r and pf_r joints)

def lenhart_pose_to_q(knee_flex_rad: float, pf_flex_rad: float, *, knee_add_rad: float = 0.0,
                      knee_rot_rad: float = 0.0, knee_translation_m=(0.0, 0.0, 0.0),
                      pf_rot_rad: float = 0.0, pf_tilt_rad: float = 0.0,
                      pf_translation_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """knee3d q (12,) from the coordinates of Lenhart's ``knee_r`` and ``pf_r`` CustomJoints.

    Both joints have parent femur_distal_r (= F) and apply, as knee3d, translations along the
    parent's axes (knee_tx/ty/tz, pf_tx/ty/tz) and the body-fixed rotations Rz(-flex) Rx(.) Ry(.)
    (knee_add about x, knee_rot about y; pf_rot about x, pf_tilt about y). So the map is the
    identity: q = (knee_t, knee_flex, knee_add, knee_rot, pf_t, pf_flex, pf_rot, pf_tilt).
    The patella does not move with knee flexion in that model (its joint hangs from the femur).
    Lenhart's default pf translation is (0.053, 0.005, 0.004) m; the OpenSim reference table
    (``tests/fixtures``) sets every coordinate other than the flexions to 0, i.e. translation 0.
    """
    q = np.zeros(NQ)
    q[0:3] = knee_translation_m
    q[3:6] = (knee_flex_rad, knee_add_rad, knee_rot_rad)
    q[6:9] = pf_translation_m
    q[9:12] = (pf_flex_rad, pf_rot_rad, pf_tilt_rad)
    return q



@_jit
def clinical_bodies_into(q, R, t, J, dJ, cols, derivatives):
    """The poses and WORLD Jacobians of the bodies of a :class:`BodyStack` (rows 1..: each on a
    clinical joint from the femur, row 0), computed in compiled code as Pinocchio computes them for
    :func:`_clinical_joint` (translations x, y, z, then rotations -z, x, y): R = Rz(-a) Rx(b) Ry(c),
    t = (q0, q1, q2); columns: [e_k; 0] for the translations, [t x w_k; w_k] for the rotation axes
    w = -z, Rz(-a) x, Rz(-a) Rx(b) y; with ``derivatives`` dJ_k/dq_j = J_j x J_k (j < k). In place."""
    nb = R.shape[0]
    for b in range(nb):
        c0, c1 = cols[b, 0], cols[b, 1]
        J[b] = 0.0
        if derivatives:
            dJ[b] = 0.0
        if c1 == c0:  # the fixed femur
            for a in range(3):
                t[b, a] = 0.0
                for c in range(3):
                    R[b, a, c] = 1.0 if a == c else 0.0
            continue
        ca, sa = np.cos(q[c0 + 3]), np.sin(q[c0 + 3])
        cb, sb = np.cos(q[c0 + 4]), np.sin(q[c0 + 4])
        cc, sc = np.cos(q[c0 + 5]), np.sin(q[c0 + 5])
        # Rz(-a) = [[ca, sa, 0], [-sa, ca, 0], [0, 0, 1]]; Rx(b); Ry(c)
        Rz = np.array([[ca, sa, 0.0], [-sa, ca, 0.0], [0.0, 0.0, 1.0]])
        Rx = np.array([[1.0, 0.0, 0.0], [0.0, cb, -sb], [0.0, sb, cb]])
        Ry = np.array([[cc, 0.0, sc], [0.0, 1.0, 0.0], [-sc, 0.0, cc]])
        Rzx = Rz @ Rx
        R[b] = Rzx @ Ry
        for a in range(3):
            t[b, a] = q[c0 + a]
            J[b, a, c0 + a] = 1.0
        axes = np.empty((3, 3))
        axes[0, 0], axes[0, 1], axes[0, 2] = 0.0, 0.0, -1.0
        for a in range(3):
            axes[1, a] = Rz[a, 0]
            axes[2, a] = Rzx[a, 1]
        tb = t[b]
        for i in range(3):
            k = c0 + 3 + i
            w0, w1, w2 = axes[i, 0], axes[i, 1], axes[i, 2]
            J[b, 0, k] = tb[1] * w2 - tb[2] * w1
            J[b, 1, k] = tb[2] * w0 - tb[0] * w2
            J[b, 2, k] = tb[0] * w1 - tb[1] * w0
            J[b, 3, k], J[b, 4, k], J[b, 5, k] = w0, w1, w2
        if derivatives:
            dJ[b] = _jacobian_derivative_kernel(J[b], c0)
