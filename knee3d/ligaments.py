"""Ligament bundles: a geometric path (``knee3d.paths``) times the Blankevoort (1991) law, vectorized.

Path: from the femoral to the tibial (or patellar) attachment, a straight line or, where the source
model wraps its strands (Lenhart et al. 2015: the MCL over the tibia-fixed ellipsoids ``Med_Lig_r``
and ``Med_LigP_r``, the posterior capsule over the femur-fixed cylinder ``Capsule_r``), wrapped
over the same surface by the muscles' path code, with exact dL/dq and d2L/dq2.

Law (Blankevoort & Huiskes 1991; OpenSim ``Blankevoort1991Ligament`` with transition strain
eps_t = 2 eps_l): with strain eps = (L - L0)/L0,

    F = 0                          eps <= 0
    F = k eps^2 / (2 eps_t)        0 < eps <= eps_t        (toe region)
    F = k (eps - eps_t/2)          eps > eps_t             (linear region)

k in N per unit strain. The slack length follows from the reference strain at the reference pose
(full extension, q = 0, where T = F): L0 = L_ref / (1 + eps_ref), L_ref the path length there
(wrapped where the bundle wraps). Stored energy U = L0 * integral F d(eps), so dU/dL = F and the
generalized force is -dU/dq = -F dL/dq, with derivative -(dF/dL) dL/dq dL/dq^T - F d2L/dq2.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from .kinematics import KinematicState, KneeKinematics
from .parameters import KneeParameters
from .path_parameters import PathPoint, WrapAssignment
from .paths import PathBuffers, PathEvaluation, PathSet, paths_into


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
    """The bundles at one configuration (arrays in bundle order)."""

    lengths: np.ndarray  # (n,) m (along the wrapped path)
    strains: np.ndarray  # (n,)
    tensions: np.ndarray  # (n,) N
    dtension_dlength: np.ndarray  # (n,) N/m
    path: PathEvaluation  # dL/dq (n, NQ), d2L/dq2 or None, path points for viewers
    energy: float

    # computed on first use: a problem that assembles the path elements itself (the isometric
    # residual) takes T, dT/dL and the path's derivatives and never needs these
    @functools.cached_property
    def generalized_force(self) -> np.ndarray:
        """(NQ,) tau = -sum_i T_i dL_i/dq."""
        return -(self.tensions @ self.path.jacobian)

    @functools.cached_property
    def generalized_force_derivative(self) -> np.ndarray | None:
        """(NQ, NQ) d tau/dq = -sum_i (dT_i/dL) dL_i dL_i^T + T_i d2L_i (None without second derivatives)."""
        if self.path.hessian is None:
            return None
        return path_force_derivative_kernel(self.tensions, self.dtension_dlength, self.path.jacobian, self.path.hessian)

    @property
    def femur_points(self) -> np.ndarray:
        """(n, 3) femoral attachments, world."""
        return np.array([p[0] for p in self.path.points])

    @property
    def tibia_points(self) -> np.ndarray:
        """(n, 3) distal (tibial or patellar) attachments, world."""
        return np.array([p[-1] for p in self.path.points])


@functools.lru_cache(maxsize=1)
def _reference_state() -> KinematicState:
    """Every body at the reference pose q = 0 (T = P = F): where reference lengths are taken."""
    return KneeKinematics(1.0, (0.0, 0.0, 0.0)).compute(np.zeros(12), derivatives=False)


class LigamentSet:
    """Bundles on paths from the femur to a moving body, built once from their parameters."""

    def __init__(self, params: KneeParameters):
        ligs = params.ligaments
        self._setup([l.name for l in ligs], [l.stiffness for l in ligs], [l.reference_strain for l in ligs],
                    [l.femur_point_m for l in ligs], [l.tibia_point_m for l in ligs],
                    params.ligament_law.transition_strain, moving_body="tibia",
                    wraps=[l.wrap for l in ligs], wrap_objects=params.wrap_objects)

    @classmethod
    def from_bundles(cls, names, stiffness, reference_strain, femur_points, moving_points, transition_strain,
                     reference_length=None, moving_body="tibia", wraps=None, wrap_objects=()):
        """Bundles from the femur to ``moving_body`` (e.g. the patellofemoral ligaments, to the
        patella); ``wraps``: per bundle a wrap object's name or "" (straight); the reference length
        defaults to the path length at q = 0."""
        self = cls.__new__(cls)
        self._setup(names, stiffness, reference_strain, femur_points, moving_points, transition_strain,
                    reference_length, moving_body, wraps, wrap_objects)
        return self

    def _setup(self, names, stiffness, reference_strain, femur_points, moving_points, transition_strain,
               reference_length=None, moving_body="tibia", wraps=None, wrap_objects=()):
        self.names = tuple(names)
        n = len(self.names)
        self.stiffness = np.array(stiffness, float)
        self.reference_strain = np.array(reference_strain, float)
        self.femur_points = np.array(femur_points, float).reshape(-1, 3)
        self.tibia_points_body = np.array(moving_points, float).reshape(-1, 3)
        self.moving_body = moving_body
        self.wraps = tuple(wraps) if wraps is not None else ("",) * n
        self.transition_strain = float(transition_strain)
        paths = [_Path((PathPoint(f"{nm}-femur", "femur", tuple(a)), PathPoint(f"{nm}-{moving_body}", moving_body,
                                                                                 tuple(b))),
                       (WrapAssignment(w, 0),) if w else ())
                 for nm, a, b, w in zip(self.names, self.femur_points, self.tibia_points_body, self.wraps)]
        self.paths = PathSet(self.names, paths, wrap_objects)
        if reference_length is None:
            reference_length = self.paths.evaluate(_reference_state(), second_order=False).length
        self.reference_length = np.asarray(reference_length, float)
        self.slack_length = self.reference_length / (1.0 + self.reference_strain)

    def evaluate(self, state: KinematicState, derivatives: bool = True, workspace=None) -> LigamentState:
        """Lengths, strains, tensions and the generalized force -sum T dL/dq (and, with
        ``derivatives``, its exact q-derivative) at the configuration of ``state``; ``workspace``:
        the paths' buffers and warm starts (``paths.workspace()``; default: new, solved cold)."""
        ev = self.paths.evaluate(state, second_order=derivatives, workspace=workspace)
        eps, T, dT, U = _blankevoort_kernel(ev.length, self.slack_length, self.stiffness, self.transition_strain)
        return LigamentState(ev.length, eps, T, dT, ev, float(U))

    def evaluate_into(self, state: KinematicState, tau: np.ndarray, dtau: np.ndarray, derivatives: bool = True,
                      workspace=None) -> LigamentState:
        """:meth:`evaluate`, and the generalized force -sum T dL/dq (with ``derivatives`` its
        q-derivative) added into ``tau`` and ``dtau`` in the same compiled call."""
        ev = self.paths.evaluate(state, second_order=derivatives, workspace=workspace)
        eps, T, dT, U = _blankevoort_into_kernel(ev.length, self.slack_length, self.stiffness, self.transition_strain,
                                                 ev.jacobian, ev.hessian if derivatives else _NO_D2L, tau, dtau,
                                                 derivatives)
        return LigamentState(ev.length, eps, T, dT, ev, float(U))


    def kernel_parameters(self, workspace) -> "BundleParameters":
        """The constants and buffers :func:`bundles_into` reads, on the paths' ``workspace``."""
        return BundleParameters(self.paths.buffers(workspace), np.asarray(self.slack_length, float),
                                np.asarray(self.stiffness, float), float(self.transition_strain),
                                np.zeros(len(self.names)), np.zeros(len(self.names)))

    def state_from(self, params: "BundleParameters", bodies, derivatives: bool) -> LigamentState:
        """The :class:`LigamentState` of the last :func:`bundles_into` on ``params`` at ``bodies`` (copies)."""
        ev = self.paths.evaluation_from(params.paths, bodies, derivatives)
        L = ev.length
        eps, T, dT, U = _blankevoort_kernel(L, self.slack_length, self.stiffness, self.transition_strain)
        return LigamentState(L, eps, T, dT, ev, float(U))


