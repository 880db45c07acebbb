"""The ellipsoid wrap's restart (knee3d.wrap_ellipsoid): its positive semi-definiteness rule, now
decided by the O(N) band Cholesky test, is the dense eigenvalue rule; restarts in a sweep give the
same paths as with the dense rule."""

import numpy as np
import pytest

import knee3d.wrap_ellipsoid as we
from knee3d.isometric import IsometricKnee, IsometricTask
from knee3d.muscle_parameters import load_muscle_set
from knee3d.patellofemoral import load_patellofemoral


def _wrapped_hessian():
    """The structured vertex Hessian (Hd, Ho, cr, v) of a path wrapped over an ellipsoid."""
    dims = np.array([0.03, 0.02, 0.025])
    p1, p2 = np.array([0.05, -0.01, 0.004]), np.array([-0.045, 0.012, -0.003])
    k, th, m = we._ellipsoid_restart(p1, p2, dims, 32, None, 0)
    return m["Hd"][0], m["Ho"][0], m["cr"][0], m["v"][0]


def test_structured_psd_is_the_dense_eigenvalue_rule():
    """Shifted copies of a wrap's Hessian H - sigma I with the smallest eigenvalue placed around the
    rule's threshold (-1e-10 max |eigenvalue|): clearly positive definite, semi-definite up to
    round-off (negative, inside the threshold), just outside it, clearly indefinite. Each decision
    equals the dense rule's."""
    Hd, Ho, cr, v = _wrapped_hessian()
    w = np.linalg.eigvalsh(we._dense_hessian(Hd, Ho, cr, v))
    assert w[0] > 0
    rtol = we._PSD_RTOL
    decisions = []
    for target in (1e-3 * w[-1], 0.2 * rtol * w[-1], -0.5 * rtol * w[-1], -2.0 * rtol * w[-1], -1e-3 * w[-1]):
        Hs = Hd.copy()
        Hs[:, 0, 0] -= w[0] - target
        Hs[:, 1, 1] -= w[0] - target
        dense = we._psd(we._dense_hessian(Hs, Ho, cr, v))
        assert we._psd_structured(Hs, Ho, cr, v, rtol) == dense, target
        decisions.append(dense)
    assert decisions == [True, True, True, False, False]


@pytest.mark.parametrize("task", ["extension", "flexion"])
def test_restarts_in_a_sweep_match_the_dense_rule(params, task, monkeypatch):
    """45 -> 35 deg, where the muscles' ellipsoid wraps restart near their straight/wrapped
    transitions (stalled points accepted as semi-definite and refused): every equilibrium equal to
    the one with the dense rule to 1e-12 (m, rad; N relative)."""
    from knee3d.experiments.isometric import isometric_sweep
    knee = IsometricKnee(params, load_muscle_set(), load_patellofemoral())
    angles = [45.0, 44.0, 42.0, 40.0, 38.0, 36.0, 35.0]
    calls = []
    structured = we._psd_structured

    def counting(*args):
        calls.append(structured(*args))
        return calls[-1]

    monkeypatch.setattr(we, "_psd_structured", counting)
    banded = isometric_sweep(knee, IsometricTask(task), angles).results
    assert True in calls and False in calls  # both outcomes exercised
    monkeypatch.setattr(we, "_psd_structured", lambda Hd, Ho, cr, v, rtol: we._psd(we._dense_hessian(Hd, Ho, cr, v)))
    dense = isometric_sweep(knee, IsometricTask(task), angles).results
    for a, b in zip(banded, dense):
        assert a.converged and b.converged
        scale = np.concatenate([np.ones(11), np.full(4, np.abs(b.z[11:]).max())])
        assert np.all(np.abs(a.z - b.z) <= 1e-12 * scale)


