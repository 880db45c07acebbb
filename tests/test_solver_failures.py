"""Safety net (issue 11, item 6): every way a solve can fail is reported as a failure, and the commands
say so in their exit status.

Solvers: the passive Newton (``solve_equilibrium``, ``solve_with_continuation``), the isometric Newton
(``solve_isometric``) and the continuations around them (``passive_path``, ``laxity``,
``isometric_sweep``): an iteration budget that runs out (``max_iterations``), a start at which the
contact cannot be evaluated (``contact_failed``), an equilibrium that is not unique (``singular``: a
knee with flat plateaus and slack ligaments, and the condition limit itself), and a line search that
finds no acceptable step (``line_search_failed``: an Armijo constant no step can satisfy). Each returns
``converged=False``, the status, a message saying where it stopped, and the residual actually found there.
The inner solvers (the Hill equation, both contact-point searches, ``seat_patella``) raise errors naming
what failed when their budgets run out.

Commands (``knee3d.cli.main``): exit status 1 for bad input (before any work), 3 for a run that finished
with angles or a fit that did not converge, for passive, laxity, sweep, reproduce and both calibrations.
Cheap failures: the commands' experiments run with a one-iteration budget (the experiment functions
wrapped with ``SolverOptions(max_iterations=1)``), ``calibrate-ligaments --max-evaluations 1`` on one
target, and ``calibrate-muscles --max-evaluations 1`` without its start grid.
"""

import csv
import dataclasses
import functools
import math
import re

import numpy as np
import pytest

import knee3d.cli as cli
import knee3d.experiments.isometric as exp_isometric
import knee3d.experiments.muscle_calibration as exp_muscles
import knee3d.experiments.passive as exp_passive
from knee3d.cli import main
from knee3d.equilibrium import (FREE, PassiveKnee, SolverOptions, TibialLoad, solve_equilibrium,
                                solve_with_continuation)
from knee3d.errors import ContactError, EquilibriumNotConverged
from knee3d.experiments.isometric import isometric_sweep
from knee3d.experiments.passive import laxity, passive_path
from knee3d.isometric import IsometricKnee, IsometricTask, solve_isometric
from knee3d.muscle_parameters import load_muscle_set
from knee3d.parameters import load_parameters
from knee3d.patellofemoral import load_patellofemoral

PRELOAD = TibialLoad(compression_N=20.0)
ONE_ITERATION = SolverOptions(max_iterations=1)
NO_STEP = SolverOptions(armijo=10.0)  # sufficient decrease f(x + a d) <= f(x) (1 - 20 a) holds for no a > 0
TOL = SolverOptions()


@pytest.fixture(scope="module")
def params():
    return load_parameters()


@pytest.fixture(scope="module")
def knee(params):
    return PassiveKnee(params)


def _honest(knee, r, load=PRELOAD, gravity=None):
    """A failed passive result: not converged, a message saying where it stopped, and the residual it
    reports is the residual at the pose it returns (never a stale or made-up one)."""
    assert not r.converged and r.status != "converged"
    assert r.message and r.message != "converged"
    if np.all(np.isfinite(r.residual)):
        res, _, _ = knee.residual(r.q[FREE], r.flexion_rad, load, gravity, derivatives=False)
        np.testing.assert_allclose(res, r.residual, rtol=1e-11, atol=1e-12)  # (inner solvers' warm starts)
        assert r.residual_norm == pytest.approx(np.linalg.norm(np.where(np.arange(5) >= 3, 20.0, 1.0) * r.residual))


# ------------------------------------------------------------------------------------------------
# the passive Newton

def test_passive_iteration_budget(knee):
    r = solve_equilibrium(knee, math.radians(30), PRELOAD, options=ONE_ITERATION)
    _honest(knee, r)
    assert r.status == "max_iterations" and r.iterations == 1 and len(r.log) == 1
    assert re.search(r"stopped after 1 iterations at max force residual [0-9.e+-]+ N", r.message)
    assert r.force_residual_N > TOL.force_tol_N or r.moment_residual_Nm > TOL.moment_tol_Nm
    with pytest.raises(EquilibriumNotConverged) as exc:
        solve_equilibrium(knee, math.radians(30), PRELOAD, options=ONE_ITERATION, strict=True)
    assert exc.value.result.status == "max_iterations" and "30.00 deg" in str(exc.value)


