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

import math
from dataclasses import dataclass

import numba
import numpy as np

from .kinematics import BodyState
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
        """Lengths, strains, tensions, forces on the moving body and (optionally) their q-derivative
        df/dq = K dx_t/dq with df/dx_t = -(dT/dL) u u^T - (T/L)(I - u u^T) (compiled kernel)."""
        xt, L, eps, T, f, df, U = _ligament_kernel(tibia.rotation, tibia.translation, tibia.jacobian,
                                                   self.tibia_points_body, self.femur_points, self.slack_length,
                                                   self.stiffness, self.transition_strain, derivatives)
        return LigamentState(L, eps, T, self.femur_points, xt, f, df if derivatives else None, float(U))


_jit = numba.njit(cache=True, error_model="numpy", nogil=True)


@_jit
def _ligament_kernel(R, t, J, p_body, x_femur, L0, k, et, derivatives):
    """The bundles of :meth:`LigamentSet.evaluate` (same expressions as blankevoort_force/energy)."""
    m, n = p_body.shape[0], J.shape[1]
    xt = np.empty((m, 3))
    L = np.empty(m)
    eps = np.empty(m)
    T = np.empty(m)
    f = np.empty((m, 3))
    df = np.zeros((m, 3, n)) if derivatives else np.zeros((1, 3, n))
    U = 0.0
    for i in range(m):
        p = p_body[i]
        for a in range(3):
            xt[i, a] = (p[0] * R[a, 0] + p[1] * R[a, 1] + p[2] * R[a, 2]) + t[a]
        d0, d1, d2 = xt[i, 0] - x_femur[i, 0], xt[i, 1] - x_femur[i, 1], xt[i, 2] - x_femur[i, 2]
        Li = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        u = (d0 / Li, d1 / Li, d2 / Li)
        e = (Li - L0[i]) / L0[i]
        ki = k[i]
        if e > 0 and e <= et:  # toe region
            Ti, dTi = ki * e ** 2 / (2 * et), ki * e / et
            ui = ki * e ** 3.0 / (6 * et)
        elif e > et:  # linear region
            Ti, dTi = ki * (e - et / 2), ki
            ui = ki * et ** 2 / 6 + ki * ((e - et / 2) ** 2 - (et / 2) ** 2) / 2
        else:
            Ti, dTi, ui = 0.0, 0.0, 0.0
        L[i], eps[i], T[i] = Li, e, Ti
        U += L0[i] * ui
        for a in range(3):
            f[i, a] = -Ti * u[a]
        if derivatives:
            dTdL = dTi / L0[i]
            c1 = dTdL - Ti / Li
            c2 = Ti / Li
            x0, x1, x2 = xt[i, 0], xt[i, 1], xt[i, 2]
            for j in range(n):
                w0, w1, w2 = J[3, j], J[4, j], J[5, j]
                v = (J[0, j] + (w1 * x2 - w2 * x1), J[1, j] + (w2 * x0 - w0 * x2), J[2, j] + (w0 * x1 - w1 * x0))
                for a in range(3):
                    s = 0.0
                    for b in range(3):
                        Kab = -c1 * (u[a] * u[b]) - c2 * (1.0 if a == b else 0.0)
                        s += Kab * v[b]
                    df[i, a, j] = s
    return xt, L, eps, T, f, df, U
