"""The public Python API (knee3d.api, docs/api.md): its examples run, inputs are refused before any work,
results are named with the CSV's values and signs, tables round-trip, and results say whether they are
valid beside whether they converged (knee3d.limits)."""

import math
import re
from pathlib import Path

import numpy as np
import pytest

import knee3d
from knee3d.cli import main
from knee3d.experiments.columns import isometric_columns, state_columns
from knee3d.limits import TIBIAL_LOAD_LIMITS, load_reasons

DOCS = Path(__file__).resolve().parents[1] / "docs" / "api.md"


def _same(a: dict, b: dict) -> bool:
    """Equal rows, NaN equal to NaN."""
    def eq(x, y):
        return (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y)) or x == y
    return list(a) == list(b) and all(eq(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def iso():
    return knee3d.load_isometric_knee()


@pytest.fixture(scope="module")
def extension(iso):
    return knee3d.solve(iso, "extension", 45)


def test_docs_examples_run(tmp_path, monkeypatch, capsys):
    """Every ```python block of docs/api.md, in order, in one namespace (as a reader would paste them)."""
    blocks = re.findall(r"```python\n(.*?)```", DOCS.read_text(), re.S)
    assert len(blocks) >= 5
    monkeypatch.chdir(tmp_path)
    namespace = {}
    for i, code in enumerate(blocks):
        exec(compile(code, f"docs/api.md block {i + 1}", "exec"), namespace)
    out = capsys.readouterr().out
    assert "did you pass degrees?" in out and "beyond 2000 N" in out and "0-100 deg" in out
    assert (tmp_path / "passive.csv").exists()


def test_public_names_are_exported():
    for name in knee3d.__all__:
        assert hasattr(knee3d, name), name
    assert set(knee3d.TASK_NAMES) == {"passive", *knee3d.LAXITY_TESTS, "extension", "flexion"}


# ----------------------------------------------------------------------------------------------
# refused before any work

def test_radians_entry_points_refuse_angles_outside_the_range(knee, iso):
    with pytest.raises(knee3d.Knee3dError, match=r"flexion 30 rad is outside 0-2.09 rad \(0-120 deg\).*did you pass degrees"):
        knee3d.solve_equilibrium(knee, 30, knee3d.TibialLoad(compression_N=20))
    with pytest.raises(knee3d.Knee3dError, match=r"flexion -1 rad is outside 0-2.09 rad") as exc:
        knee3d.solve_with_continuation(knee, -1.0, knee3d.TibialLoad(compression_N=20))
    assert "degrees" not in str(exc.value)
    with pytest.raises(knee3d.Knee3dError, match=r"2.5 rad is outside"):
        knee3d.solve_equilibrium(knee, 2.5)
    from knee3d.isometric import solve_isometric
    with pytest.raises(knee3d.Knee3dError, match=r"outside 0-1.75 rad \(0-100 deg\) for the isometric knee"):
        solve_isometric(iso, knee3d.IsometricTask("extension"), np.radians(110), np.zeros(15))


def test_degree_entry_points_refuse_angles_outside_the_range(knee, iso):
    with pytest.raises(knee3d.Knee3dError, match=r"130 deg is outside the model's range 0-120 deg"):
        knee3d.solve(knee, "passive", [0, 130])
    with pytest.raises(knee3d.Knee3dError, match=r"110 deg is outside the model's range 0-100 deg"):
        knee3d.solve(iso, "flexion", 110)
    with pytest.raises(knee3d.Knee3dError, match="needs a knee with muscles"):
        knee3d.solve(knee, "extension", 30)
    with pytest.raises(knee3d.Knee3dError, match="unknown task"):
        knee3d.solve(knee, "drawer", 30)
    with pytest.raises(knee3d.Knee3dError, match="needs load="):
        knee3d.solve(knee, "varus", 30)
    with pytest.raises(knee3d.Knee3dError, match="sequence of numbers"):
        knee3d.solve(knee, "passive", "30")


@pytest.fixture
def no_solves(monkeypatch):
    """Any Newton solve fails the test: what is refused must be refused before the work."""
    import knee3d.equilibrium

    def forbidden(*args, **kwargs):
        raise AssertionError("a solve ran before the input was refused")

    monkeypatch.setattr(knee3d.equilibrium, "newton", forbidden)


def test_impossible_loads_are_refused_with_the_limit(knee, no_solves):
    for field, lim in TIBIAL_LOAD_LIMITS.items():
        with pytest.raises(knee3d.Knee3dError, match=rf"TibialLoad.{field} = .* beyond {lim.refused_above:g}"):
            knee3d.TibialLoad(**{field: 1.01 * lim.refused_above})
        with pytest.raises(knee3d.Knee3dError, match=rf"TibialLoad.{field}"):
            knee3d.TibialLoad(**{field: -1.01 * lim.refused_above})
    with pytest.raises(knee3d.Knee3dError, match="finite"):
        knee3d.TibialLoad(anterior_force_N=math.nan)
    with pytest.raises(knee3d.Knee3dError, match=r"anterior laxity load = 1e\+06 N is beyond 2000 N"):
        knee3d.laxity(knee, "anterior", 1e6, [30])
    with pytest.raises(knee3d.Knee3dError, match=r"anterior laxity load = 1e\+06 N is beyond 2000 N"):
        knee3d.solve(knee, "anterior", 30, load=1e6)
    with pytest.raises(knee3d.Knee3dError, match=r"internal laxity load = 60 N m is beyond 50 N m"):
        knee3d.solve(knee, "internal", 30, load=60)
    with pytest.raises(knee3d.Knee3dError, match=r"preload = 100000 N is beyond 20000 N"):
        knee3d.PassiveConditions(preload_N=1e5)
    with pytest.raises(knee3d.Knee3dError, match="compressive force >= 0"):
        knee3d.PassiveConditions(preload_N=-5)
    with pytest.raises(knee3d.Knee3dError, match=r"compression_N = 20005 N is beyond"):
        knee3d.solve(knee, "passive", 30, preload_N=10000, load=knee3d.TibialLoad(compression_N=10005))


def test_cli_refuses_impossible_loads_before_solving(tmp_path, capsys, no_solves):
    assert main(["laxity", "--test", "anterior", "--load", "1e6", "--flexion", "30", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "beyond 2000 N" in err
    assert main(["passive", "--preload", "1e5", "--flexion", "30", "--out", str(tmp_path)]) == 1
    assert "preload = 100000 N is beyond 20000 N" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# validity

def test_converged_but_invalid_says_why(knee):
    """10 kN through the extended knee converges with both layers past half their thickness: valid is
    False and the reasons name the depth ratios and the load beyond the data; the CSV row agrees."""
    res = knee3d.solve_equilibrium(knee, 0.0, knee3d.TibialLoad(compression_N=10000))
    assert res.converged and not res.valid
    depth = [r for r in res.validity_reasons if "depth_ratio" in r]
    assert depth and all(float(r.split()[1]) > 0.5 for r in depth)
    assert "load_compression_N 10000 > 4000 (beyond the data)" in res.validity_reasons
    row = state_columns(knee, res)
    assert row["converged"] is True and row["valid"] is False
    assert row["validity_reasons"] == "; ".join(res.validity_reasons)


def test_load_reasons_name_each_component_beyond_the_data():
    assert load_reasons(knee3d.TibialLoad(100.0, 20.0, 10.0, -5.0)) == []
    assert load_reasons(knee3d.TibialLoad(-300.0, -1.0, 0.0, 6.0)) == [
        "load_anterior_force_N -300 < -200 (beyond the data)", "load_compression_N -1 < 0 (beyond the data)",
        "load_internal_moment_Nm 6 > 5 (beyond the data)"]


def test_a_tibial_pose_far_outside_the_fitted_region_is_flagged():
    from knee3d.limits import LIMITS, pose_reasons
    q = np.zeros(12)
    assert pose_reasons(q) == []
    q[0], q[5] = 0.03, np.radians(50)
    assert pose_reasons(q) == ["tibia_ap_mm 30.0 beyond +-25", "tibia_internal_rotation_deg 50.0 beyond +-45"]
    assert LIMITS.tibia_translation_m == 0.025


def test_not_converged_is_not_valid(knee):
    res = knee3d.solve_equilibrium(knee, np.radians(30), knee3d.TibialLoad(compression_N=20),
                                   options=knee3d.SolverOptions(max_iterations=1))
    assert not res.converged and not res.valid


# ----------------------------------------------------------------------------------------------
# named results, the CSV's values and signs

def test_laxity_result_is_named_from_its_row(knee):
    res = knee3d.solve(knee, "anterior", 30, load=100)
    assert isinstance(res, knee3d.TaskResult) and res.converged and res.valid
    ref = knee3d.laxity(knee, "anterior", 100.0, [30])
    assert res.displacement_mm == pytest.approx(ref.displacement[0], rel=1e-12)
    assert ref.converged.tolist() == ref.valid.tolist() == [True]
    assert 2 < res.displacement_mm < 15
    with pytest.raises(knee3d.Knee3dError, match="in mm"):
        res.displacement_deg
    names = knee.ligaments.names
    assert tuple(res.ligament_forces_N) == tuple(names)
    for n in names:
        assert res.ligament_forces_N[n] == res.row[f"lig_{n}_N"]
        assert res.ligament_strains[n] == res.row[f"lig_{n}_strain"]
    assert res.contact_forces_N == {"medial": res.row["tf_medial_N"], "lateral": res.row["tf_lateral_N"]}
    assert res.muscle_forces_N == {} and math.isnan(res.torque_Nm)
    assert res.row["load"] == 100.0 and res.unloaded is not None and res.unloaded.converged
    with pytest.raises(TypeError):
        res.ligament_forces_N["pAC"] = 0.0  # read-only


def test_isometric_result_agrees_with_the_table(iso, extension):
    res = extension
    assert res.converged and res.task == "extension" and res.flexion_deg == 45.0
    row = isometric_columns(iso, res.result)
    assert _same(dict(res.row), row)
    assert res.torque_Nm == row["torque_Nm"] > 0
    # the pad's push against the contraction: positive, the opposite of the state's signed P
    assert res.pad_force_N == row["pad_force_N"] == res.result.pad_force_N > 0
    assert res.result.state.pad_force_N == -res.pad_force_N
    assert tuple(res.muscle_forces_N) == iso.muscle_names
    for i, n in enumerate(iso.muscle_names):
        assert res.muscle_forces_N[n] == res.result.state.muscle_forces[i]
    # the quadriceps insert on the patella: no moment arm about the tibial flexion with the patella held
    for n in ("RF", "VMED", "VINT", "VLAT"):
        assert res.muscle_flexion_moment_arms_mm[n] == 0.0 and res.muscle_activations[n] == 1.0
    assert res.muscle_flexion_moment_arms_mm["BFLH"] > 0
    assert res.patellar_ligament_N > 0 and set(res.patellofemoral_forces_N) == {"medial", "lateral"}
    assert set(res.stabilizer_forces_N) == {"mPFL", "lPFL"}
    assert res.quadriceps_N == pytest.approx(sum(res.muscle_forces_N[n] for n in ("RF", "VMED", "VINT", "VLAT")))


def test_pad_force_is_positive_in_the_flexion_task_too(iso):
    res = knee3d.solve(iso, "flexion", 45)
    assert res.converged and res.torque_Nm > 0
    assert res.pad_force_N > 0 and res.result.state.pad_force_N == res.pad_force_N


def test_a_passive_task_on_an_isometric_knee_uses_its_passive_knee(knee, iso):
    a = knee3d.solve(iso, "passive", 30)
    b = knee3d.solve(knee, "passive", 30)
    assert _same(dict(a.row), dict(b.row)) and a.ligament_forces_N == b.ligament_forces_N


# ----------------------------------------------------------------------------------------------
# tables

def test_csv_round_trip(knee, tmp_path):
    sweep = knee3d.solve(knee, "passive", [0, 30])
    assert isinstance(sweep, knee3d.TaskSweep) and len(sweep) == 2 and sweep.flexion_deg == (0.0, 30.0)
    rows = sweep.rows()
    path = sweep.to_csv(tmp_path / "p.csv")
    back = knee3d.read_csv(path)
    assert [list(r) for r in back] == [list(r) for r in rows]
    for r, b in zip(rows, back):
        for k, v in r.items():
            if isinstance(v, (bool, str)):
                assert b[k] == v and type(b[k]) is type(v), k
            elif math.isnan(v):
                assert math.isnan(b[k]), k
            else:  # the file's 9 significant digits
                assert b[k] == pytest.approx(float(v), rel=1e-8, abs=1e-300), k
    # written again, read again: exactly the same
    again = knee3d.TaskSweep("passive", sweep.flexion_deg, tuple(
        knee3d.TaskResult(r.task, r.flexion_deg, r.converged, r.valid, r.validity_reasons, r.status, r.message, b,
                          r.result) for r, b in zip(sweep, back)))
    again_back = knee3d.read_csv(again.to_csv(tmp_path / "q.csv"))
    assert len(again_back) == 2 and all(_same(x, y) for x, y in zip(again_back, back))
    ref = knee3d.passive_path(knee, [0, 30])
    assert ref.valid.tolist() == [r.valid for r in sweep] and ref.converged.all()
    frame = sweep.to_dataframe()
    assert list(frame.columns) == list(rows[0]) and len(frame) == 2
    assert frame["valid"].tolist() == [True, True]
    with pytest.raises(knee3d.Knee3dError, match="exists; pass overwrite=True"):
        sweep.to_csv(path)
    assert sweep.to_csv(path, overwrite=True) == path
    with pytest.raises(knee3d.Knee3dError, match="is a folder"):
        sweep.to_csv(tmp_path)
    with pytest.raises(knee3d.Knee3dError, match="cannot read"):
        knee3d.read_csv(tmp_path / "missing.csv")