def test_passive_start_that_crushes_a_layer_is_contact_failed(knee):
    """A start 8 mm into the femur: the Blankevoort layer (6 mm) is crushed there, the contact cannot be
    evaluated, and the solve ends at once saying which compartment."""
    x = solve_equilibrium(knee, math.radians(30), PRELOAD).q[FREE]
    x[1] += 0.008
    r = solve_equilibrium(knee, math.radians(30), PRELOAD, x0=x)
    _honest(knee, r)
    assert r.status == "contact_failed" and r.iterations == 0 and r.state is None
    assert "crushed" in r.message and "tibiofemoral" in r.message
    assert not np.isfinite(r.residual_norm)
    np.testing.assert_array_equal(r.q[FREE], x)  # where it stopped: the start


def _thin_layer_knee(params):
    """A Blankevoort layer of 1 micrometre: no pose of the seated tibia can carry the preload."""
    return PassiveKnee(dataclasses.replace(params, contact={c: dataclasses.replace(v, layer_thickness=1e-6)
                                                            for c, v in params.contact.items()}))


def test_passive_default_start_that_crushes_a_layer_is_reported_not_raised(params):
    """The default (seated) start is evaluated inside the solve's error handling: a crushed layer
    there is a failed solve with the contact's message, not an exception."""
    knee = _thin_layer_knee(params)
    r = solve_equilibrium(knee, math.radians(30), PRELOAD)
    assert not r.converged and r.status == "contact_failed"
    assert "crushed" in r.message and r.state is None


def test_passive_non_unique_equilibrium_is_singular(params):
    """Flat plateaus and slack ligaments: the preload presses the tibia on two parallel planes, and
    nothing resists sliding along them. The residual meets tolerance, the Jacobian is singular, and
    the solve says the equilibrium is not unique instead of returning one of its poses."""
    slack = tuple(dataclasses.replace(l, reference_strain=-0.5) for l in params.ligaments)
    flat = {c: dataclasses.replace(v, posterior_slope=0.0, frontal_slope=0.0) for c, v in params.plateaus.items()}
    knee = PassiveKnee(dataclasses.replace(params, ligaments=slack, plateaus=flat))
    r = solve_equilibrium(knee, math.radians(30), PRELOAD)
    _honest(knee, r)
    assert r.status == "singular" and "not unique" in r.message
    assert r.force_residual_N <= TOL.force_tol_N and r.moment_residual_Nm <= TOL.moment_tol_Nm
    assert r.jacobian_condition > TOL.max_condition
    assert np.all(r.state.ligaments.tensions == 0)


def test_passive_condition_limit_is_enforced(knee):
    r = solve_equilibrium(knee, math.radians(30), PRELOAD, options=SolverOptions(max_condition=1.0))
    _honest(knee, r)
    assert r.status == "singular" and 1.0 < r.jacobian_condition < TOL.max_condition


def test_passive_line_search_failure(knee):
    start = knee.seated_guess(math.radians(30))
    r = solve_equilibrium(knee, math.radians(30), PRELOAD, options=NO_STEP)
    _honest(knee, r)
    assert r.status == "line_search_failed" and r.iterations == 0 and "line search" in r.message
    np.testing.assert_allclose(r.q[FREE], start, rtol=0, atol=1e-15)  # no step was taken (the seated start)


def test_load_continuation_failure_names_the_fraction_reached(knee):
    r = solve_with_continuation(knee, math.radians(30), TibialLoad(300.0, 20.0, 0.0, 0.0), options=ONE_ITERATION)
    assert not r.converged and r.status != "converged"
    assert r.message  # either the unloaded start or an increment failed, and it says so
    r = solve_with_continuation(knee, math.radians(30), TibialLoad(300.0, 20.0, 0.0, 0.0),
                                x0=solve_equilibrium(knee, math.radians(30), PRELOAD).q[FREE],
                                options=SolverOptions(max_iterations=3))
    assert not r.converged and r.message.startswith("load continuation reached")


