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

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

TIBIA = slice(0, 6)
PATELLA = slice(6, 12)
NQ = 12
COORDINATE_NAMES = (
    "tibia_anterior", "tibia_proximal", "tibia_lateral",
    "tibia_flexion", "tibia_adduction", "tibia_internal_rotation",
    "patella_anterior", "patella_proximal", "patella_lateral",
    "patella_flexion", "patella_tilt", "patella_rotation",
)
FLEXION = 3  # index of the tibial flexion coordinate

BODIES = ("femur", "tibia", "patella")


def _clinical_joint() -> pin.JointModelComposite:
    joint = pin.JointModelComposite()
    joint.addJoint(pin.JointModelPX())
    joint.addJoint(pin.JointModelPY())
    joint.addJoint(pin.JointModelPZ())
    # flexion phi >= 0 is a rotation of -phi about +z (DESIGN section 1)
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


class KneeKinematics:
    """Pinocchio model of femur (fixed), tibia and patella, built once.

    Parameters: shank+foot mass (kg) and centre of mass in T (m), and named attachment points
    ``{name: (body, point_in_body_m)}`` that become Pinocchio operational frames.
    """

    def __init__(self, shank_mass_kg: float, shank_com_m, frames: dict | None = None):
        model = pin.Model()
        model.name = "knee3d"
        self.tibia_joint = model.addJoint(0, _clinical_joint(), pin.SE3.Identity(), "tibia")
        com = np.asarray(shank_com_m, dtype=float)
        # the rotational inertia never enters a static equilibrium; a small sphere keeps pin happy
        inertia = pin.Inertia(float(shank_mass_kg), com, np.eye(3) * 1e-3 * max(shank_mass_kg, 1e-6))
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
        self.data = model.createData()
        self.shank_mass_kg = float(shank_mass_kg)
        self.shank_com_m = com

    @staticmethod
    def neutral() -> np.ndarray:
        return np.zeros(NQ)

    def compute(self, q, derivatives: bool = True, patella: bool = True) -> KinematicState:
        """Forward kinematics and world Jacobians (and their exact q-derivatives); with
        ``patella=False`` the patella's Jacobian derivative is skipped (passive knee)."""
        q = np.asarray(q, dtype=float)
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)  # also runs forward kinematics
        states = []
        for jid, cols in ((self.tibia_joint, TIBIA), (self.patella_joint, PATELLA)):
            J = pin.getJointJacobian(model, data, jid, pin.ReferenceFrame.WORLD)
            dJ = _jacobian_derivative(J, cols) if derivatives and (patella or jid == self.tibia_joint) else None
            M = data.oMi[jid]
            states.append(BodyState(M.rotation.copy(), M.translation.copy(), J, dJ))
        return KinematicState(q.copy(), *states)

    def frame_position(self, q, name: str) -> np.ndarray:
        pin.forwardKinematics(self.model, self.data, np.asarray(q, float))
        return pin.updateFramePlacement(self.model, self.data, self.frame_ids[name]).translation.copy()

    def frame_jacobian(self, q, name: str) -> np.ndarray:
        """3 x NQ translational Jacobian of a named attachment frame (LOCAL_WORLD_ALIGNED)."""
        J = pin.computeFrameJacobian(self.model, self.data, np.asarray(q, float), self.frame_ids[name],
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return J[:3].copy()

    def gravity_generalized_force(self, q, gravity_m_s2) -> np.ndarray:
        """Generalized force of gravity on the shank+foot via Pinocchio (tau = -g(q))."""
        self.model.gravity = pin.Motion(np.asarray(gravity_m_s2, float), np.zeros(3))
        try:
            return -pin.computeGeneralizedGravity(self.model, self.data, np.asarray(q, float)).copy()
        finally:
            self.model.gravity = pin.Motion.Zero()


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product along the last axis (broadcasting); much faster than np.cross for small arrays."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


_PAIRS = np.array([(k, j) for k in range(6) for j in range(k)])


def _jacobian_derivative(J: np.ndarray, cols: slice) -> np.ndarray:
    """dJ[:, k, j] = dJ_k/dq_j = J_j x J_k (spatial motion cross) for j < k within one chain."""
    n = J.shape[1]
    dJ = np.zeros((6, n, n))
    k, j = _PAIRS[:, 0] + cols.start, _PAIRS[:, 1] + cols.start
    vj, wj, vk, wk = J[:3, j].T, J[3:, j].T, J[:3, k].T, J[3:, k].T
    dJ[:3, k, j] = (cross(wj, vk) + cross(vj, wk)).T
    dJ[3:, k, j] = cross(wj, wk).T
    return dJ


def point_jacobians(points_world: np.ndarray, J: np.ndarray) -> np.ndarray:
    """dx/dq of body-fixed points, (m, 3, n): v_k + omega_k x x."""
    Jv, Jw = J[:3], J[3:]
    c = cross(Jw.T[None, :, :], points_world[:, None, :])  # (m, n, 3)
    return Jv[None] + c.transpose(0, 2, 1)


def wrench_generalized_force(body: BodyState, x: np.ndarray, f: np.ndarray,
                             df_dq: np.ndarray | None = None, moment: np.ndarray | None = None,
                             dmoment_dq: np.ndarray | None = None, dx_dq: np.ndarray | None = None):
    """Generalized force of point forces f_i at world points x_i on one body, and its derivative.

    tau = J^T W with W = [sum f_i; sum x_i x f_i (+ pure moments)]. With ``df_dq`` (m, 3, n) the
    exact dtau/dq = dJ^T W + J^T dW/dq is returned as well; dx/dq comes from the body's Jacobian
    (body-fixed points) unless ``dx_dq`` (m, 3, n) is given (points that slide, e.g. contact).
    """
    F = f.sum(axis=0)
    M = cross(x, f).sum(axis=0)
    if moment is not None:
        M = M + moment
    W = np.concatenate([F, M])
    J = body.jacobian
    tau = J.T @ W
    if df_dq is None:
        return tau, None
    dx = point_jacobians(x, J) if dx_dq is None else dx_dq
    dF = df_dq.sum(axis=0)
    dxT, dfT = dx.transpose(0, 2, 1), df_dq.transpose(0, 2, 1)  # (m, n, 3)
    dM = (cross(dxT, f[:, None, :]) + cross(x[:, None, :], dfT)).sum(axis=0).T
    if dmoment_dq is not None:
        dM = dM + dmoment_dq
    dW = np.concatenate([dF, dM])
    dtau = J.T @ dW + np.einsum("ikj,i->kj", body.jacobian_derivative, W)
    return tau, dtau