@dataclass(frozen=True)
class _Path:
    points: tuple
    wraps: tuple


_jit = numba.njit(cache=True, error_model="numpy", nogil=True)


@_jit
def _blankevoort_kernel(L, L0, k, et):
    """Strain, tension, dT/dL (N/m) and the total energy of the bundles (the expressions of
    :func:`blankevoort_force` and :func:`blankevoort_energy`)."""
    m = L.shape[0]
    eps = np.empty(m)
    T = np.empty(m)
    dT = np.empty(m)
    U = 0.0
    for i in range(m):
        e = (L[i] - L0[i]) / L0[i]
        ki = k[i]
        if e > 0 and e <= et:  # toe region
            Ti, dTi, ui = ki * e ** 2 / (2 * et), ki * e / et, ki * e ** 3.0 / (6 * et)
        elif e > et:  # linear region
            Ti, dTi = ki * (e - et / 2), ki
            ui = ki * et ** 2 / 6 + ki * ((e - et / 2) ** 2 - (et / 2) ** 2) / 2
        else:
            Ti, dTi, ui = 0.0, 0.0, 0.0
        eps[i], T[i], dT[i] = e, Ti, dTi / L0[i]
        U += L0[i] * ui
    return eps, T, dT, U


@_jit
def path_accumulate_kernel(T, dT, dL, d2L, tau, dtau, derivatives):
    """Paths of length L_m(q) under tensions T_m: tau -= sum_m T_m dL_m and, with ``derivatives``,
    dtau -= sum_m (dT_m/dL) dL_m dL_m^T + T_m d2L_m (in place; slack paths skipped)."""
    nm, nq = dL.shape
    for m in range(nm):
        Tm = T[m]
        if Tm == 0.0 and dT[m] == 0.0:
            continue
        for k in range(nq):
            tau[k] -= Tm * dL[m, k]
        if derivatives:
            for i in range(nq):
                a = dT[m] * dL[m, i]
                for j in range(nq):
                    dtau[i, j] -= a * dL[m, j] + Tm * d2L[m, i, j]


