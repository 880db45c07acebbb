"""Safety net (issue 11, item 6): path derivatives per path at the tolerance they actually achieve.

``tests/test_muscles.py`` checks dL/dq of all muscles together to 1e-7 m absolute and d2L/dq2 to 2e-5
absolute (about 1e-5..1e-6 of the entries); measured against central differences the analytic
derivatives agree to about 1e-9 of each path's largest entry. Here, per muscle, per ligament bundle and
per patellar stabilizer, at poses where every wrap (the quadriceps' cylinders, the gastrocnemii's and
gracilis' ellipsoids, the MCL's ellipsoids, the capsule's cylinder) is in contact at least once, with
two step sizes, |analytic - FD| / max |analytic row| <= 1e-8 for dL/dq and for d2L/dq2.

Measured (worst per set, this machine): muscles 7e-10 / 2.8e-9 (dL, d2L at h = 1e-6; the largest on
the cylinder-wrapped VINT, truncation) and 7e-10 / 1.1e-9 (h = 1e-7; round-off and the wrap solvers'
tolerances); ligaments 7e-10 / 3.9e-9 (h = 1e-6) and 2e-10 / 3.8e-9 (h = 1e-7), the largest d2L on the
ellipsoid-wrapped pMC at 90 deg, the same at both steps (a systematic 4e-9, not truncation).
"""

import math

import numpy as np
import pytest

from knee3d.equilibrium import PassiveKnee, TibialLoad, solve_equilibrium
from knee3d.isometric import IsometricKnee
from knee3d.muscle_parameters import load_muscle_set
from knee3d.parameters import load_parameters
from knee3d.patellofemoral import load_patellofemoral

STEPS = (1e-6, 1e-7)
TOL = 1e-8


def _pf_default(beta):
    """The patella at Lenhart's default offset (0.053, 0.005, 0.004) m carried round by its flexion beta."""
    c, s = math.cos(beta), math.sin(beta)
    return np.array([0.053 * c + 0.005 * s, -0.053 * s + 0.005 * c, 0.004])


def muscle_poses():
    rng = np.random.default_rng(7)
    out = []
    for knee_deg in (5.0, 45.0, 95.0):
        q = np.zeros(12)
        q[3] = math.radians(knee_deg)
        q[0:3] = rng.normal(scale=2e-3, size=3)
        q[4:6] = rng.normal(scale=0.05, size=2)
        q[9] = 0.7 * q[3]
        q[6:9] = _pf_default(q[9]) + rng.normal(scale=2e-3, size=3)
        q[10:12] = rng.normal(scale=0.05, size=2)
        out.append(q)
    q = np.zeros(12)  # patella posterior-distal: every quadriceps head wraps over its KnExt cylinder
    q[3], q[9] = 1.0, math.radians(30)
    q[6:9] = (0.03, -0.03, 0.004)
    out.append(q)
    return out


def _workspace(paths):
    """One set of wrap buffers and warm starts for a run of evaluations where the path set has them (the
    model/data split of issue 11; without one each call solves its wraps cold); nothing before it."""
    return {"workspace": paths.workspace()} if hasattr(paths, "workspace") else {}


def _fd(paths, kin, q, h, columns):
    """Central differences of L and dL/dq over the given q columns."""
    n = len(paths.names)
    kw = _workspace(paths)
    dL = np.zeros((n, 12))
    d2L = np.zeros((n, 12, 12))
    for j in columns:
        e = np.zeros(12)
        e[j] = h
        ep, em = paths.evaluate(kin.compute(q + e), **kw), paths.evaluate(kin.compute(q - e), **kw)
        dL[:, j] = (ep.length - em.length) / (2 * h)
        d2L[:, :, j] = (ep.jacobian - em.jacobian) / (2 * h)
    return dL, d2L


def _errors(ev, fd, columns):
    """Per path: (dL error, d2L error) relative to the path's largest analytic entry."""
    dL, d2L = fd
    c = np.asarray(columns)
    e1 = np.abs(ev.jacobian[:, c] - dL[:, c]).max(axis=1) / np.abs(ev.jacobian).max(axis=1)
    e2 = np.abs(ev.hessian[:, :, c] - d2L[:, :, c]).max(axis=(1, 2)) / np.abs(ev.hessian).max(axis=(1, 2))
    return e1, e2


