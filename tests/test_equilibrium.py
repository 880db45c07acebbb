import dataclasses

import numpy as np
import pytest
from scipy.optimize import root

from knee3d.equilibrium import (FREE, SEATED_GRAVITY, PassiveKnee, SolverOptions, TibialLoad, solve_equilibrium,
                                solve_with_continuation)
from knee3d.errors import EquilibriumNotConverged
from conftest import central_difference

PRELOAD = TibialLoad(compression_N=20.0)


@pytest.mark.parametrize("deg", [0.0, 30.0, 60.0, 90.0])
@pytest.mark.parametrize("load, gravity", [(TibialLoad(compression_N=20.0), None),
                                           (TibialLoad(60.0, 30.0, 3.0, -2.0), SEATED_GRAVITY)])
def test_jacobian_matches_finite_differences(knee, deg, load, gravity):
    phi = np.radians(deg)
    x = knee.seated_guess(phi) + np.array([3e-4, -1e-4, 2e-4, 0.02, -0.03])
    _, J, _ = knee.residual(x, phi, load, gravity)
    fd = central_difference(lambda y: knee.residual(y, phi, load, gravity, derivatives=False)[0], x, 1e-8)
    np.testing.assert_allclose(J, fd, atol=1e-6 * np.abs(fd).max())


@pytest.mark.parametrize("deg", [0.0, 45.0, 90.0])
def test_solution_meets_tolerances_and_contact_conditions(knee, deg):
    opts = SolverOptions()
    r = solve_equilibrium(knee, np.radians(deg), PRELOAD)
    assert r.converged, r.message
    assert np.all(np.abs(r.residual[:3]) <= opts.force_tol_N)
    assert np.all(np.abs(r.residual[3:]) <= opts.moment_tol_Nm)
    # recompute independently at the returned pose (the knee's default data: the solve's warm starts);
    # the contact points take one more Newton step from there, which moves the residual by <= 2e-12 N
    # (measured 1.7e-12 at 0 deg) against its 1e-6 N tolerance
    res, _, st = knee.residual(r.q[FREE], np.radians(deg), PRELOAD, derivatives=False)
    np.testing.assert_allclose(res, r.residual, atol=1e-11)
    con = st.contact
    for i, surf in enumerate(knee.contact.femoral_surfaces):
        g = surf.gradient(con.femur_points[i])
        assert np.linalg.norm(np.cross(g / np.linalg.norm(g), con.normals[i])) < 1e-11
    # the compressive preload is carried by the contacts and ligaments: contact force present
    assert con.force.sum() > 10.0


def test_newton_converges_quadratically(knee):
    r = solve_equilibrium(knee, np.radians(30), TibialLoad(80.0, 20.0, 0, 0))
    norms = [rec.residual_norm for rec in r.log if rec.step_kind == "newton" and rec.step_length == 1.0]
    tail = [n for n in norms if n < 1.0]
    assert len(tail) >= 2
    # e_{k+1} <= C e_k^2 once in the quadratic regime
    for a, b in zip(tail[:-1], tail[1:]):
        assert b <= 10.0 * a**2 + 1e-9


@pytest.mark.parametrize("deg", [15.0, 60.0])
def test_agrees_with_scipy_root_from_a_different_start(knee, deg):
    phi = np.radians(deg)
    load = TibialLoad(50.0, 20.0, 2.0, 1.0)
    ours = solve_equilibrium(knee, phi, load)
    assert ours.converged
    start = ours.q[FREE] + np.array([1e-3, -5e-4, 1e-3, 0.02, -0.05])
    scale = np.array([1, 1, 1, 20, 20])  # moments to newtons
    sol = root(lambda y: scale * knee.residual(y, phi, load, derivatives=False)[0], start,
               method="hybr", options={"xtol": 1e-13})
    assert sol.success, sol.message
    np.testing.assert_allclose(sol.x[:3], ours.q[FREE][:3], atol=1e-8)  # m
    np.testing.assert_allclose(sol.x[3:], ours.q[FREE][3:], atol=1e-6)  # rad


def test_result_does_not_depend_on_start(knee):
    phi = np.radians(40)
    a = solve_equilibrium(knee, phi, PRELOAD)
    b = solve_equilibrium(knee, phi, PRELOAD, x0=a.q[FREE] + np.array([-1e-3, 1e-3, -1e-3, 0.05, 0.1]))
    assert a.converged and b.converged
    np.testing.assert_allclose(a.q, b.q, atol=1e-9)


def test_non_convergence_is_reported_not_hidden(knee):
    r = solve_equilibrium(knee, np.radians(30), PRELOAD, options=SolverOptions(max_iterations=1))
    assert not r.converged
    assert r.status == "max_iterations"
    assert "stopped after" in r.message and "residual" in r.message
    assert r.force_residual_N > SolverOptions().force_tol_N
    with pytest.raises(EquilibriumNotConverged) as exc:
        solve_equilibrium(knee, np.radians(30), PRELOAD, options=SolverOptions(max_iterations=1), strict=True)
    assert exc.value.result is not None and not exc.value.result.converged


def test_degenerate_knee_is_detected(params):
    """All bundles slack and no preload: contact alone cannot hold the tibia; the solver must
    say so (singular or no convergence) instead of returning a pose."""
    slack = tuple(dataclasses.replace(l, reference_strain=-0.5) for l in params.ligaments)
    knee = PassiveKnee(dataclasses.replace(params, ligaments=slack))
    r = solve_equilibrium(knee, np.radians(30), TibialLoad())
    assert not r.converged
    assert r.status in ("singular", "line_search_failed", "max_iterations")


def test_continuation_applies_large_loads(knee):
    r = solve_with_continuation(knee, np.radians(30), TibialLoad(300.0, 20.0, 0.0, 0.0))
    assert r.converged, r.message
    assert r.state.ligaments.tensions[:2].sum() > 150.0  # the ACL takes the drawer
