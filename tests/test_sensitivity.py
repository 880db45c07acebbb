"""Sensitivity studies: parameter spaces, model paths, outputs, the result store, the SALib analysis
and its failure policy, and that a sample is the same equilibrium as a sweep of the perturbed knee."""

import csv
import json
import math

import numpy as np
import pytest

from knee3d.errors import ContactError, Knee3dError, ParameterError
from knee3d.experiments.columns import isometric_columns
from knee3d.experiments.isometric import isometric_sweep
from knee3d.experiments.sensitivity import global_, solve
from knee3d.experiments.sensitivity.outputs import parse_outputs
from knee3d.experiments.sensitivity.runner import StudySpec, run_study
from knee3d.experiments.sensitivity.space import load_space, space_from_dict
from knee3d.experiments.sensitivity.store import ResultStore, check_or_create
from knee3d.isometric import IsometricTask
from knee3d.parameters import LIGAMENT_NAMES

ANGLES = (40.0, 50.0)


@pytest.fixture(scope="module")
def nominal(model):
    return solve.nominal_solution(model, "extension", ANGLES)


def two_parameter_space(model):
    return space_from_dict({"parameters": [
        {"path": "ligaments.pAC.reference_strain", "offset": [-0.02, 0.02]},
        {"name": "cartilage_E", "paths": ["contact.*.youngs_modulus"], "relative": [0.5, 2.0],
         "distribution": "loguniform"}]}, model)


# ----------------------------------------------------------------------------------------------
# parameter spaces

def test_packaged_space_of_the_ligament_contact_study(model):
    space = load_space("ligaments-contact", model)
    assert space.dimension == 26
    assert space.names[:12] == [f"ligaments.{n}.stiffness" for n in LIGAMENT_NAMES]
    assert space.names[12:24] == [f"ligaments.{n}.reference_strain" for n in LIGAMENT_NAMES]
    assert space.names[24:] == ["contact.medial.youngs_modulus", "contact.lateral.youngs_modulus"]
    k = space.parameters[1]
    assert k.nominal == (model.get_value("ligaments.pAC.stiffness"),)
    # relative bounds are factors: the model value at the upper bound is 1.3 x nominal
    assert k.model_values(k.quantile(1.0)) == {"ligaments.pAC.stiffness": pytest.approx(1.3 * k.nominal[0])}
    strain = space.parameters[13]
    assert strain.model_values(strain.quantile(0.0))["ligaments.pAC.reference_strain"] == \
        pytest.approx(strain.nominal[0] - 0.02)
    assert load_space("muscles", model).dimension == 7


def test_tied_parameter_drives_every_path(model):
    space = two_parameter_space(model)
    E = space.parameters[1]
    assert E.paths == ("contact.medial.youngs_modulus", "contact.lateral.youngs_modulus")
    vals = E.model_values(2.0)
    assert vals == {"contact.medial.youngs_modulus": 2 * 5e6, "contact.lateral.youngs_modulus": 2 * 5e6}
    new = model.with_values(space.model_values([0.01, 2.0]))
    assert new.knee.contact["lateral"].youngs_modulus == 1e7
    eps0 = model.get_value("ligaments.pAC.reference_strain")
    assert new.knee.ligament("pAC").reference_strain == pytest.approx(eps0 + 0.01)


def test_quantile_maps(model):
    space = space_from_dict({"parameters": [
        {"path": "ligaments.aAC.stiffness", "bounds": [4000.0, 6000.0]},
        {"path": "ligaments.pAC.stiffness", "relative": [0.5, 2.0], "distribution": "loguniform"},
        {"path": "ligaments.aPC.stiffness", "relative": [0.6, 1.4], "distribution": "normal", "sd": 0.1}]}, model)
    a, b, c = space.parameters
    np.testing.assert_allclose(a.quantile([0, 0.25, 1]), [4000, 4500, 6000])
    np.testing.assert_allclose(b.quantile([0, 0.5, 1]), [0.5, 1.0, 2.0])  # geometric midpoint
    u = np.linspace(0, 1, 101)
    x = c.quantile(u)
    assert x[0] == pytest.approx(0.6) and x[-1] == pytest.approx(1.4) and x[50] == pytest.approx(1.0)
    assert c.quantile(0.8413447) == pytest.approx(1.1, abs=1e-3)  # one SD above the mean (truncation far)
    assert np.all(np.diff(x) > 0)