def test_passive_experiments_report_failed_angles(knee):
    sweep = passive_path(knee, [0.0, 30.0], options=ONE_ITERATION)
    assert [r.converged for r in sweep.results] == [False, False]
    assert all(r.status == "max_iterations" for r in sweep.results)
    lax = laxity(knee, "anterior", 100.0, [0.0, 30.0], options=ONE_ITERATION)
    assert np.all(np.isnan(lax.displacement))
    assert not any(r.converged for r in lax.loaded)


# ------------------------------------------------------------------------------------------------
# the isometric Newton and the sweep

@pytest.fixture(scope="module")
def iso():
    knee = IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())
    seed = isometric_sweep(knee, IsometricTask("extension"), [45.0]).results[0]
    assert seed.converged
    return knee, seed


def _iso_failed(r):
    assert not r.converged and r.status != "converged"
    assert r.message and not r.message.startswith("converged")
    assert "stopped after" in r.message


def test_isometric_iteration_budget(iso):
    knee, s = iso
    z = s.z.copy()
    z[:3] += 1e-3
    z[11:15] *= 1.2
    r = solve_isometric(knee, s.task, s.flexion_rad, z, activation=s.state.activation, options=ONE_ITERATION)
    _iso_failed(r)
    assert r.status == "max_iterations" and r.iterations == 1
    assert r.residual_norm == pytest.approx(np.linalg.norm(knee.scale * r.residual))
    # the residual reported is the residual at the pose returned
    res, _, _ = knee.evaluate(r.z, r.flexion_rad, s.state.activation, derivatives=False)
    np.testing.assert_allclose(res, r.residual, rtol=0, atol=1e-9)
    assert r.residual_norm > 1.0


# the tibia 8 mm into the femur crushes a 6 mm Blankevoort layer; the patella tilted 2 rad about its long
# axis turns the facet normals toward z_F, which no groove normal reaches (the contact search fails from
# every start; a patella flexed far instead sometimes finds a spurious point and iterates)
@pytest.mark.parametrize("what, index, shift", [("tibia 8 mm into the femur", 1, 0.008),
                                                ("patella tilted 2 rad", 10, 2.0)])
def test_isometric_impossible_start_is_contact_failed(iso, what, index, shift):
    knee, s = iso
    z = s.z.copy()
    z[index] += shift
    r = solve_isometric(knee, s.task, s.flexion_rad, z, activation=s.state.activation)
    _iso_failed(r)
    assert r.status == "contact_failed" and r.iterations == 0
    assert re.search(r"tibiofemoral cartilage layer crushed|patellofemoral contact point not found", r.message)
    assert r.state is None and math.isnan(r.torque_Nm) and not np.isfinite(r.residual_norm)  # no guessed state


def test_isometric_line_search_failure_and_condition_limit(iso):
    knee, s = iso
    z = s.z.copy()
    z[:3] += 1e-3
    r = solve_isometric(knee, s.task, s.flexion_rad, z, activation=s.state.activation, options=NO_STEP)
    _iso_failed(r)
    assert r.status == "line_search_failed" and r.iterations == 0
    np.testing.assert_array_equal(r.z, z)
    r = solve_isometric(knee, s.task, s.flexion_rad, s.z, activation=s.state.activation,
                        options=SolverOptions(max_condition=1.0))
    _iso_failed(r)
    assert r.status == "singular" and "not unique" in r.message and r.jacobian_condition > 1.0


def test_isometric_flexion_task_failure_is_not_rescued_by_the_unloaded_mode(iso):
    """In the flexion task (passive quadriceps) a failed solve tries the unloaded-patella mode; with the
    same one-iteration budget that fails too, and the result stays a failure."""
    knee, _ = iso
    task = IsometricTask("flexion")
    seed = isometric_sweep(knee, task, [45.0]).results[0]
    z = seed.z.copy()
    z[:3] += 1e-3
    r = solve_isometric(knee, task, seed.flexion_rad, z, options=ONE_ITERATION)
    _iso_failed(r)
    assert not r.patella_unloaded


