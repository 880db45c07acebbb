"""The model/data split, the element contract and the problems (knee3d.model, knee3d.elements,
knee3d.problems): a constant model, warm starts only in the data, one accumulation for every
problem, named blocks, one Newton and one continuation."""

import copy
import pickle
import threading

import numpy as np
import pytest

from knee3d.elements import Gravity
from knee3d.equilibrium import SEATED_GRAVITY, PassiveKnee, TibialLoad, solve_equilibrium
from knee3d.isometric import IsometricKnee, IsometricTask, solve_isometric
from knee3d.model import Accumulator, KneeModel
from knee3d.muscle_parameters import load_muscle_set
from knee3d.parameters import load_parameters
from knee3d.patellofemoral import load_patellofemoral
from knee3d.problems import ContinuationRules, EquilibriumProblem, SolverOptions, Status, continuation, newton


@pytest.fixture(scope="module")
def iknee():
    return IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())


@pytest.fixture(scope="module")
def solved(iknee):
    from knee3d.experiments.isometric import isometric_sweep
    return isometric_sweep(iknee, IsometricTask("extension"), [40.0, 45.0]).results


def _state_of(obj):
    """Everything an object holds, pickled (arrays by value): equal before and after means unchanged."""
    return pickle.dumps(obj.__dict__)


# ----------------------------------------------------------------------------------------------
# the model is constant; the data holds the warm starts

def test_elements_and_model_hold_no_mutable_state(iknee, solved):
    before = {el.name: _state_of(el) for el in iknee.model.elements}
    model_before = pickle.dumps((iknee.model.elements, iknee.model.multiplier_names, iknee.model.equation_names))
    res = solved[1]
    data = iknee.create_data()
    for _ in range(3):
        solve_isometric(iknee, IsometricTask("extension"), res.flexion_rad, solved[0].z, data=data)
    assert {el.name: _state_of(el) for el in iknee.model.elements} == before
    assert pickle.dumps((iknee.model.elements, iknee.model.multiplier_names, iknee.model.equation_names)) == model_before


def test_snapshot_restore_reproduce_a_solve_bit_for_bit(iknee, solved):
    r40, r45 = solved
    task = IsometricTask("extension")
    data = iknee.create_data()
    iknee.evaluate(r40.z, r40.flexion_rad, r40.state.activation, data=data)
    snap = data.snapshot()
    a = solve_isometric(iknee, task, r45.flexion_rad, r40.z, data=data)
    iknee.evaluate(np.zeros(15) + r45.z, np.radians(60.0), r45.state.activation, data=data)  # move the warm starts
    data.restore(snap)
    b = solve_isometric(iknee, task, r45.flexion_rad, r40.z, data=data)
    assert np.array_equal(a.z, b.z) and a.iterations == b.iterations
    c = solve_isometric(iknee, task, r45.flexion_rad, r40.z, data=copy.deepcopy(_restored(iknee, snap)))
    assert np.array_equal(a.z, c.z)


def _restored(knee, snap):
    d = knee.create_data()
    d.restore(snap)
    return d


