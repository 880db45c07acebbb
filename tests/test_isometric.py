"""The isometric equilibrium (tibia + massless patella + muscles + pad): exact Jacobian, a converged
maximum extension with its patellar equilibrium and contact complementarity."""

import numpy as np
import pytest

from knee3d.experiments.isometric import _force_guess, _start, solve_first_angle
from knee3d.isometric import FLEXION, IsometricKnee, IsometricTask, N_UNKNOWNS
from knee3d.muscle_parameters import load_muscle_set
from knee3d.patellofemoral import load_patellofemoral
from conftest import central_difference


@pytest.fixture(scope="module")
def iknee(params):
    return IsometricKnee(params, load_muscle_set(), load_patellofemoral())


@pytest.fixture(scope="module")
def extension45(iknee):
    return solve_first_angle(iknee, IsometricTask("extension"), np.radians(45.0))


def test_jacobian_matches_finite_differences(iknee):
    task = IsometricTask("extension")
    phi = np.radians(45.0)
    z = _start(iknee, task, phi)
    act = 0.2 * iknee.task_activation(task, phi)
    z = _force_guess(iknee, z, phi, act)
    _, J, _ = iknee.evaluate(z, phi, act)
    fd = central_difference(lambda y: iknee.evaluate(y, phi, act, derivatives=False)[0], z, 1e-7)
    scale = np.abs(fd).max(axis=1, keepdims=True) + 1e-9
    assert np.all(np.abs(J - fd) / scale < 1e-5)


def test_maximum_extension_converges_with_exact_patellar_equilibrium(iknee, extension45):
    r = extension45
    assert r.converged, r.message
    assert r.tibia_force_residual_N <= 1e-6 and r.tibia_moment_residual_Nm <= 1e-7
    assert r.patella_force_residual_N <= 1e-6 and r.patella_moment_residual_Nm <= 1e-7
    assert r.length_residual_m <= 1e-9 and r.gap_residual_m <= 1e-9
    st = r.state
    # quadriceps fully active and loaded; the patellar ligament and the facets carry their force
    assert np.all(st.activation[:4] == 1.0)
    assert st.muscle_forces[:4].sum() > 1000.0
    assert st.patellar_ligament_N > 500.0
    assert np.all(st.pf_force >= 0.0) and st.pf_force.sum() > 500.0
    # complementarity: a loaded facet touches, none penetrates
    gap = st.patellofemoral.gap
    assert np.all(gap > -1e-9)
    assert np.all(np.abs(gap[st.pf_force > 1.0]) < 1e-9)
    assert r.torque_Nm > 50.0 and st.pad_force_N < 0.0  # the pad holds the shank against extension


def test_torque_is_the_weight_corrected_pad_moment(iknee, extension45):
    """torque = moment of the pad force about the flexion coordinate + that of the limb's weight,
    recomputed here from the pad point and the centre of mass by finite differences of position."""
    r = extension45
    st = r.state
    q = r.q

    def points(qq):
        tib = iknee.kinematics.compute(qq, False).tibia
        return (tib.points_to_world(iknee.pad_point_body[None])[0],
                tib.points_to_world(np.asarray(iknee.params.shank.com_m)[None])[0])

    e = np.zeros_like(q)
    e[FLEXION] = 1e-7
    (p1, c1), (p0, c0) = points(q + e), points(q - e)
    dpad, dcom = (p1 - p0) / 2e-7, (c1 - c0) / 2e-7
    f_pad = st.pad_force_N * st.pad_direction
    f_grav = iknee.params.shank.mass_kg * iknee.gravity
    expected = f_pad @ dpad + f_grav @ dcom
    np.testing.assert_allclose(r.torque_Nm, expected, rtol=1e-6)