@pytest.mark.parametrize("task", ["extension", "flexion"])
def test_sweep_failure_rows(iso, task):
    knee, _ = iso
    sw = isometric_sweep(knee, IsometricTask(task), [30.0, 60.0], options=ONE_ITERATION)
    assert len(sw.results) == 2
    for a, r in zip((30.0, 60.0), sw.results):
        assert not r.converged and r.status != "converged", (a, r.status)
        assert "stopped" in r.message, r.message
        assert r.flexion_rad == pytest.approx(math.radians(a))


# ------------------------------------------------------------------------------------------------
# the inner solvers: Hill equation, contact points, the seated patella

def test_hill_solver_budget_names_the_unconverged_muscles():
    from knee3d.muscles import HillModel, MuscleSolveError
    ms = load_muscle_set()
    hill = HillModel(ms)
    l0 = np.array([m.optimal_fiber_length for m in ms.muscles])
    lts = np.array([m.tendon_slack_length for m in ms.muscles])
    L = lts + l0
    L[0] = 0.9 * lts[0]  # RF slack: nothing to solve
    with pytest.raises(MuscleSolveError, match=r"did not converge for \['VMED'"):
        hill.solve(L, np.ones(13), max_iter=1)
    sol = hill.solve(L, np.ones(13), max_iter=1, strict=False)
    assert sol.converged[0] and not sol.converged[1:4].any()
    assert hill.solve(L, np.ones(13)).converged.all()


def test_contact_point_searches_fail_loudly(params):
    from knee3d.contact import TibiofemoralContact
    from knee3d.patellofemoral import PatellofemoralContact, seat_patella
    tf = TibiofemoralContact(params)
    with pytest.raises(ContactError, match="medial tibiofemoral contact point not found: Newton stopped after 0"):
        tf.find_contact_points(tf.plane_normals_body, max_iter=0)
    assert tf.find_contact_points(tf.plane_normals_body)[2] > 0  # with its budget it finds them
    pf = PatellofemoralContact(load_patellofemoral())
    with pytest.raises(ContactError, match="medial patellofemoral contact point not found for facet normal"):
        pf.find_contact_points(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]))  # no groove normal points along z
    knee = PassiveKnee(params)
    q = np.zeros(12)
    q[3] = 0.5
    with pytest.raises(ContactError, match="seat_patella: no seated patella .* after 1 iterations"):
        seat_patella(pf, knee.kinematics, q, max_iter=1)


# ------------------------------------------------------------------------------------------------
# the commands' exit status

def _with_options(monkeypatch, module, name, options):
    """The experiment function ``module.name`` run with ``options`` wherever the commands look it up."""
    real = getattr(module, name)
    fake = functools.partial(real, options=options)
    monkeypatch.setattr(module, name, fake)
    monkeypatch.setattr(cli, name, fake, raising=False)


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_cli_passive_exit_codes(tmp_path, monkeypatch, capsys):
    assert main(["passive", "--flexion", "a:b", "--out", str(tmp_path / "bad")]) == 1
    assert "knee3d: error: cannot read angles" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    _with_options(monkeypatch, exp_passive, "passive_path", ONE_ITERATION)
    assert main(["passive", "--flexion", "0,30", "--out", str(tmp_path)]) == 3
    assert "not converged at 0, 30 deg" in capsys.readouterr().err
    rows = _rows(tmp_path / "passive.csv")
    assert [r["converged"] for r in rows] == ["false", "false"] and rows[0]["status"] == "max_iterations"


def test_cli_laxity_exit_codes(tmp_path, monkeypatch, capsys):
    assert main(["laxity", "--test", "anterior", "--load", "100", "--flexion", "0:130:130", "--out", str(tmp_path)]) == 1
    assert "outside the model's range" in capsys.readouterr().err
    _with_options(monkeypatch, exp_passive, "passive_path", ONE_ITERATION)
    _with_options(monkeypatch, exp_passive, "laxity", ONE_ITERATION)
    assert main(["laxity", "--test", "anterior", "--load", "100", "--flexion", "30", "--out", str(tmp_path)]) == 3
    assert "not converged at 30 deg" in capsys.readouterr().err
    rows = _rows(tmp_path / "laxity-anterior.csv")
    assert rows[0]["converged"] == "false" and rows[0]["displacement"] == "nan"