def test_threads_with_their_own_data_agree_with_a_serial_run(iknee, solved):
    r40, r45 = solved
    task = IsometricTask("extension")
    angles = np.radians([41.0, 43.0, 46.0, 48.0])

    def run(out, i):
        d = iknee.create_data()
        out[i] = [solve_isometric(iknee, task, a, r45.z, data=d).z for a in angles]

    serial = {}
    run(serial, 0)
    par = {}
    threads = [threading.Thread(target=run, args=(par, i)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(2):
        for a, b in zip(serial[0], par[i]):
            assert np.array_equal(a, b)


def test_with_muscles_makes_a_new_model(iknee):
    import dataclasses
    ms = iknee.muscle_set
    stronger = dataclasses.replace(ms, muscles=tuple(dataclasses.replace(m, max_isometric_force=2 * m.max_isometric_force)
                                                     for m in ms.muscles))
    k2 = iknee.with_muscles(stronger)
    assert k2.model is not iknee.model and k2.paths is iknee.paths
    assert np.allclose(k2.hill.F0, 2 * iknee.hill.F0) and not np.allclose(iknee.hill.F0, k2.hill.F0)


# ----------------------------------------------------------------------------------------------
# the shank's inertia and gravity come from the Pinocchio model

def test_shank_inertia_and_gravity_from_pinocchio():
    params = load_parameters()
    knee = PassiveKnee(params)
    inertia = knee.kinematics.model.inertias[knee.kinematics.tibia_joint]
    xx, yy, zz, xy, xz, yz = params.shank.inertia_kg_m2
    np.testing.assert_allclose(inertia.inertia, [[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]], rtol=1e-12)
    assert inertia.mass == pytest.approx(params.shank.mass_kg)
    np.testing.assert_allclose(inertia.lever, params.shank.com_m)
    rng = np.random.default_rng(3)
    grav = knee.model.element("gravity")
    data = knee.create_data()
    for _ in range(5):
        q = np.zeros(12)
        q[:6] = rng.normal(size=6) * [0.01, 0.01, 0.01, 0.8, 0.1, 0.2]
        acc = Accumulator(12, 0, 0)
        kin = knee.kinematics.compute(q, True, data=data.pin)
        grav.add(kin, {"gravity": SEATED_GRAVITY}, None, acc, True)
        np.testing.assert_allclose(acc.tau, knee.kinematics.gravity_generalized_force(q, SEATED_GRAVITY), atol=1e-12)


def test_an_invalid_shank_inertia_is_one_line_naming_the_field(tmp_path):
    from knee3d.errors import ParameterError
    from knee3d.parameters import default_parameter_path
    text = default_parameter_path().read_text()
    bad = text.replace("inertia_kg_m2 = [0.089682, 0.013065,", "inertia_kg_m2 = [0.001, 0.013065,")
    assert bad != text
    p = tmp_path / "bad.toml"
    p.write_text(bad)
    with pytest.raises(ParameterError, match="shank.inertia_kg_m2") as e:
        load_parameters(p)
    assert "\n" not in str(e.value)


# ----------------------------------------------------------------------------------------------
# problems: named blocks, reduce, the one Newton

def test_isometric_problem_blocks_are_named_in_z_order(iknee):
    p = iknee.problem(0.5, np.ones(13))
    assert [b.name for b in p.unknown_blocks] == ["tibia_translation", "tibia_rotation", "patella_translation",
                                                  "patella_rotation", "patellofemoral_contact", "patellar_ligament",
                                                  "pad"]
    assert [b.size for b in p.unknown_blocks] == [3, 2, 3, 3, 2, 1, 1]
    assert [b.name for b in p.equation_blocks] == ["tibia_force", "tibia_moment", "patella_force", "patella_moment",
                                                   "pf_medial_complementarity", "pf_lateral_complementarity",
                                                   "patellar_ligament_length"]
    assert p.unknown_names[11:] == ("pf_medial_N", "pf_lateral_N", "patellar_ligament_N", "pad_force_N")
    np.testing.assert_allclose(p.merit_scale, np.r_[[1.0] * 3, [20.0] * 3, [1.0] * 3, [50.0] * 3, [1.0] * 3])


def test_unloaded_reduction_fixes_and_drops_by_name(iknee, solved):
    res = solved[1]
    p = iknee.problem(res.flexion_rad, res.state.activation)
    red = iknee.unloaded_problem(p, res.z)
    assert red.unknown_names == ("tibia_anterior", "tibia_proximal", "tibia_lateral", "tibia_adduction",
                                 "tibia_internal_rotation", "pad_force_N")
    assert [b.name for b in red.equation_blocks] == ["tibia_force", "tibia_moment"]
    ev_full = p.evaluate(iknee.create_data(), np.r_[res.z[:11], 0.0, 0.0, 0.0, res.z[14]])
    ev_red = red.evaluate(iknee.create_data(), np.r_[res.z[:5], res.z[14]])
    np.testing.assert_allclose(ev_red.r, ev_full.r[:6], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ev_red.J, ev_full.J[:6][:, [0, 1, 2, 3, 4, 14]], rtol=0, atol=1e-6)
    with pytest.raises(Exception, match="no equation blocks"):
        p.reduce({}, ["nonsense"])


def test_newton_reports_status_and_named_blocks(knee):
    p = knee.problem(np.radians(30), TibialLoad(compression_N=20.0))
    data = knee.create_data()
    sol = newton(p, data, knee.seated_guess(np.radians(30)))
    assert sol.status == Status.CONVERGED and str(sol.status) == "converged"
    assert set(sol.residuals()) == {"tibia_force", "tibia_moment"}
    assert np.abs(sol.residuals()["tibia_force"]).max() <= SolverOptions().force_tol_N
    assert set(sol.outputs()) >= {"lig_aAC_N", "tf_medial_N"}
    short = newton(p, data, knee.seated_guess(np.radians(30)), SolverOptions(max_iterations=1))
    assert short.status == Status.MAX_ITERATIONS and not short.converged and short.evaluation is not None
    with pytest.raises(Exception, match="unknowns"):
        newton(p, data, np.zeros(4))


# ----------------------------------------------------------------------------------------------
# one continuation

class _Toy:
    """A solve that converges for steps up to ``reach`` from the last solution, z(t) = t."""

    def __init__(self, reach):
        self.reach, self.last, self.calls = reach, 0.0, []

    def __call__(self, t, z):
        self.calls.append(t)
        ok = abs(t - float(z[0])) <= self.reach + 1e-12

        class R:
            converged = ok
        R.z = np.array([t if ok else float(z[0])])
        return R


def test_continuation_halves_on_failure_and_grows_after_success():
    toy = _Toy(0.3)
    path = continuation(toy, [(0.0, np.zeros(1))], 1.0,
                        ContinuationRules(first_step=0.25, max_step=1.0, grow=2.0, max_failures=None, min_step=1e-3,
                                          predictor="last"))
    assert path.reached and path.t_reached == 1.0
    assert toy.calls[:3] == [0.25, 0.75, 0.5]  # 0.25 ok; 0.5 (doubled) fails; halved to 0.25 ok
    hard = continuation(_Toy(0.0), [(0.0, np.zeros(1))], 1.0,
                        ContinuationRules(first_step=0.25, max_failures=None, min_step=1e-3, predictor="last"))
    assert not hard.reached and hard.t_reached == 0.0 and hard.t_failed == pytest.approx(0.25 / 128)


def test_continuation_schedule_secant_and_fallback():
    calls = []

    def solve(t, z):
        calls.append((t, float(z[0])))

        class R:
            converged = True
        R.z = np.array([2 * t])
        return R

    path = continuation(solve, [(0.0, np.zeros(1)), (1.0, np.array([2.0]))], 3.0, ContinuationRules())
    assert calls == [(3.0, 6.0)]  # the secant through (0, 0) and (1, 2) predicts z(3) = 6
    assert path.reached
    refused = continuation(solve, [(0.0, np.zeros(1))], 1.0, ContinuationRules(max_failures=1),
                           accept=lambda r, zp: False, fallback=lambda t: None)
    assert not refused.reached and refused.t_failed == 0.5
    sched = continuation(solve, [(0.0, np.zeros(1))], 1.0, ContinuationRules(schedule=(0.2, 0.5, 1.0)))
    assert sched.reached and [t for t, _ in sched.history] == [0.0, 0.2, 0.5, 1.0]


def test_passive_problem_is_the_same_accumulation(knee):
    """The passive problem is the model's one accumulation restricted to five rows: its residual is
    tau[free] of ``model.assemble`` and the flexion row is the rig's reaction."""
    q = np.zeros(12)
    q[[0, 1, 2, 3, 4, 5]] = [0.001, -0.002, 0.0005, 0.6, 0.01, -0.02]
    load = TibialLoad(anterior_force_N=30.0, compression_N=20.0, varus_moment_Nm=2.0, internal_moment_Nm=1.0)
    data = knee.create_data()
    _, acc = knee.model.assemble(data, q, None, {"load": load, "gravity": SEATED_GRAVITY})
    r, J, st = knee.residual(q[[0, 1, 2, 4, 5]], q[3], load, SEATED_GRAVITY, data=knee.create_data())
    np.testing.assert_allclose(r, acc.tau[[0, 1, 2, 4, 5]], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(st.generalized_force[3], acc.tau[3], rtol=1e-12)
    # the rig load's derivative along the prescribed flexion is exact as well
    from conftest import central_difference

    def tau(y):
        return knee.model.assemble(knee.create_data(), y, None, {"load": load})[1].tau
    np.testing.assert_allclose(knee.model.assemble(data, q, None, {"load": load})[1].dtau_dq[:, 3],
                               central_difference(tau, q, 1e-7)[:, 3], rtol=1e-5, atol=1e-4)


def test_model_rejects_duplicate_names_and_unknown_lookups(knee):
    g = Gravity("gravity", knee.kinematics)
    with pytest.raises(Exception, match="distinct"):
        KneeModel(knee.kinematics, [g, g])
    with pytest.raises(Exception, match="no element"):
        knee.model.element("nonsense")
    with pytest.raises(Exception, match="unknown coordinate"):
        knee.model.coordinate("tibia_twist")
    with pytest.raises(Exception, match="both free and prescribed"):
        EquilibriumProblem(knee.model, ("tibia_anterior",), {"tibia_anterior": 0.0})


def test_passive_solve_with_shared_data_matches_fresh_data(knee):
    data = knee.create_data()
    a = solve_equilibrium(knee, np.radians(40), TibialLoad(compression_N=20.0), data=data)
    b = solve_equilibrium(knee, np.radians(40), TibialLoad(compression_N=20.0))
    np.testing.assert_allclose(a.q, b.q, atol=1e-9)


def test_implicit_derivative_of_a_solution_matches_a_resolve(knee):
    """dz/dp of the passive equilibrium for p = the anterior load, from the solution's own Jacobian,
    against re-solving at p +- h (dr/dp: minus the generalized force of a unit anterior load)."""
    from knee3d.problems import implicit_derivative
    phi = np.radians(30)
    base = TibialLoad(compression_N=20.0)
    data = knee.create_data()
    p = knee.problem(phi, base)
    sol = newton(p, data, knee.seated_guess(phi))
    unit = TibialLoad(anterior_force_N=1.0)
    # the residual is linear in the load: dr/dp is the difference of two assemblies at the solution
    with_unit = knee.model.assemble(knee.create_data(), sol.q, None, {"load": base + unit})[1].tau
    without = knee.model.assemble(knee.create_data(), sol.q, None, {"load": base})[1].tau
    dz = implicit_derivative(sol, (with_unit - without)[p.balanced][:, None])[:, 0]
    h = 0.05  # N: the knee is soft near zero load (0.7 mm/N), so the central difference's h^2 error stays < 1e-3
    zp = newton(knee.problem(phi, base + unit.scaled(h)), data, sol.z).z
    zm = newton(knee.problem(phi, base + unit.scaled(-h)), data, sol.z).z
    np.testing.assert_allclose(dz, (zp - zm) / (2 * h), rtol=1e-3, atol=1e-9)