def test_passive_muscles_carry_the_activation_lower_bound(params):
    """lenhart2015.osim's minimum_activation (0.01) is the floor of every muscle's activation: the
    antagonists of a task get max(cocontraction, 0.01), the agonists 1."""
    from knee3d.muscle_parameters import base_muscle_file
    knee = IsometricKnee(params, load_muscle_set(base_muscle_file()), load_patellofemoral())
    assert knee.muscle_set.hill.minimum_activation == 0.01
    ext = np.array([n in ("RF", "VMED", "VINT", "VLAT") for n in knee.muscle_names])
    ma = np.where(ext, -0.04, 0.03)  # flexion moment arms: extensors negative, flexors (and TFL) positive
    a = knee.activation(IsometricTask("flexion"), ma)
    assert np.all(a[ext] == 0.01) and np.all(a[~ext] == 1.0)
    a = knee.activation(IsometricTask("extension", cocontraction=0.2), ma)
    assert np.all(a[ext] == 1.0) and np.all(a[~ext] == 0.2)


def test_unknown_task_is_rejected():
    from knee3d.errors import Knee3dError
    with pytest.raises(Knee3dError, match="valid tasks"):
        IsometricTask("squat")
    with pytest.raises(Knee3dError, match="cocontraction"):
        IsometricTask("flexion", cocontraction=2.0)
    assert N_UNKNOWNS == 15


@pytest.mark.parametrize("task", ["extension", "flexion"])
def test_sweep_converges_over_the_range(iknee, task):
    from knee3d.experiments.isometric import isometric_sweep
    angles = [0.0, 30.0, 60.0, 90.0]
    sw = isometric_sweep(iknee, IsometricTask(task), angles)
    for a, r in zip(angles, sw.results):
        assert r.converged, (a, r.message)
        assert r.tibia_force_residual_N <= 1e-6 and r.tibia_moment_residual_Nm <= 1e-7
        assert r.torque_Nm > 20.0
        if not r.patella_unloaded:
            assert r.patella_force_residual_N <= 1e-6 and r.patella_moment_residual_Nm <= 1e-7
        else:
            # only a passive, slack quadriceps leaves the patella unloaded, and then every force on
            # the patella is zero (quadriceps, stabilizers, contacts, patellar ligament): it is in
            # equilibrium exactly, at one of its admissible rest poses
            st = r.state
            assert task == "flexion" and np.all(st.muscle_forces[:4] < 1e-6)
            assert np.all(st.stabilizers.tensions < 1e-6) and np.all(st.pf_force == 0)
            assert st.patellar_ligament_N == 0 and np.all(st.patellofemoral.gap >= -1e-9)


@pytest.mark.parametrize("task", ["extension", "flexion"])
def test_sweeps_are_smooth_at_one_degree(iknee, task):
    """Results vary continuously with flexion: over a 1-deg sweep no neighbouring angles differ by more
    than a bound set by the joint's own fastest genuine transitions (docs/isometric.md, "Smoothness"):
    2 mm of tibial translation, 2.5 deg of tibial or patellar rotation, and for the torque and every
    force 5 % of its largest value (plus 20 N for a force). A solver that hopped between equilibrium
    branches (a wrap round the other side of its surface, a dislocated tibia) breaks these by an order
    of magnitude. The one step excused is where the task's activation itself changes: TFL, whose
    flexion moment arm changes sign, switches role between 28 and 29 deg (its 90 N step is the
    model's rule, not the solver's)."""
    from knee3d.experiments.columns import isometric_columns
    from knee3d.experiments.isometric import isometric_sweep
    angles = np.arange(0.0, 91.0, 1.0)
    sw = isometric_sweep(iknee, IsometricTask(task), angles)
    assert all(r.converged for r in sw.results)
    rows = [isometric_columns(iknee, r) for r in sw.results]
    act = np.array([iknee.task_activation(IsometricTask(task), np.radians(a)) for a in angles])
    switch = np.any(np.diff(act, axis=0) != 0, axis=1)
    assert [(angles[i], [n for n, c in zip(iknee.muscle_names, np.diff(act, axis=0)[i]) if c])
            for i in np.nonzero(switch)[0]] == [(28.0, ["TFL"])]

    def steps(key):
        v = np.array([r[key] for r in rows], float)
        return np.where(switch, 0.0, np.abs(np.diff(v))), np.nanmax(np.abs(v))

    bounds = {"tibia_ap_mm": 2.0, "tibia_pd_mm": 2.0, "tibia_ml_mm": 2.0,
              "tibia_adduction_deg": 2.5, "tibia_internal_rotation_deg": 2.5, "patella_flexion_deg": 2.5,
              "patella_tilt_deg": 2.5, "patella_rotation_deg": 2.5}
    for key, bound in bounds.items():
        d, _ = steps(key)
        assert d.max() <= bound, (key, d.max(), angles[int(np.argmax(d))])
    d, top = steps("torque_Nm")
    assert d.max() <= 0.05 * top, ("torque_Nm", d.max(), top, angles[int(np.argmax(d))])
    forces = [k for k in rows[0] if k.endswith("_N") and k not in ("pad_force_N",)]
    for key in forces:
        d, top = steps(key)
        assert d.max() <= 0.05 * top + 20.0, (key, d.max(), top, angles[int(np.argmax(d))])


