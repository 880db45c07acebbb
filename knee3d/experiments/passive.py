"""Passive experiments: the unloaded passive path and in vitro style laxity tests.

Assumptions (as in the cadaver rigs the calibration data come from; see docs/laxity.md):

* muscles inactive; the flexion angle is held by the rig (its reaction is reported);
* gravity is off by default: the specimen's weight is carried by the rig;
* a compressive preload (default 20 N) acts along the tibial long axis at the tibial origin.
  Without it the mid-flexion knee, where every bundle can be slack, has no unique equilibrium.

Laxity is the displacement under load relative to the unloaded pose at the same flexion angle,
all other DOFs free: for the drawer tests the translation of the tibial origin along the tibial
anterior-posterior (floating) axis, in mm; for varus/valgus the change of adduction angle, for
internal/external the change of internal rotation, in degrees. Each is positive in the direction
of the applied load.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from ..equilibrium import (FREE, SEATED_GRAVITY, EquilibriumResult, PassiveKnee, SolverOptions, TibialLoad,
                           solve_equilibrium, solve_with_continuation)
from ..errors import Knee3dError
from ..limits import FLEXION_RANGE_DEG, TIBIAL_LOAD_LIMITS, check_flexion_deg, check_load_value
from ..model import KneeData
from ..kinematics import FLEXION
from ..problems import ContinuationRules, continuation, predict

MIN_FLEXION_DEG, MAX_FLEXION_DEG = FLEXION_RANGE_DEG["passive"]


@dataclass(frozen=True)
class LaxityTest:
    name: str
    load_field: str  # TibialLoad field
    sign: float
    load_unit: str
    displacement_unit: str


LAXITY_TESTS = {
    "anterior": LaxityTest("anterior", "anterior_force_N", +1.0, "N", "mm"),
    "posterior": LaxityTest("posterior", "anterior_force_N", -1.0, "N", "mm"),
    "varus": LaxityTest("varus", "varus_moment_Nm", +1.0, "N m", "deg"),
    "valgus": LaxityTest("valgus", "varus_moment_Nm", -1.0, "N m", "deg"),
    "internal": LaxityTest("internal", "internal_moment_Nm", +1.0, "N m", "deg"),
    "external": LaxityTest("external", "internal_moment_Nm", -1.0, "N m", "deg"),
}


@dataclass(frozen=True)
class PassiveConditions:
    """The rig: compressive preload (N) along the tibial axis, and whether gravity acts
    (seated posture, gravity along -x_F)."""

    preload_N: float = 20.0
    gravity: bool = False

    def __post_init__(self):
        p = check_load_value("compression_N", self.preload_N, "preload")
        if p < 0:
            raise Knee3dError(f"preload must be a compressive force >= 0 N, got {p:g}")

    @property
    def gravity_vector(self):
        return SEATED_GRAVITY if self.gravity else None

    def base_load(self) -> TibialLoad:
        return TibialLoad(compression_N=self.preload_N)


def check_flexion_angles(angles_deg: Iterable[float]) -> np.ndarray:
    """The angles (deg) as an array; a :class:`Knee3dError` for none, or one outside 0-120 deg."""
    return check_flexion_deg(angles_deg, "passive")


def check_laxity_load(test: str, load: float) -> float:
    """The magnitude ``load`` of laxity ``test`` (N or N m) as a float; a :class:`Knee3dError` for an unknown
    test, a negative or non-finite load, or one beyond what any knee carries (``knee3d.limits``)."""
    if test not in LAXITY_TESTS:
        raise Knee3dError(f"unknown laxity test {test!r}; valid tests: {', '.join(LAXITY_TESTS)}")
    spec = LAXITY_TESTS[test]
    try:
        ok = bool(np.isfinite(load) and load >= 0)
    except TypeError:
        ok = False
    if not ok:
        raise Knee3dError(f"laxity load must be a finite magnitude >= 0 (its direction comes from the test), "
                          f"got {load!r}")
    return check_load_value(spec.load_field, load, f"{test} laxity load")


def laxity_load_limits() -> dict:
    """{test: (covered, refused above, unit)}: the magnitudes the data cover and the largest accepted."""
    return {t: (TIBIAL_LOAD_LIMITS[s.load_field].covered, TIBIAL_LOAD_LIMITS[s.load_field].refused_above, s.load_unit)
            for t, s in LAXITY_TESTS.items()}


def displacement(test: LaxityTest, loaded: EquilibriumResult, unloaded: EquilibriumResult) -> float:
    """Laxity of ``loaded`` relative to ``unloaded`` (same angle), positive along the load."""
    dq = loaded.q - unloaded.q
    phi = unloaded.flexion_rad
    if test.load_field == "anterior_force_N":
        e_float = np.array([np.cos(phi), -np.sin(phi), 0.0])
        return float(test.sign * (dq[:3] @ e_float) * 1e3)
    idx = 4 if test.load_field == "varus_moment_Nm" else 5
    return float(test.sign * np.degrees(dq[idx]))


@dataclass
class PassiveSweep:
    """Solutions along flexion; ``results[i]`` belongs to ``flexion_deg[i]``."""

    flexion_deg: np.ndarray
    results: list
    conditions: PassiveConditions
    load: TibialLoad = TibialLoad()
    knee: PassiveKnee | None = field(default=None, repr=False)

    @property
    def converged(self) -> np.ndarray:
        """Per angle: the solve converged."""
        return np.array([r.converged for r in self.results], bool)

    @property
    def valid(self) -> np.ndarray:
        """Per angle: converged with no validity reason (``EquilibriumResult.validity_reasons``)."""
        return np.array([r.valid for r in self.results], bool)


def _continuation_start(knee, angle_rad, x, last_angle_rad, conditions, opts, max_gap_deg=10.0, data=None,
                        history=None):
    """Walk from the last converged angle to ``angle_rad`` in steps <= ``max_gap_deg`` (a scheduled
    continuation under the preload alone; where a step fails, the last converged pose is the start).
    ``history``: the walk's [(angle, x, dx/dphi)] so far, whose last is ``(last_angle_rad, x)``:
    then each step starts from the :data:`PATH_PREDICTOR` prediction, and the history comes back
    extended. Returns the start (and, with ``history``, the extended history)."""
    if x is None:
        return x if history is None else (x, history)
    gap = np.degrees(abs(angle_rad - last_angle_rad))
    n = int(np.ceil(gap / max_gap_deg))
    schedule = tuple(np.linspace(last_angle_rad, angle_rad, n + 1)[1:-1])
    if not schedule:
        return x if history is None else (x, history)
    predicted = history is not None
    path = continuation(lambda a, y: solve_equilibrium(knee, a, conditions.base_load(), y, conditions.gravity_vector,
                                                       opts, data=data),
                        history[-2:] if predicted else [(last_angle_rad, x)], angle_rad,
                        ContinuationRules(schedule=schedule, predictor=PATH_PREDICTOR if predicted else "last"),
                        tangent=(lambda a, res: flexion_tangent(res)) if predicted else None)
    if not predicted:
        return path.last_z
    return path.last_z, [(t, z, dz) for (t, z), dz in zip(path.history, path.tangents)]


def flexion_tangent(result: EquilibriumResult) -> np.ndarray | None:
    """dx/dphi of a converged passive equilibrium (the five free coordinates per rad of flexion):
    -(dr/dx)^-1 dr/dphi from the generalized-force derivative its state holds (no evaluation; the
    passive problem's :meth:`~knee3d.problems.EquilibriumProblem.tangent`). None if not converged."""
    if not result.converged or result.state is None or result.state.generalized_force_derivative is None:
        return None
    D = result.state.generalized_force_derivative
    return -np.linalg.solve(D[np.ix_(FREE, FREE)], D[FREE, FLEXION])


# along a path each angle starts from the cubic Hermite prediction through the two previous
# equilibria and their tangents (a tangent step from one); where that start fails, from the last
# equilibrium
PATH_PREDICTOR = "hermite"


def passive_path(knee: PassiveKnee, flexion_deg, conditions: PassiveConditions = PassiveConditions(),
                 options: SolverOptions = SolverOptions(), progress: Callable | None = None,
                 load: TibialLoad = TibialLoad(), data: KneeData | None = None) -> PassiveSweep:
    """Equilibria under the preload (plus ``load``) at each angle, by continuation from 0 deg: each
    angle from the prediction (:data:`PATH_PREDICTOR`) of the previous equilibria, retried from
    the last equilibrium where that fails. (With an extra ``load``, angles more than 10 deg apart
    are bridged under the preload alone, from the last pose as before, and the angle's solve starts
    from the bridge's end.)"""
    angles = check_flexion_angles(flexion_deg)
    data = knee.create_data() if data is None else data
    results = []
    x, last = None, 0.0
    history = []  # the walk's converged (angle, x, dx/dphi)
    total = conditions.base_load() + load
    unloaded = load == TibialLoad()
    for a in angles:
        rad = np.radians(a)
        if x is None and a > 10.0:
            # build a start by continuation from full extension
            r0 = solve_equilibrium(knee, 0.0, conditions.base_load(), None, conditions.gravity_vector, options,
                                   data=data)
            if r0.converged:
                x, last = r0.q[FREE], 0.0
                history = [(0.0, x, flexion_tangent(r0))]
        if unloaded and history:
            start, history = _continuation_start(knee, rad, x, last, conditions, options, data=data, history=history)
        else:
            start = _continuation_start(knee, rad, x, last, conditions, options, data=data)
        res = None
        bridged = not unloaded and start is not x
        if history and not bridged and abs(rad - history[-1][0]) > 1e-12:
            res = solve_with_continuation(knee, rad, total, predict([h[:2] for h in history[-2:]], rad, PATH_PREDICTOR,
                                                                    [h[2] for h in history[-2:]]),
                                          conditions.gravity_vector, options, data=data)
        if res is None or not res.converged:
            res = solve_with_continuation(knee, rad, total, start, conditions.gravity_vector, options, data=data)
        if res.converged:
            x, last = res.q[FREE], rad
            history = history[-1:] + [(rad, x, flexion_tangent(res))]
        results.append(res)
        if progress:
            progress(1)
    return PassiveSweep(angles, results, conditions, load, knee)


@dataclass
class LaxityResult:
    test: LaxityTest
    load: float
    flexion_deg: np.ndarray
    displacement: np.ndarray  # mm or deg (nan where a solve failed)
    loaded: list
    unloaded: list
    conditions: PassiveConditions

    @property
    def converged(self) -> np.ndarray:
        """Per angle: the loaded and the unloaded solve converged."""
        return np.array([r.converged and u.converged for r, u in zip(self.loaded, self.unloaded)], bool)

    @property
    def valid(self) -> np.ndarray:
        """Per angle: converged, and the loaded state has no validity reason."""
        return self.converged & np.array([r.valid for r in self.loaded], bool)


def laxity(knee: PassiveKnee, test: str, load: float, flexion_deg, conditions: PassiveConditions = PassiveConditions(),
           options: SolverOptions = SolverOptions(), progress: Callable | None = None,
           unloaded: PassiveSweep | None = None) -> LaxityResult:
    """Laxity ``test`` (see LAXITY_TESTS) under ``load`` (N or N m, >= 0; refused beyond
    :func:`laxity_load_limits` before any solve) at each flexion angle (deg, 0-120)."""
    load = check_laxity_load(test, load)
    spec = LAXITY_TESTS[test]
    angles = check_flexion_angles(flexion_deg)
    data = knee.create_data()
    if unloaded is None:
        unloaded = passive_path(knee, angles, conditions, options, data=data)
    extra = TibialLoad(**{spec.load_field: spec.sign * load})
    disp = np.full(len(angles), np.nan)
    loaded = []
    for i, (a, u) in enumerate(zip(angles, unloaded.results)):
        if not u.converged:
            loaded.append(u)
            if progress:
                progress(1)
            continue
        res = solve_with_continuation(knee, np.radians(a), conditions.base_load() + extra, u.q[FREE],
                                      conditions.gravity_vector, options, data=data)
        loaded.append(res)
        if res.converged:
            disp[i] = displacement(spec, res, u)
        if progress:
            progress(1)
    return LaxityResult(spec, float(load), angles, disp, loaded, unloaded.results, conditions)
