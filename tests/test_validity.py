"""Converged is not valid (knee3d.experiments.validity), restraint shares, and the table labels of the
patellofemoral results (pf_total_N, patellar tilt and rotation)."""

import dataclasses

import numpy as np
import pytest

from knee3d.equilibrium import PassiveKnee, TibialLoad, solve_equilibrium
from knee3d.experiments.columns import isometric_columns, patellar_pose_columns, state_columns
from knee3d.experiments.restraints import restraint_table
from knee3d.experiments.validity import LIMITS, passive_validity, validity_summary


def test_a_normal_passive_state_is_valid(knee):
    res = solve_equilibrium(knee, np.radians(30), TibialLoad(compression_N=20))
    row = state_columns(knee, res)
    assert res.converged and res.valid and res.validity_reasons == ()
    assert row["valid"] is True and row["validity_reasons"] == ""


def test_a_crushing_load_is_flagged_though_it_converges(knee):
    """10 kN through the knee at 0 deg presses the layers past half their thickness (the nonlinear
    layer law stiffens with depth, the linear one would be past it at 5 kN): the solve converges,
    and the row says the result is outside the layer law's range."""
    res = solve_equilibrium(knee, 0.0, TibialLoad(compression_N=10000))
    assert res.converged
    depth = res.state.contact.depth_ratio
    flags = passive_validity(knee, res.state)
    assert depth.max() > LIMITS.layer_depth_ratio
    assert [f for f in flags if "depth_ratio" in f] == [
        f"tf_{s}_depth_ratio {r:.2f} > 0.5" for s, r in zip(("medial", "lateral"), depth) if r > 0.5]
    row = state_columns(knee, res)
    assert row["valid"] is False and "depth_ratio" in row["validity_reasons"]
    assert not res.valid and any("depth_ratio" in r for r in res.validity_reasons)
    assert "tf_" in validity_summary([row])[0]


def test_a_strain_past_failure_is_flagged(params):
    """A bundle 20 % longer than its slack length at the reference pose (17.1 % is the MCL's
    ultimate strain, Quapp & Weiss 1998) is flagged there."""
    p = params.with_value("ligaments.LCL.reference_strain", 0.2)
    knee = PassiveKnee(p)
    st = knee.evaluate(np.zeros(12))
    assert st.ligaments.strains[p.ligament_names.index("LCL")] == pytest.approx(0.2)
    assert "lig_LCL_strain 0.200 > 0.171" in passive_validity(knee, st)


def test_an_agonist_off_its_active_range_is_flagged():
    """Vastus lateralis with its tendon slack length 1.3 x the source's (what an unconstrained torque
    fit once chose): in maximum extension at full extension its fibre is below its active range, and
    the row says so."""
    from knee3d.experiments.isometric import isometric_sweep
    from knee3d.isometric import IsometricKnee, IsometricTask
    from knee3d.muscle_parameters import base_muscle_file, load_muscle_set
    from knee3d.parameters import load_parameters
    from knee3d.patellofemoral import load_patellofemoral
    ms = load_muscle_set(base_muscle_file())
    ms = ms.replace_muscle("VLAT", tendon_slack_length=1.3 * ms.muscle("VLAT").tendon_slack_length)
    knee = IsometricKnee(load_parameters(), ms, load_patellofemoral())
    res = isometric_sweep(knee, IsometricTask("extension"), [0.0], start_deg=30.0).results[0]
    assert res.converged
    row = isometric_columns(knee, res)
    assert "mus_VLAT active force-length" in row["validity_reasons"] and not res.valid
    i = knee.muscle_names.index("VLAT")
    ln = res.state.hill.normalized_fiber_length[i]
    assert ln < 0.4441  # below the Millard active range (0.4441 l0): no active force
    assert knee.hill.active_force_length(ln)[0] < LIMITS.active_force_fraction


def test_restraint_shares_add_up_to_the_load(knee):
    """Each element's restraint (the change of its generalized force along the loaded DOF, varus-
    valgus about the pivot contact) adds up to the applied load, up to the preload's component."""
    for test, load in (("anterior", 100.0), ("valgus", 10.0), ("internal", 5.0)):
        t = restraint_table(knee, test, load, [0.0, 30.0, 90.0])
        np.testing.assert_allclose(np.nansum(t.restraint, axis=1), load, rtol=0.02)
        np.testing.assert_allclose(t.ligament_share_percent().sum(axis=1), 100.0)


def test_patellar_angles_are_named_after_their_axes():
    """tilt = rotation about the patellar long axis y_P, positive lateral (the anterior surface turned
    laterally: -q11); rotation = about the anterior axis x_P (q10)."""
    q = np.zeros(12)
    q[10], q[11] = 0.05, -0.1
    c = patellar_pose_columns(q)
    assert c["patella_tilt_deg"] == pytest.approx(np.degrees(0.1))
    assert c["patella_rotation_deg"] == pytest.approx(np.degrees(0.05))
    # the geometry behind the sign: with q11 < 0 the patella's anterior axis x_P turns lateral (+z)
    from knee3d.kinematics import KneeKinematics
    R = KneeKinematics(1.0, (0, 0, 0)).compute(q, False).patella.rotation
    assert R[2, 0] > 0


def test_pf_total_is_the_resultant_of_the_facet_forces():
    from knee3d.experiments.isometric import isometric_sweep
    from knee3d.isometric import IsometricKnee, IsometricTask
    from knee3d.muscle_parameters import load_muscle_set
    from knee3d.parameters import load_parameters
    from knee3d.patellofemoral import load_patellofemoral
    knee = IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())
    res = isometric_sweep(knee, IsometricTask("extension"), [60.0], start_deg=60.0).results[0]
    row = isometric_columns(knee, res)
    n = res.state.patellofemoral.normals
    lam = res.state.pf_force
    assert row["pf_total_N"] == pytest.approx(np.linalg.norm(lam[0] * n[0] + lam[1] * n[1]), rel=1e-12)
    # the facets are not parallel, so the resultant is less than the sum of the magnitudes
    assert row["pf_total_N"] < row["pf_medial_N"] + row["pf_lateral_N"]
    assert dataclasses.is_dataclass(res.state) is True