@pytest.mark.parametrize("entry, message", [
    ({"path": "ligaments.XYZ.stiffness", "relative": [0.8, 1.2]}, "no ligament bundle 'XYZ'"),
    ({"path": "ligaments.aAC.stifness", "relative": [0.8, 1.2]}, "no field 'stifness'"),
    ({"path": "muscles.VLAT.max_force", "relative": [0.8, 1.2]}, "no muscle field 'max_force'"),
    ({"path": "muscles.VLX.max_isometric_force", "relative": [0.8, 1.2]}, "unknown muscle 'VLX'"),
    ({"path": "tendons.VLAT.length", "relative": [0.8, 1.2]}, "unknown parameter root 'tendons'"),
    ({"path": "ligaments.aAC.stiffness", "relative": [1.2, 0.8]}, "need lo < hi"),
    ({"path": "ligaments.aAC.stiffness", "relative": [0.0, 1.2]}, "factors must be positive"),
    ({"path": "ligaments.aAC.stiffness", "bounds": [-100.0, 6000.0]}, "must be positive"),
    ({"path": "ligaments.aAC.reference_strain", "offset": [-2.0, 0.0]}, "gives an invalid model"),
    ({"path": "ligaments.aAC.stiffness", "relative": [0.8]}, "must be a list [lo, hi]"),
    ({"path": "ligaments.aAC.stiffness", "relative": [0.8, "x"]}, "must be a finite number"),
    ({"path": "ligaments.aAC.stiffness"}, "give exactly one of relative"),
    ({"path": "ligaments.aAC.stiffness", "relative": [0.8, 1.2], "offset": [0, 1]}, "give exactly one of relative"),
    ({"path": "ligaments.aAC.femur_point_m", "relative": [0.8, 1.2]}, "3-vector"),
    ({"path": "ligaments.aAC.stiffness", "relative": [0.8, 1.2], "scale": 2}, "unknown key 'scale'"),
    ({"path": "ligaments.aAC.stiffness", "relative": [0.8, 1.2], "distribution": "normal"}, "needs sd"),
    ({"path": "ligaments.aAC.stiffness", "relative": [0.8, 1.2], "distribution": "beta"}, "distribution 'beta'"),
    ({"path": "ligaments.aAC.reference_strain", "offset": [-0.02, 0.02], "distribution": "loguniform"},
     "loguniform needs positive bounds"),
    ({"path": "*.aAC.stiffness", "relative": [0.8, 1.2]}, "cannot be the first part"),
    ({"paths": ["ligaments.aAC.reference_strain", "ligaments.pAC.reference_strain"], "offset": [-0.01, 0.01]},
     "different nominal values"),
])
def test_space_validation_names_the_entry(model, entry, message):
    with pytest.raises(ParameterError) as exc:
        space_from_dict({"parameters": [{"path": "ligaments.LCL.stiffness", "relative": [0.8, 1.2]}, entry]},
                        model, "my-space.toml")
    assert "my-space.toml: parameters[1]" in str(exc.value)
    assert message in str(exc.value)


def test_space_rejects_duplicates_and_empty(model):
    with pytest.raises(ParameterError, match="already varied by parameters\\[0\\]"):
        space_from_dict({"parameters": [{"path": "ligaments.*.stiffness", "relative": [0.8, 1.2]},
                                        {"path": "ligaments.pAC.stiffness", "relative": [0.9, 1.1]}]}, model)
    with pytest.raises(ParameterError, match="no \\[\\[parameters\\]\\]"):
        space_from_dict({"space": {"name": "x"}}, model)
    with pytest.raises(ParameterError, match="no such space file"):
        load_space("no-such-space", model)


def test_model_paths_reach_muscles_and_validate(model):
    new = model.with_value("muscles.VLAT.max_isometric_force", 2000.0)
    assert new.muscles.muscle("VLAT").max_isometric_force == 2000.0
    assert model.muscles.muscle("VLAT").max_isometric_force != 2000.0  # a copy
    deg = model.get_value("muscles.VLAT.pennation_angle_at_optimal_deg")
    assert deg == pytest.approx(math.degrees(model.muscles.muscle("VLAT").pennation_angle_at_optimal))
    assert model.with_value("muscles.hill.passive_force_shape", 4.0).muscles.hill.passive_force_shape == 4.0
    with pytest.raises(ParameterError, match="max_isometric_force"):
        model.with_value("muscles.VLAT.max_isometric_force", -1.0)
    with pytest.raises(ParameterError, match="stiffness"):
        model.with_value("ligaments.aAC.stiffness", 0.0)
    assert model.with_value("plateaus.medial.posterior_slope_deg", 5.0).get_value(
        "plateaus.medial.posterior_slope_deg") == pytest.approx(5.0)
    values = {"ligaments.aAC.stiffness": 5000.0, "contact.lateral.youngs_modulus": 7e6,
              "muscles.RF.tendon_slack_length": 0.35, "ligaments.pAC.reference_strain": 0.01}
    one_by_one = model
    for p, v in values.items():
        one_by_one = one_by_one.with_value(p, v)
    assert model.with_values(values) == one_by_one
    with pytest.raises(ParameterError, match="ligaments.pAC.reference_strain"):
        model.with_values({"ligaments.aAC.stiffness": 5000.0, "ligaments.pAC.reference_strain": 2.0})
    with pytest.raises(ParameterError, match="no ligament bundle 'XYZ'"):
        model.with_values({"ligaments.XYZ.stiffness": 5000.0})