@pytest.mark.parametrize("task", ["extension", "flexion"])
def test_sweep_results_do_not_depend_on_the_path(iknee, task):
    """The same angles reached from another start angle and with 5 deg instead of 10 deg steps give
    the same equilibria to the solver's tolerance (the activation is a function of the angle only:
    TFL's role is decided at the angle's reference pose, not at the previous solution)."""
    from knee3d.experiments.isometric import isometric_sweep
    angles = np.arange(0.0, 91.0, 10.0)
    runs = [isometric_sweep(iknee, IsometricTask(task), angles),
            isometric_sweep(iknee, IsometricTask(task), angles, start_deg=20.0),
            isometric_sweep(iknee, IsometricTask(task), np.arange(0.0, 91.0, 5.0), start_deg=70.0)]
    torques = [np.array([r.torque_Nm for r in run.results]) for run in runs]
    torques[2] = torques[2][::2]
    poses = [np.array([r.z[:11] for r in run.results]) for run in runs]
    poses[2] = poses[2][::2]
    assert all(r.converged for run in runs for r in run.results)
    for t, z in zip(torques[1:], poses[1:]):
        np.testing.assert_allclose(t, torques[0], rtol=1e-6)
        np.testing.assert_allclose(z, poses[0], atol=1e-7)  # m and rad