@_jit
def _blankevoort_into_kernel(L, L0, k, et, dL, d2L, tau, dtau, derivatives):
    eps, T, dT, U = _blankevoort_kernel(L, L0, k, et)
    path_accumulate_kernel(T, dT, dL, d2L, tau, dtau, derivatives)
    return eps, T, dT, U


_NO_D2L = np.zeros((1, 12, 12))


@_jit
def path_force_derivative_kernel(T, dT, dL, d2L):
    """d/dq of tau = -sum_i T_i dL_i/dq: -sum_i (dT_i/dL) dL_i dL_i^T + T_i d2L_i (n, n)."""
    m, n = dL.shape
    out = np.zeros((n, n))
    for i in range(m):
        if T[i] == 0.0 and dT[i] == 0.0:
            continue
        for a in range(n):
            ga = dT[i] * dL[i, a]
            for b in range(n):
                out[a, b] -= ga * dL[i, b] + T[i] * d2L[i, a, b]
    return out


class BundleParameters(NamedTuple):
    """What :func:`bundles_into` reads: the paths' buffers and the Blankevoort constants."""

    paths: PathBuffers
    slack_length: np.ndarray
    stiffness: np.ndarray
    transition_strain: float
    tension: np.ndarray  # (n,) N, written by the kernel
    strain: np.ndarray  # (n,), written by the kernel


@_jit
def bundles_into(p, bodies, tau, dtau, derivatives):
    """The bundles' paths (:func:`~knee3d.paths.paths_into`), Blankevoort tensions and the generalized
    force -sum T dL/dq (with ``derivatives`` its q-derivative) added into ``tau``, ``dtau``. Returns the
    paths' unsolved wrap count (0: done; > 0: nothing added)."""
    nfail = paths_into(p.paths, bodies, derivatives)
    if nfail:
        return nfail
    eps, T, dT, U = _blankevoort_into_kernel(p.paths.L, p.slack_length, p.stiffness, p.transition_strain,
                                             p.paths.dL, p.paths.d2L, tau, dtau, derivatives)
    p.tension[:] = T
    p.strain[:] = eps
    return 0