def test_model_paths_reach_the_patellofemoral_joint(model):
    """Stabilizer stiffness and reference strain and the patellar ligament's length are addressable,
    copied, validated like the file loader does, and expand from '*'; the built knee uses them."""
    from knee3d.experiments.sensitivity.space import space_from_dict
    new = model.with_value("patellofemoral.stabilizers.lPFL.stiffness", 2000.0)
    assert new.get_value("patellofemoral.stabilizers.lPFL.stiffness") == 2000.0
    assert model.get_value("patellofemoral.stabilizers.lPFL.stiffness") != 2000.0  # a copy
    L = model.get_value("patellofemoral.patellar_ligament.length_zero_pose_m")
    assert new.with_value("patellofemoral.patellar_ligament.length_zero_pose_m", 1.02 * L).build().pl_length == \
        pytest.approx(1.02 * L)
    assert new.build().stabilizers.stiffness[1] == 2000.0
    for path, value, message in (("patellofemoral.stabilizers.lPFL.stiffness", -1.0, "must be > 0"),
                                 ("patellofemoral.stabilizers.mPFL.reference_strain", -1.5, "must exceed -1"),
                                 ("patellofemoral.stabilizers.xPFL.stiffness", 1.0, "unknown stabilizer 'xPFL'"),
                                 ("patellofemoral.patellar_ligament.slack", 1.0, "no patellar-ligament field"),
                                 ("patellofemoral.groove.medial", 1.0, "patellofemoral paths are")):
        with pytest.raises(ParameterError, match=message):
            model.with_value(path, value)
    space = space_from_dict({"parameters": [{"path": "patellofemoral.stabilizers.*.stiffness",
                                             "relative": [0.5, 2.0]}]}, model)
    assert space.names == ["patellofemoral.stabilizers.mPFL.stiffness", "patellofemoral.stabilizers.lPFL.stiffness"]


# ----------------------------------------------------------------------------------------------
# outputs

def test_output_specs(nominal):
    cols = nominal.output_columns
    outs = parse_outputs("max(lig_pAC_N), torque_Nm@50, tf_total_N", ANGLES, cols)
    assert [o.name for o in outs] == ["max(lig_pAC_N)", "torque_Nm@50", "tf_total_N@40", "tf_total_N@50"]
    table = np.array([[1.0, 3.0], [2.0, np.nan]])
    np.testing.assert_array_equal(outs[0].evaluate(table), [3.0, np.nan])  # a failed angle is not skipped
    np.testing.assert_array_equal(outs[1].evaluate(table), [3.0, np.nan])
    assert "residual_norm" not in cols and "converged" not in cols and "torque_Nm" in cols
    for bad, msg in (("max(lig_XYZ_N)", "no sweep column 'lig_XYZ_N'"),
                     ("torque_Nm@60", "not one of the study's angles"),
                     ("sum(torque_Nm)", "use COLUMN@ANGLE"), ("torque_Nm@50,torque_Nm@50", "twice")):
        with pytest.raises(Knee3dError, match=msg.replace("(", "\\(").replace(")", "\\)")):
            parse_outputs(bad, ANGLES, cols)


# ----------------------------------------------------------------------------------------------
# analysis

def test_morris_of_a_linear_function_recovers_its_coefficients(model):
    """EE of y = sum a_j u_j is a_j exactly, so mu* = |a_j| and sigma = 0."""
    space = two_parameter_space(model)
    U = global_.design(space, "morris", 6, seed=3)
    a = np.array([3.0, -1.5])
    rows = global_.analyze(space, "morris", U, {"y": U @ a})
    np.testing.assert_allclose([r["mu_star"] for r in rows], np.abs(a), rtol=1e-12)
    np.testing.assert_allclose([r["mu"] for r in rows], a, rtol=1e-12)
    np.testing.assert_allclose([r["sigma"] for r in rows], 0.0, atol=1e-12)