def _stalled_pose_paths(params):
    """The muscles' paths at the Lenhart pose of 45 deg (patellar flexion 30 deg, as in
    benchmarks/bench_muscles.py), where the gracilis' wrap over GR_at_condyles_r is just past its
    straight/wrapped transition: its vertex Hessian is singular to round-off."""
    import math

    from knee3d.kinematics import KneeKinematics
    from knee3d.muscles import MusclePaths, lenhart_pose_to_q
    kin = KneeKinematics(params.shank.mass_kg, params.shank.com_m)
    return MusclePaths(load_muscle_set()), kin.compute(lenhart_pose_to_q(math.radians(45.0), math.radians(30.0)))


def test_a_restarts_stalled_point_is_solved_from_its_warm_start(params, monkeypatch):
    """The restart accepts a point stalled at round-off (|dF/dth| < 1e-6, H semi-definite but not
    positive definite: Newton cannot take a step from it); the warm path, on the same rule, accepts
    it from its own warm start at the next evaluation at the same pose: no restart, results equal
    to the first evaluation's to 1e-12 and to the restart's from that warm start. (Before, the warm
    path refused that point and the restart ran at every evaluation.)"""
    from knee3d import paths as P
    ps, st = _stalled_pose_paths(params)
    restarts, accepted = [], []
    restart, fallback = P.PathSet._restart, we._ellipsoid_restart

    def counting(self, ws, state, pts):
        restarts.extend(self._wraps[j][3].name for j in np.flatnonzero(state == P.WRAP_ELLIPSOID_RESTART))
        return restart(self, ws, state, pts)

    def recording(*args):
        k, th, m = fallback(*args)
        Lb, z2 = np.empty((2 * th.shape[0], 4)), np.empty(2 * th.shape[0])
        t_ok, den = we._hessian_factor(m["Hd"][0], m["Ho"][0], m["cr"][0], m["v"][0], Lb, z2)
        accepted.append((np.abs(m["g"]).max(), bool(t_ok and den > 0.0)))
        return k, th, m

    monkeypatch.setattr(P.PathSet, "_restart", counting)
    monkeypatch.setattr(we, "_ellipsoid_restart", recording)
    ws = ps.workspace()
    first = ps.evaluate(st, workspace=ws)  # (no warm start: every wrap restarts)
    j = next(j for j in ps._ell_wraps if ps._wraps[j][3].name == "GR_at_condyles_r")
    assert "GR_at_condyles_r" in restarts
    assert any(g < we._G_ACCEPT_STALLED and not pd for g, pd in accepted)  # a stalled point, H not PD
    warm = ws.snapshot()
    del restarts[:]
    again = ps.evaluate(st, workspace=ws)
    assert restarts == []
    # the stalled wrap's path as the restart left it; every length and moment arm to 1e-12 (the
    # other wraps, restarted cold before, now converge from their warm starts)
    gra = ps.names.index("GRA")
    assert np.abs(again.length - first.length).max() <= 1e-12
    assert np.abs(again.jacobian - first.jacobian).max() <= 1e-12
    assert np.abs(again.hessian[gra] - first.hessian[gra]).max() <= 1e-12 * np.abs(first.hessian[gra]).max()
    # the warm path's solution is the restart's from the same warm start
    wth, wp, wS, wk = warm
    k, th, L, grad, hess, _, _ = we._ellipsoid_fallback(ws.u[j, 0], ws.u[j, 1], ps._wdims[j], ps.ellipsoid_chords,
                                                        wth[j].copy(), int(wk[j]), ps._wside[j])
    assert abs(ws.lw[j] - L) <= 1e-12 and np.abs(ws.gw[j] - grad).max() <= 1e-12
    assert np.abs(ws.hw[j] - hess).max() <= 1e-12 * np.abs(hess).max() and np.abs(ws.wth[j] - th).max() <= 1e-12
    b = ps.buffers(ws)  # the compiled assembly's route (knee3d.paths.paths_into): nothing left for Python
    assert P.paths_into(b, st.stacked(), True) == 0
    assert np.abs(b.L - first.length).max() <= 1e-12