def test_cli_sweep_exit_codes(tmp_path, monkeypatch, capsys):
    assert main(["sweep", "--task", "flexion", "--angles", "0:120:60", "--out", str(tmp_path)]) == 1
    assert "isometric sweeps cover 0-100 deg" in capsys.readouterr().err
    assert main(["sweep", "--task", "flexion", "--angles", "30", "--cocontraction", "2", "--out", str(tmp_path)]) == 1
    assert "cocontraction" in capsys.readouterr().err
    assert not (tmp_path / "flexion.csv").exists()
    _with_options(monkeypatch, exp_isometric, "isometric_sweep", ONE_ITERATION)
    assert main(["sweep", "--task", "extension", "--angles", "30,60", "--out", str(tmp_path)]) == 3
    assert "not converged at 30, 60 deg" in capsys.readouterr().err
    rows = _rows(tmp_path / "extension.csv")
    assert [r["converged"] for r in rows] == ["false", "false"]
    assert all(r["status"] != "converged" for r in rows)


def test_cli_reproduce_exit_codes(tmp_path, monkeypatch, capsys):
    assert main(["reproduce", "--angles", "30", "--targets", str(tmp_path / "missing.csv"),
                 "--out", str(tmp_path / "bad")]) == 1
    assert "cannot read torque targets" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    _with_options(monkeypatch, exp_isometric, "isometric_sweep", ONE_ITERATION)
    assert main(["reproduce", "--angles", "30", "--out", str(tmp_path)]) == 3
    assert "not converged at 30, 30 deg" in capsys.readouterr().err
    for task in ("extension", "flexion"):
        assert [r["converged"] for r in _rows(tmp_path / f"{task}.csv")] == ["false"]


def test_cli_calibrate_ligaments_exit_codes(tmp_path, capsys):
    out = tmp_path / "fit.toml"
    assert main(["calibrate-ligaments", "--out", str(out), "--prior-sigma", "0"]) == 1
    assert "--prior-sigma must be > 0" in capsys.readouterr().err
    assert main(["calibrate-ligaments", "--out", str(out), "--tests", "drawer"]) == 1
    assert "unknown laxity test 'drawer'" in capsys.readouterr().err
    assert not out.exists()
    # one target and one evaluation: the least-squares fit stops at its budget, unconverged
    data = tmp_path / "one-target.csv"
    data.write_text("test,flexion_deg,load,load_unit,value_mean,value_sd_or_range,unit,n,source\n"
                    "anterior_tibial_translation_cadaver_pooled_derived,0,100,N,5.0,4-6,mm,,a test target\n")
    assert main(["calibrate-ligaments", "--out", str(out), "--data", str(data), "--tests", "anterior",
                 "--max-evaluations", "1"]) == 3
    assert "maximum number of function evaluations" in capsys.readouterr().out
    assert out.exists()  # the (unconverged) fit is still written, with its report
    assert "function evaluations is exceeded" in out.with_suffix(".report.md").read_text()


def test_cli_calibrate_muscles_exit_codes(tmp_path, monkeypatch, capsys):
    out = tmp_path / "muscles.toml"
    assert main(["calibrate-muscles", "--out", str(out), "--angles", "0:150:50"]) == 1
    assert "outside the model's range" in capsys.readouterr().err
    assert main(["calibrate-muscles", "--out", str(out), "--angles", "30", "--targets", str(tmp_path / "no.csv")]) == 1
    assert "cannot read torque targets" in capsys.readouterr().err
    assert not out.exists()
    # one evaluation, no start grid (the grid alone would cost 36 pairs of sweeps): stops unconverged
    monkeypatch.setattr(exp_muscles, "calibrate_muscles", functools.partial(exp_muscles.calibrate_muscles,
                                                                           start_grid=None))
    assert main(["calibrate-muscles", "--out", str(out), "--angles", "45", "--max-evaluations", "1"]) == 3
    assert "stopped after 1 evaluations" in capsys.readouterr().out
    assert out.exists()


def test_cli_converged_run_exits_zero(tmp_path):
    """The other side of the exit codes: a run where everything converges exits 0."""
    assert main(["passive", "--flexion", "30", "--out", str(tmp_path)]) == 0
    assert _rows(tmp_path / "passive.csv")[0]["converged"] == "true"