def test_sobol_of_an_additive_function(model):
    """y = a1 u1 + a2 u2 with uniform u: S1 = ST = a_j^2 / sum a^2."""
    space = two_parameter_space(model)
    U = global_.design(space, "sobol", 512, seed=1)
    a = np.array([2.0, 1.0])
    rows = global_.analyze(space, "sobol", U, {"y": U @ a}, seed=1)
    expect = a ** 2 / np.sum(a ** 2)
    for r, e in zip(rows, expect):
        assert r["S1"] == pytest.approx(e, abs=0.05) and r["ST"] == pytest.approx(e, abs=0.05)
    with pytest.raises(Knee3dError, match="power of 2"):
        global_.design(space, "sobol", 100)
    # the bootstrap intervals are reproducible, also with the default seed 0
    y = {"y": U @ a + np.sin(5 * U[:, 0]) * U[:, 1]}
    first, again = (global_.analyze(space, "sobol", U, y) for _ in range(2))
    assert [r["S1_conf"] for r in first] == [r["S1_conf"] for r in again]
    assert [r["ST_conf"] for r in first] == [r["ST_conf"] for r in again]


def test_failed_samples_refused_or_their_groups_dropped(model):
    space = two_parameter_space(model)
    U = global_.design(space, "morris", 5, seed=0)
    y = U @ np.array([1.0, 2.0]) + U[:, 0] * U[:, 1]
    y_bad = y.copy()
    y_bad[4] = np.nan  # second trajectory (rows 3-5)
    refused = global_.analyze(space, "morris", U, {"y": y_bad})
    assert all(np.isnan(r["mu_star"]) for r in refused)
    assert "not analysed: 1 failed sample(s) (4)" in refused[0]["status"]
    dropped = global_.analyze(space, "morris", U, {"y": y_bad}, on_failure="drop")
    keep = np.r_[0:3, 6:15]
    direct = global_.analyze(space, "morris", U[keep], {"y": y[keep]})
    np.testing.assert_allclose([r["mu_star"] for r in dropped], [r["mu_star"] for r in direct], rtol=1e-12)
    assert dropped[0]["groups_used"] == 4 and "without 1 of 5 trajectories" in dropped[0]["status"]


# ----------------------------------------------------------------------------------------------
# samples, store, runner (serial)

def test_a_sample_is_the_equilibrium_of_a_sweep_of_the_perturbed_knee(model, nominal):
    values = {"ligaments.pAC.stiffness": 1.25 * model.get_value("ligaments.pAC.stiffness"),
              "ligaments.pAC.reference_strain": model.get_value("ligaments.pAC.reference_strain") + 0.015,
              "contact.lateral.youngs_modulus": 8e6}
    ctx = solve.StudyContext("test", model, nominal)
    rows = solve.solve_sample(ctx, 0, values)
    knee = model.with_values(values).build()
    sweep = isometric_sweep(knee, IsometricTask("extension"), ANGLES)
    for r, res in zip(rows, sweep.results):
        assert r["converged"] and res.converged
        ref = isometric_columns(knee, res)
        for c in ("torque_Nm", "lig_pAC_N", "tf_medial_N", "tf_lateral_N", "pf_total_N", "patellar_ligament_N"):
            assert r[c] == pytest.approx(ref[c], rel=1e-6, abs=1e-6), c
        assert r["lig_pAC_N"] != pytest.approx(nominal.rows[ANGLES.index(r["flexion_deg"])]["lig_pAC_N"], rel=1e-3)


def test_store_drops_torn_lines_and_incomplete_samples(tmp_path):
    store = ResultStore(tmp_path, ["torque_Nm"], n_angles=2)
    assert store.load() == {}
    rows = [{"sample": s, "flexion_deg": a, "converged": True, "status": "converged", "start": "direct",
             "message": "a, b", "patella_unloaded": False, "solve_time_s": 0.1, "torque_Nm": 1.0 / 3 + s}
            for s in (0, 1) for a in (40.0, 50.0)]
    store.append(rows)
    store.append([dict(rows[1], sample=2)])  # sample 2 incomplete (one angle of two)
    with store.path.open("a") as fh:
        fh.write("3,40.0,true,conv")  # torn last line
    again = ResultStore(tmp_path, ["torque_Nm"], n_angles=2)
    done = again.load()
    assert sorted(done) == [0, 1] and again.discarded == 1
    assert done[1][0]["torque_Nm"] == 1.0 / 3 + 1  # exact round trip
    assert done[0][0]["message"] == "a, b"
    assert len(list(csv.DictReader(store.path.open()))) == 4  # the file was cleaned


