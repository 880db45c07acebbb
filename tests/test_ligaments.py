import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from knee3d.kinematics import NQ
from knee3d.ligaments import blankevoort_energy, blankevoort_force
from conftest import central_difference


def test_blankevoort_law_closed_form_and_continuity():
    k, et = 5000.0, 0.06
    F, dF = blankevoort_force([-0.01, 0.0, 0.03, 0.06, 0.1], k, et)
    np.testing.assert_allclose(F, [0, 0, k * 0.03**2 / (2 * et), k * et / 2, k * (0.1 - et / 2)])
    # value and slope continuous at the transition strain (Blankevoort: 2 eps_l)
    lo, dlo = blankevoort_force(et - 1e-12, k, et)
    hi, dhi = blankevoort_force(et + 1e-12, k, et)
    np.testing.assert_allclose([lo, dlo], [hi, dhi], rtol=1e-8)
    # OpenSim Blankevoort1991Ligament form with eps_t = 2 eps_l, eps_l = 0.03: k eps^2/(4 eps_l)
    np.testing.assert_allclose(blankevoort_force(0.02, k, 0.06)[0], k * 0.02**2 / (4 * 0.03))


@given(st.floats(-0.05, 0.2))
def test_energy_derivative_is_force(eps):
    k, et, L0 = 4000.0, 0.06, 0.03
    dUdL = (blankevoort_energy(eps + 1e-7, k, et, L0) - blankevoort_energy(eps - 1e-7, k, et, L0)) / (2e-7 * L0)
    np.testing.assert_allclose(dUdL, blankevoort_force(eps, k, et)[0], rtol=1e-5, atol=1e-4)
    _, dF = blankevoort_force(eps, k, et)
    fd = (blankevoort_force(eps + 1e-8, k, et)[0] - blankevoort_force(eps - 1e-8, k, et)[0]) / 2e-8
    np.testing.assert_allclose(dF, fd, rtol=1e-5, atol=1e-3)


def test_reference_strain_at_reference_pose(knee, params):
    st = knee.ligaments.evaluate(knee.kinematics.compute(np.zeros(NQ)).tibia)
    np.testing.assert_allclose(st.strains, [l.reference_strain for l in params.ligaments], atol=1e-12)


@given(st.lists(st.floats(-1, 1), min_size=6, max_size=6))
def test_generalized_force_is_minus_energy_gradient(knee, v):
    q = np.zeros(NQ)
    q[:6] = np.array(v) * np.array([0.004, 0.004, 0.004, 0.8, 0.08, 0.2]) + [0, 0, 0, 0.8, 0, 0]

    def energy(y):
        return knee.ligaments.evaluate(knee.kinematics.compute(y, False).tibia, False).energy

    def tau(y):
        from knee3d.kinematics import wrench_generalized_force
        tib = knee.kinematics.compute(y).tibia
        s = knee.ligaments.evaluate(tib)
        return wrench_generalized_force(tib, s.tibia_points, s.forces_on_tibia, s.dforces_dq)

    t, dt = tau(q)
    grad = central_difference(energy, q, 1e-7)
    np.testing.assert_allclose(t, -grad, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(dt, central_difference(lambda y: tau(y)[0], q, 1e-7), rtol=1e-5, atol=1e-2)
