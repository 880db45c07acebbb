"""Ligament bundles: the Blankevoort law, paths (straight and wrapped), energy consistency."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from knee3d.equilibrium import PassiveKnee
from knee3d.kinematics import NQ
from knee3d.ligaments import LigamentSet, blankevoort_energy, blankevoort_force
from conftest import central_difference

WRAPPED = ("aMC", "cMC", "pMC", "aCM", "pCM", "mCAP", "lCAP")  # the bundles whose strands the source wraps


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


def test_the_source_wraps_are_the_packaged_knees(params):
    assert {l.name for l in params.ligaments if l.wrap} == set(WRAPPED)
    assert {params.ligament(n).wrap for n in ("aMC", "cMC", "pMC", "aCM")} == {"Med_Lig_r"}
    assert params.ligament("pCM").wrap == "Med_LigP_r"
    assert {params.ligament(n).wrap for n in ("mCAP", "lCAP")} == {"Capsule_r"}


def test_reference_strain_at_reference_pose(knee, params):
    st = knee.ligaments.evaluate(knee.kinematics.compute(np.zeros(NQ)))
    np.testing.assert_allclose(st.strains, [l.reference_strain for l in params.ligaments], atol=1e-12)


def test_straight_bundle_length_is_the_attachment_distance(params):
    """A bundle without a wrap: L = |x_tibia - x_femur| with x_tibia = R p + t (closed form)."""
    straight = dataclasses.replace(params, ligaments=tuple(dataclasses.replace(l, wrap="") for l in params.ligaments))
    knee = PassiveKnee(straight)
    q = np.zeros(NQ)
    q[:6] = [0.002, -0.003, 0.001, 0.9, 0.05, 0.2]
    kin = knee.kinematics.compute(q)
    st = knee.ligaments.evaluate(kin)
    R, t = kin.tibia.rotation, kin.tibia.translation
    for l, L in zip(straight.ligaments, st.lengths):
        assert L == pytest.approx(np.linalg.norm(R @ np.array(l.tibia_point_m) + t - np.array(l.femur_point_m)),
                                  rel=1e-13)


def test_a_wrapped_bundle_is_longer_than_its_chord_where_it_wraps(knee, params):
    """Over the passive range the wrapped path is never shorter than the straight line, and each
    wrapped bundle but aCM is in contact with its surface somewhere in 0-120 deg. aCM (deep MCL,
    the mean of the MCLd strands) is not: its femoral attachment sits near the flexion axis, so its
    chord hardly moves with flexion and passes just outside Med_Lig_r on the -z side. That is checked
    here independently of the wrap code, by sampling the chord in the ellipsoid's frame."""
    from knee3d.paths import rotation_xyz
    straight = PassiveKnee(dataclasses.replace(params, ligaments=tuple(dataclasses.replace(l, wrap="")
                                                                         for l in params.ligaments)))
    idx = [params.ligament_names.index(n) for n in WRAPPED]
    acm = params.ligaments[params.ligament_names.index("aCM")]
    ell = {w.name: w for w in params.wrap_objects}[acm.wrap]
    R_e, c_e, d_e = rotation_xyz(ell.xyz_body_rotation), np.array(ell.translation), np.array(ell.dimensions)
    touched = np.zeros(len(idx), bool)
    for phi in np.radians(np.arange(0, 121, 10)):
        q = np.zeros(NQ)
        q[3] = phi
        kin = knee.kinematics.compute(q, False)
        ev = knee.ligaments.evaluate(kin, False)
        ch = straight.ligaments.evaluate(straight.kinematics.compute(q, False), False)
        assert np.all(ev.lengths >= ch.lengths - 1e-12)
        touched |= ev.path.wrap_active[idx]
        assert not ev.path.wrap_active[[i for i in range(len(params.ligaments)) if i not in idx]].any()
        # aCM's chord in the (tibia-fixed) ellipsoid frame, sampled: outside the surface everywhere
        f_tib = kin.tibia.rotation.T @ (np.array(acm.femur_point_m) - kin.tibia.translation)
        s = np.linspace(0.0, 1.0, 2001)[:, None]
        u = ((1 - s) * f_tib + s * np.array(acm.tibia_point_m) - c_e) @ R_e
        assert np.sum((u / d_e) ** 2, axis=1).min() > 1.0
    assert [n for n, t in zip(WRAPPED, touched) if not t] == ["aCM"]


@given(st.lists(st.floats(-1, 1), min_size=6, max_size=6))
def test_generalized_force_is_minus_energy_gradient(knee, v):
    """tau = -T dL/dq = -dU/dq, and its exact derivative equals finite differences of tau, for the
    wrapped and straight bundles of the packaged knee over the passive range."""
    q = np.zeros(NQ)
    q[:6] = np.array(v) * np.array([0.004, 0.004, 0.004, 0.8, 0.08, 0.2]) + [0, 0, 0, 0.8, 0, 0]

    ws = knee.ligaments.paths.workspace()  # one chain of warm starts, as a solver's evaluations

    def energy(y):
        return knee.ligaments.evaluate(knee.kinematics.compute(y, False), False, workspace=ws).energy

    def tau(y):
        s = knee.ligaments.evaluate(knee.kinematics.compute(y), workspace=ws)
        return s.generalized_force, s.generalized_force_derivative

    t, dt = tau(q)
    grad = central_difference(energy, q, 1e-7)
    np.testing.assert_allclose(t, -grad, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(dt, central_difference(lambda y: tau(y)[0], q, 1e-7), rtol=1e-5, atol=2e-2)


def test_patellar_bundles_move_with_the_patella(params):
    """A femur -> patella bundle (the patellofemoral stabilizers): its generalized force acts on the
    patellar coordinates only and equals -dU/dq there."""
    lig = LigamentSet.from_bundles(["s"], [900.0], [0.02], [[0.03, 0.02, -0.03]], [[-0.005, 0.0, -0.012]], 0.06,
                                   moving_body="patella")
    from knee3d.kinematics import KneeKinematics
    kin = KneeKinematics(1.0, (0, 0, 0))
    q = np.zeros(NQ)
    q[6:12] = [0.05, 0.004, 0.004, 0.6, 0.03, 0.05]
    st_ = lig.evaluate(kin.compute(q))
    assert np.all(st_.generalized_force[:6] == 0.0)
    grad = central_difference(lambda y: lig.evaluate(kin.compute(y, False), False).energy, q, 1e-7)
    np.testing.assert_allclose(st_.generalized_force, -grad, rtol=1e-6, atol=1e-6)
