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