@pytest.fixture(scope="module")
def iso_knee():
    return IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())


@pytest.fixture(scope="module")
def muscle_errors(iso_knee):
    """{muscle: [(pose, h, dL error, d2L error, wrapped)]} and the wrap flags over the poses."""
    paths, kin = iso_knee.paths, iso_knee.kinematics
    out = {n: [] for n in paths.names}
    for k, q in enumerate(muscle_poses()):
        ev = paths.evaluate(kin.compute(q))
        # the Hessian is symmetric (exactly, up to round-off)
        np.testing.assert_allclose(ev.hessian, np.swapaxes(ev.hessian, 1, 2), rtol=0,
                                   atol=1e-12 * np.abs(ev.hessian).max())
        for h in STEPS:
            e1, e2 = _errors(ev, _fd(paths, kin, q, h, range(12)), range(12))
            for i, n in enumerate(paths.names):
                out[n].append((k, h, e1[i], e2[i], bool(ev.wrap_active[i])))
    return out


def test_every_muscle_wrap_is_exercised(muscle_errors):
    for name in ("RF", "VMED", "VINT", "VLAT", "GASLAT", "GASMED", "GRA"):
        assert any(w for *_, w in muscle_errors[name]), name


@pytest.mark.parametrize("name", list(load_muscle_set().names))
def test_muscle_path_derivatives_per_muscle(muscle_errors, name):
    for pose, h, e1, e2, wrapped in muscle_errors[name]:
        assert e1 <= TOL, (name, pose, h, "dL/dq", e1, wrapped)
        assert e2 <= TOL, (name, pose, h, "d2L/dq2", e2, wrapped)


@pytest.fixture(scope="module")
def ligament_errors():
    """Ligament bundles at the passive path (0-120 deg, adduction and rotation perturbed) and the
    patellar stabilizers at the muscle poses."""
    knee = PassiveKnee(load_parameters())
    paths, kin = knee.ligaments.paths, knee.kinematics
    rng = np.random.default_rng(2)
    out = {n: [] for n in paths.names}
    for deg in (0.0, 30.0, 60.0, 90.0, 120.0):
        r = solve_equilibrium(knee, math.radians(deg), TibialLoad(compression_N=20.0))
        assert r.converged
        q = r.q.copy()
        q[4:6] += rng.normal(scale=0.05, size=2)
        ev = paths.evaluate(kin.compute(q))
        for h in STEPS:
            e1, e2 = _errors(ev, _fd(paths, kin, q, h, range(6)), range(6))
            for i, n in enumerate(paths.names):
                out[n].append((deg, h, e1[i], e2[i], bool(ev.wrap_active[i])))
    iso = IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())
    st_paths = iso.stabilizers.paths
    for n in st_paths.names:
        out[n] = []
    for k, q in enumerate(muscle_poses()):
        ev = st_paths.evaluate(iso.kinematics.compute(q))
        for h in STEPS:
            e1, e2 = _errors(ev, _fd(st_paths, iso.kinematics, q, h, range(6, 12)), range(6, 12))
            for i, n in enumerate(st_paths.names):
                out[n].append((k, h, e1[i], e2[i], False))
    return out


LIGAMENTS = list(load_parameters().ligament_names) + ["mPFL", "lPFL"]


def test_every_ligament_wrap_is_exercised(ligament_errors):
    for name in ("aMC", "cMC", "pMC", "pCM", "mCAP", "lCAP"):
        assert any(w for *_, w in ligament_errors[name]), name


@pytest.mark.parametrize("name", LIGAMENTS)
def test_ligament_path_derivatives_per_bundle(ligament_errors, name):
    assert ligament_errors[name]
    for pose, h, e1, e2, wrapped in ligament_errors[name]:
        assert e1 <= TOL, (name, pose, h, "dL/dq", e1, wrapped)
        assert e2 <= TOL, (name, pose, h, "d2L/dq2", e2, wrapped)
