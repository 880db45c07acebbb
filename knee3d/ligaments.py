"""The 12 ligament bundles: a straight-line path times the Blankevoort (1991) law, vectorized.

Law (Blankevoort & Huiskes 1991; OpenSim ``Blankevoort1991Ligament`` with transition strain
eps_t = 2 eps_l): with strain eps = (L - L0)/L0,

    F = 0                          eps <= 0
    F = k eps^2 / (2 eps_t)        0 < eps <= eps_t        (toe region)
    F = k (eps - eps_t/2)          eps > eps_t             (linear region)

k in N per unit strain. The slack length follows from the reference strain at the reference pose
(full extension, q = 0, where T = F): L0 = L_ref / (1 + eps_ref). Stored energy
U = L0 * integral F d(eps), so dU/dL = F and the generalized force is -dU/dq = J^T f.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kinematics import BodyState, point_jacobians
from .parameters import KneeParameters


def blankevoort_force(strain, stiffness, transition_strain):
    """Tension F (N) and dF/d(strain) of the Blankevoort (1991) law, elementwise."""
    eps = np.asarray(strain, float)
    k = np.asarray(stiffness, float)
    et = transition_strain
    toe = (eps > 0) & (eps <= et)
    lin = eps > et
    F = np.where(toe, k * eps**2 / (2 * et), 0.0) + np.where(lin, k * (eps - et / 2), 0.0)
    dF = np.where(toe, k * eps / et, 0.0) + np.where(lin, k, 0.0)
    return F, dF


def blankevoort_energy(strain, stiffness, transition_strain, slack_length):
    """U = L0 * integral_0^eps F d(eps) (J), elementwise; dU/dL = F."""
    eps = np.asarray(strain, float)
    k = np.asarray(stiffness, float)
    et = transition_strain
    toe = (eps > 0) & (eps <= et)
    lin = eps > et
    u = np.where(toe, k * eps**3 / (6 * et), 0.0)
    u = u + np.where(lin, k * et**2 / 6 + k * ((eps - et / 2) ** 2 - (et / 2) ** 2) / 2, 0.0)
    return slack_length * u


@dataclass
class LigamentState:
    lengths: np.ndarray  # (12,) m
    strains: np.ndarray  # (12,)
    tensions: np.ndarray  # (12,) N
    femur_points: np.ndarray  # (12, 3) world
    tibia_points: np.ndarray  # (12, 3) world
    forces_on_tibia: np.ndarray  # (12, 3) N
    dforces_dq: np.ndarray | None  # (12, 3, nq)
    energy: float


class LigamentSet:
    """The 12 bundles of a knee, built once from its parameters."""

    def __init__(self, params: KneeParameters):
        self._setup(params.ligament_names, [l.stiffness for l in params.ligaments],
                    [l.reference_strain for l in params.ligaments], [l.femur_point_m for l in params.ligaments],
                    [l.tibia_point_m for l in params.ligaments], params.ligament_law.transition_strain)

    @classmethod
    def from_bundles(cls, names, stiffness, reference_strain, femur_points, moving_points, transition_strain,
                     reference_length=None):
        """Bundles from the femur to any moving body (e.g. the patellofemoral ligaments); the
        reference length defaults to the distance of the points with the body frame at F."""
        self = cls.__new__(cls)
        self._setup(tuple(names), stiffness, reference_strain, femur_points, moving_points, transition_strain,
                    reference_length)
        return self

    def _setup(self, names, stiffness, reference_strain, femur_points, moving_points, transition_strain,
               reference_length=None):
        self.names = tuple(names)
        self.stiffness = np.array(stiffness, float)
        self.reference_strain = np.array(reference_strain, float)
        self.femur_points = np.array(femur_points, float).reshape(-1, 3)
        self.tibia_points_body = np.array(moving_points, float).reshape(-1, 3)
        self.transition_strain = float(transition_strain)
        self.reference_length = (np.linalg.norm(self.tibia_points_body - self.femur_points, axis=1)
                                 if reference_length is None else np.asarray(reference_length, float))
        self.slack_length = self.reference_length / (1.0 + self.reference_strain)

    def evaluate(self, tibia: BodyState, derivatives: bool = True) -> LigamentState:
        xt = tibia.points_to_world(self.tibia_points_body)
        d = xt - self.femur_points
        L = np.linalg.norm(d, axis=1)
        u = d / L[:, None]
        eps = (L - self.slack_length) / self.slack_length
        T, dT = blankevoort_force(eps, self.stiffness, self.transition_strain)
        f = -T[:, None] * u
        df = None
        if derivatives:
            # df/dx_t = -(dT/dL) u u^T - (T/L)(I - u u^T)
            dTdL = dT / self.slack_length
            uu = u[:, :, None] * u[:, None, :]
            K = -(dTdL - T / L)[:, None, None] * uu - (T / L)[:, None, None] * np.eye(3)
            df = K @ point_jacobians(xt, tibia.jacobian)
        U = blankevoort_energy(eps, self.stiffness, self.transition_strain, self.slack_length).sum()
        return LigamentState(L, eps, T, self.femur_points, xt, f, df, float(U))