def test_sweep_command_writes_the_documented_columns(tmp_path):
    import csv
    from knee3d.cli import main
    from knee3d.parameters import LIGAMENT_NAMES
    assert main(["sweep", "--task", "extension", "--angles", "40:50:10", "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader((tmp_path / "extension.csv").open()))
    need = ["flexion_deg", "converged", "iterations", "residual_norm", "torque_Nm", "pad_force_N", "tibia_ap_mm",
            "tibia_ml_mm", "tibia_pd_mm", "tibia_adduction_deg", "tibia_internal_rotation_deg", "quadriceps_N",
            "tf_medial_N", "tf_lateral_N", "tf_total_N", "tf_medial_depth_mm", "tf_lateral_depth_mm", "pf_medial_N",
            "pf_lateral_N", "pf_total_N", "patellar_ligament_N"]
    need += [f"mus_{m}_N" for m in ("RF", "VMED", "VINT", "VLAT", "BFSH", "BFLH", "TEN", "MEM", "GASLAT", "GASMED",
                                     "GRA", "SAR", "TFL")]
    need += [f"lig_{n}_N" for n in LIGAMENT_NAMES] + [f"lig_{n}_strain" for n in LIGAMENT_NAMES]
    for k in need:
        assert k in rows[0], k
    assert [r["converged"] for r in rows] == ["true", "true"]


def test_antagonist_homotopy_reaches_the_tasks_equilibrium(params):
    """The homotopy in the antagonists' activation (eps -> 0, the fallback where the plain
    continuation fails) ends at an equilibrium of the task itself, not of a nearby co-contracted
    task: antagonists at zero activation, residuals at the solver's tolerances, and the same
    equilibrium as the plain continuation reaches (Thelen curves with no activation floor and
    lengthened vasti tendons: passive quadriceps near slack, the case the homotopy exists for)."""
    from knee3d.experiments.isometric import _activation_continuation, antagonist_homotopy
    from knee3d.experiments.muscle_calibration import apply_scales
    from knee3d.muscle_parameters import base_muscle_file, load_muscle_set
    from knee3d.patellofemoral import load_patellofemoral
    import dataclasses
    from knee3d.muscle_parameters import HillConstants
    # Thelen curves with no activation floor: the state the homotopy exists for
    base = load_muscle_set(base_muscle_file())
    base = dataclasses.replace(base, hill=HillConstants(), muscles=tuple(
        dataclasses.replace(m, passive_strain_at_one_norm_force=None) for m in base.muscles))
    from knee3d.experiments.muscle_calibration import PARAMETER_NAMES
    scales = {"max_isometric_force_scale_extensors": 2.07, "max_isometric_force_scale_flexors": 0.80,
              "tendon_slack_length_scale_vastus_medialis": 1.3756, "tendon_slack_length_scale_vastus_intermedius": 1.3756,
              "tendon_slack_length_scale_vastus_lateralis": 1.3756, "tendon_slack_length_scale_rectus_femoris": 1.0467}
    hamstrings, gastrocnemii = ("biceps_femoris_short_head", "biceps_femoris_long_head", "semitendinosus",
                                "semimembranosus"), ("gastrocnemius_lateralis", "gastrocnemius_medialis")
    scales.update({f"tendon_slack_length_scale_{g}": 1.0819 for g in hamstrings})
    scales.update({f"tendon_slack_length_scale_{g}": 1.0117 for g in gastrocnemii})
    scales.update({f"tendon_slack_length_scale_{g}": 1.0163 for g in ("gracilis", "sartorius", "tensor_fasciae_latae")})
    x = np.array([scales[n] for n in PARAMETER_NAMES])
    knee = IsometricKnee(params, apply_scales(base, x), load_patellofemoral())
    task, phi = IsometricTask("flexion"), np.radians(45.0)
    from knee3d.equilibrium import SolverOptions
    plain = _activation_continuation(knee, task, phi, SolverOptions(), knee.create_data())
    assert plain.converged
    res = antagonist_homotopy(knee, task, phi)
    assert res is not None and res.converged and res.task == task
    st = res.state
    antagonists = np.array([n in ("RF", "VMED", "VINT", "VLAT") for n in knee.muscle_names])
    assert np.all(st.activation[antagonists] == 0.0) and np.all(st.activation[~antagonists] == 1.0)
    assert res.tibia_force_residual_N <= 1e-6 and res.tibia_moment_residual_Nm <= 1e-7
    assert np.abs(res.z[:11] - plain.z[:11]).max() < 1e-6  # pose (m, rad): the same equilibrium
    assert res.torque_Nm == pytest.approx(plain.torque_Nm, abs=1e-3)


def test_packaged_knee_reproduces_the_human_torque_data(iknee):
    """The torque-angle curves of the packaged knee (muscles calibrated by
    `knee3d calibrate-muscles` to these data). Flexion lies within one SD of the human mean over
    0-90 deg; over both tasks the RMS of the error in SD is below one (the calibration report:
    0.89). Extension is an honest miss the calibration cannot remove without pushing agonists off
    their active range (docs/validation.md, "Torque-angle curves"): within two SD everywhere, too
    strong near extension and too weak in deep flexion (the patellar-ligament / quadriceps ratio
    falls below cadaver values past 60 deg: no tendofemoral contact); it peaks at mid-range flexion
    (not near full extension)."""
    from knee3d.experiments.isometric import isometric_sweep, load_torque_targets
    targets = load_torque_targets()
    angles = np.arange(0.0, 91.0, 10.0)
    errors = []
    for task in ("extension", "flexion"):
        sw = isometric_sweep(iknee, IsometricTask(task), angles)
        assert all(r.converged for r in sw.results)
        torque = np.array([r.torque_Nm for r in sw.results])
        t = targets[task]
        mean = np.interp(angles, t["flexion_deg"], t["mean"])
        sd = np.interp(angles, t["flexion_deg"], t["sd"])
        e = (torque - mean) / sd
        errors.append(e)
        if task == "flexion":
            assert np.all(np.abs(e) <= 1.0), (task, np.round(e, 2))
        else:
            assert np.all(np.abs(e) <= 2.0), (task, np.round(e, 2))
            assert e[1:3].min() > 1.0 and e[5:9].max() < -0.9, np.round(e, 2)  # the documented shape
            assert 30.0 <= angles[np.argmax(torque)] <= 70.0
    assert np.sqrt(np.mean(np.concatenate(errors) ** 2)) < 1.0