def test_study_key_mismatch_is_an_error(tmp_path):
    assert check_or_create(tmp_path, "k1", {"samples": 4, "task": "extension"}) is False
    assert check_or_create(tmp_path, "k1", {"samples": 4, "task": "extension"}) is True
    with pytest.raises(Knee3dError, match="differs in: samples.*Nothing was reused or overwritten"):
        check_or_create(tmp_path, "k2", {"samples": 8, "task": "extension"})
    assert json.loads((tmp_path / "study.json").read_text())["key"] == "k1"


def test_serial_study_records_failures_and_resumes(model, nominal, tmp_path, monkeypatch):
    space = two_parameter_space(model)
    spec = StudySpec("morris", "extension", ANGLES, samples=2)
    real = solve._solve_newton

    def flaky(m, values, ctx, i):
        if values["contact.medial.youngs_modulus"] == run_values[3]["contact.medial.youngs_modulus"] and i == 1:
            raise ContactError("medial tibiofemoral contact point not found (test)")
        return real(m, values, ctx, i)

    U = global_.design(space, "morris", 2, seed=0)
    run_values = [space.model_values(r) for r in space.x_from_unit(U)]
    assert len({v["contact.medial.youngs_modulus"] for v in run_values}) > 1
    monkeypatch.setattr(solve, "_solve_newton", flaky)

    class Stop(Exception):
        pass

    def stop_after_two(run):
        if run.computed == 2:
            raise Stop

    with pytest.raises(Stop):
        run_study(model, space, spec, tmp_path, nominal=nominal, progress=False, on_batch=stop_after_two)
    assert len(list(csv.DictReader((tmp_path / "results.csv").open()))) == 4
    run = run_study(model, space, spec, tmp_path, nominal=nominal, progress=False)
    assert run.reused == 2 and run.computed == 4
    E3 = run_values[3]["contact.medial.youngs_modulus"]
    bad = [s for s, v in enumerate(run_values) if v["contact.medial.youngs_modulus"] == E3]
    assert run.failed_samples == bad
    rows = {(int(r["sample"]), float(r["flexion_deg"])): r for r in csv.DictReader((tmp_path / "results.csv").open())}
    assert len(rows) == 12
    assert rows[(3, 50.0)]["status"] == "error" and "contact point not found" in rows[(3, 50.0)]["message"]
    assert rows[(3, 40.0)]["converged"] == "true"
    y = run.outputs(parse_outputs("torque_Nm@40,torque_Nm@50", ANGLES, nominal.output_columns))
    assert np.isfinite(y["torque_Nm@40"]).all() and np.isnan(y["torque_Nm@50"][bad]).all()
    res = global_.analyze(space, "morris", run.unit, y)
    assert res[0]["status"] == "ok" and str(bad[0]) in res[2]["status"]
    again = run_study(model, space, spec, tmp_path, nominal=nominal, progress=False)
    assert again.computed == 0 and again.failed_samples == bad  # failed rows are kept, not re-solved
    with pytest.raises(Knee3dError, match="differs in: samples"):
        run_study(model, space, StudySpec("morris", "extension", ANGLES, samples=3), tmp_path, nominal=nominal,
                  progress=False)


def test_resume_keeps_the_stored_design(model, nominal, tmp_path, monkeypatch):
    """If the same seed were to give another design (another SALib), the finished rows still belong to
    the design on disk, so that design is the one completed."""
    space = two_parameter_space(model)
    spec = StudySpec("morris", "extension", ANGLES, samples=2)

    class Stop(Exception):
        pass

    def stop(run):
        raise Stop

    with pytest.raises(Stop):
        run_study(model, space, spec, tmp_path, nominal=nominal, progress=False, on_batch=stop)
    first = global_.design(space, "morris", 2, seed=0)
    real = global_.design
    monkeypatch.setattr(global_, "design", lambda *a, **k: 1.0 - real(*a, **k))
    run = run_study(model, space, spec, tmp_path, nominal=nominal, progress=False)
    np.testing.assert_array_equal(run.unit, first)
    assert any("read from design.csv" in n for n in run.notes) and run.reused == 1 and run.computed == 5
