"""Predictor-corrector continuation (knee3d.problems): the tangent dz/dp along a prescribed
coordinate against finite differences of solved equilibria and the implicit derivative; the
predictors (secant, tangent, cubic Hermite) and the step control by predicted error on closed
forms; the sweeps' adaptive activation seed and their branches' warm starts."""

import numpy as np
import pytest

from knee3d.equilibrium import FREE, TibialLoad, solve_equilibrium
from knee3d.errors import Knee3dError
from knee3d.isometric import IsometricKnee, IsometricTask, solve_isometric
from knee3d.muscle_parameters import load_muscle_set
from knee3d.patellofemoral import load_patellofemoral
from knee3d.problems import ContinuationRules, SolverOptions, continuation, implicit_derivative, newton, predict

TIGHT = SolverOptions(force_tol_N=1e-10, moment_tol_Nm=1e-11)
H = 1e-5  # rad


@pytest.fixture(scope="module")
def iknee(params):
    return IsometricKnee(params, load_muscle_set(), load_patellofemoral())


# ----------------------------------------------------------------------------------------------
# the tangent

def _fd_and_tangent(problem_at, data, z0, phi, coordinate):
    """(central difference of the solved z at phi +- H, the tangent at phi, the solution at phi)."""
    sol = newton(problem_at(phi), data, z0, TIGHT)
    assert sol.converged
    ends = []
    for p in (phi + H, phi - H):
        s = newton(problem_at(p), data, sol.z, TIGHT)
        assert s.converged
        ends.append(s.z)
    return (ends[0] - ends[1]) / (2 * H), problem_at(phi).tangent(sol, coordinate), sol


def test_passive_tangent_is_the_derivative_of_the_solved_pose(knee):
    phi = np.radians(30.0)
    load = TibialLoad(compression_N=20.0)
    start = solve_equilibrium(knee, phi, load)
    fd, dz, sol = _fd_and_tangent(lambda p: knee.problem(p, load), knee.create_data(), start.q[FREE], phi,
                                  "tibia_flexion")
    assert np.abs(dz - fd).max() <= 1e-6 * np.abs(dz).max()
    # the implicit derivative with dr/dphi by central differences of the residual at fixed z
    data = knee.create_data()
    dr = (knee.problem(phi + H, load).evaluate(data, sol.z).r
          - knee.problem(phi - H, load).evaluate(data, sol.z).r) / (2 * H)
    assert np.abs(implicit_derivative(sol, dr[:, None])[:, 0] - dz).max() <= 1e-6 * np.abs(dz).max()


def test_isometric_tangent_is_the_derivative_of_the_solved_equilibrium(iknee):
    """15 unknowns (tibia, patella, contact forces, ligament tension, pad force), the constraint
    equations' columns included: each block of dz/dphi against central differences of solved z."""
    from knee3d.experiments.isometric import solve_first_angle
    task, phi = IsometricTask("extension"), np.radians(45.0)
    act = iknee.task_activation(task, phi)
    data = iknee.create_data()
    seed = solve_first_angle(iknee, task, phi, data=data)
    fd, dz, sol = _fd_and_tangent(lambda p: iknee.problem(p, act), data, seed.z, phi, "tibia_flexion")
    for block in iknee.problem(phi, act).unknown_blocks:
        s = block.slice
        assert np.abs(dz[s] - fd[s]).max() <= 1e-6 * np.abs(dz[s]).max(), block.name
    dr = (iknee.problem(phi + H, act).evaluate(data, sol.z).r
          - iknee.problem(phi - H, act).evaluate(data, sol.z).r) / (2 * H)
    assert np.abs(implicit_derivative(sol, dr[:, None])[:, 0] - dz).max() <= 1e-6 * np.abs(dz).max()


def test_tangent_needs_a_prescribed_coordinate_and_a_jacobian(knee):
    problem = knee.problem(0.3)
    data = knee.create_data()
    ev = problem.evaluate(data, knee.seated_guess(0.3))
    with pytest.raises(Knee3dError, match="not a prescribed coordinate"):
        problem.tangent(ev, "tibia_anterior")
    with pytest.raises(Knee3dError, match="not a prescribed coordinate"):
        problem.tangent(ev, "no_such_coordinate")
    with pytest.raises(Knee3dError, match="Jacobian"):
        problem.tangent(problem.evaluate(data, knee.seated_guess(0.3), derivatives=False), "tibia_flexion")


# ----------------------------------------------------------------------------------------------
# predictors and step control on closed forms

def test_predictors_on_polynomials():
    """Tangent: exact for a line; Hermite through two points and tangents: exact for a cubic (here
    extrapolated); each falls back to the next simpler predictor where its data are missing."""
    def cubic(t):
        return np.array([1.0 - 2.0 * t + 0.5 * t ** 3])

    def dcubic(t):
        return np.array([-2.0 + 1.5 * t ** 2])

    hist = [(0.2, cubic(0.2)), (0.5, cubic(0.5))]
    tans = [dcubic(0.2), dcubic(0.5)]
    assert predict(hist, 0.9, "hermite", tans) == pytest.approx(cubic(0.9), abs=1e-14)
    line = [(0.0, np.array([1.0])), (1.0, np.array([3.0]))]
    assert predict(line[-1:], 2.5, "tangent", [np.array([2.0])]) == pytest.approx([6.0])
    assert predict(line, 2.5, "hermite", [None, np.array([2.0])]) == pytest.approx([6.0])  # one tangent: tangent step
    assert predict(line, 2.5, "hermite") == pytest.approx([6.0])  # no tangent: secant
    assert predict(line[-1:], 2.5, "hermite") == pytest.approx([3.0])  # one point, no tangent: last
    with pytest.raises(Knee3dError, match="predictor 'cubic'"):
        ContinuationRules(predictor="cubic")


def _parabola_solver(calls):
    def solve(t, z):
        calls.append((t, float(z[0])))

        class R:
            converged = True
        R.z = np.array([t * t])
        return R
    return solve


def test_step_control_by_predicted_error():
    """z = t^2 from (0, 0) and (0.1, 0.01) with their tangents: the Hermite prediction is exact and
    differs from the tangent one by h^2 (h the step); with error_tol 0.01 every step is 0.1 (the
    whole way, 0.9, predicts an error of 0.81), and each start is the exact Hermite value."""
    calls = []
    rules = ContinuationRules(predictor="hermite", error_tol=0.01)
    start = [(0.0, np.zeros(1), np.zeros(1)), (0.1, np.array([0.01]), np.array([0.2]))]
    path = continuation(_parabola_solver(calls), start, 1.0, rules, tangent=lambda t, r: np.array([2 * t]))
    assert path.reached and path.solves == 9
    assert [t for t, _ in calls] == pytest.approx(np.arange(2, 11) / 10)
    assert [z for _, z in calls] == pytest.approx((np.arange(2, 11) / 10) ** 2)
    assert path.last_tangent == pytest.approx([2.0])
    # without the control: the whole way in one solve, from the same (exact) prediction
    calls.clear()
    first = [(t, z, dz) for (t, z), dz in zip(path.history[:2], path.tangents[:2])]
    free = continuation(_parabola_solver(calls), first, 1.0, ContinuationRules(predictor="hermite"))
    assert free.solves == 1 and calls == [(1.0, pytest.approx(1.0))]
    # a per-unknown scale: the same estimate in units of 0.1 needs steps sqrt(10) times shorter
    calls.clear()
    continuation(_parabola_solver(calls), start, 0.2, rules, tangent=lambda t, r: np.array([2 * t]), error_scale=0.1)
    assert calls[0][0] == pytest.approx(0.1 + 0.1 / np.sqrt(10))


# ----------------------------------------------------------------------------------------------
# the sweeps' seed and branches

EIGHT_STEPS = ContinuationRules(schedule=(0.02, 0.05, 0.1, 0.2, 0.35, 0.55, 0.8, 1.0), predictor="last")


@pytest.mark.parametrize("task", ["extension", "flexion"])
def test_adaptive_seed_reaches_the_eight_step_equilibrium(iknee, task, monkeypatch):
    """The first angle's activation continuation (all of the activation at once, halved on failure)
    reaches the equilibrium of the fixed 8-step schedule at the sweeps' and CLI's start angles: pose
    and forces to 1e-7 relative (pose floored at 1e-3, forces relative to their largest)."""
    import knee3d.experiments.isometric as iso
    for deg in (0.0, 45.0, 90.0):
        phi = np.radians(deg)
        adaptive = iso.solve_first_angle(iknee, IsometricTask(task), phi, data=iknee.create_data())
        with monkeypatch.context() as m:
            m.setattr(iso, "ACTIVATION_CONTINUATION", EIGHT_STEPS)
            fixed = iso.solve_first_angle(iknee, IsometricTask(task), phi, data=iknee.create_data())
        assert adaptive.converged and fixed.converged
        # pose (m, rad) relative with a floor of 1e-3; forces (N) relative to the largest
        scale = np.concatenate([np.maximum(np.abs(fixed.z[:11]), 1e-3), np.full(4, np.abs(fixed.z[11:]).max())])
        assert np.all(np.abs(adaptive.z - fixed.z) <= 1e-7 * scale), (deg, np.abs(adaptive.z - fixed.z) / scale)


def test_seed_takes_the_full_activation_at_once(iknee):
    import knee3d.experiments.isometric as iso
    calls = []
    orig = iso.solve_with_tangent

    def counting(*args, **kw):
        calls.append(args[4].max())
        return orig(*args, **kw)

    iso.solve_with_tangent = counting
    try:
        res = iso.solve_first_angle(iknee, IsometricTask("extension"), np.radians(45.0), data=iknee.create_data())
    finally:
        iso.solve_with_tangent = orig
    assert res.converged and calls == [1.0]


def test_each_branch_starts_from_the_first_angles_warm_starts(iknee, monkeypatch):
    """The first step of the down branch (44 deg) sees the warm starts (contact points, wrap
    geodesics) the first angle (45 deg) left, as the up branch's first step (46 deg) does, not those
    the up branch left at its end."""
    import knee3d.experiments.isometric as iso
    seen = {}
    orig = iso._continue

    def spy(knee, task, history, rad, options, max_halvings=3, data=None):
        seen[round(np.degrees(rad))] = data.snapshot()
        return orig(knee, task, history, rad, options, max_halvings, data)

    monkeypatch.setattr(iso, "_continue", spy)
    res = iso.isometric_sweep(iknee, IsometricTask("extension"), [44.0, 45.0, 46.0, 50.0]).results
    assert all(r.converged for r in res)
    for name, snap in seen[46].items():
        for a, b in zip(snap or (), seen[44][name] or ()):
            np.testing.assert_array_equal(a, b, err_msg=name)
    assert any(not np.array_equal(a, b) for name, snap in seen[50].items()
               for a, b in zip(snap or (), seen[44][name] or ()))  # (the up branch did move them)


def test_sweep_steps_take_one_newton_iteration_on_a_smooth_stretch(iknee):
    """1-deg steps from the Hermite prediction (previous two solutions and tangents) converge in one
    Newton iteration where the path is smooth (52-54 deg, extension)."""
    from knee3d.experiments.isometric import isometric_sweep
    res = isometric_sweep(iknee, IsometricTask("extension"), [45.0, 50.0, 51.0, 52.0, 53.0, 54.0]).results
    assert all(r.converged for r in res)
    assert [r.iterations for r in res[3:]] == [1, 1, 1]


# ----------------------------------------------------------------------------------------------
# passive paths

def test_passive_flexion_tangent_is_the_problems_tangent(knee):
    from knee3d.experiments.passive import flexion_tangent
    phi, load = np.radians(40.0), TibialLoad(compression_N=20.0)
    data = knee.create_data()
    res = solve_equilibrium(knee, phi, load, data=data)
    problem = knee.problem(phi, load)
    dz = problem.tangent(problem.evaluate(data, res.z), "tibia_flexion")
    # (the re-evaluation's contact points come from their own inner solve: 2e-10 relative measured)
    np.testing.assert_allclose(flexion_tangent(res), dz, rtol=1e-8)


def test_passive_path_from_predictions_is_the_path_from_the_last_pose(knee, monkeypatch):
    """0-60 deg every 5 deg and a 15-deg gap (bridged at 10 deg at most): the Hermite-predicted
    starts reach the equilibria the last-pose starts reach (to the solver's tolerance: 1e-9 m /
    rad here), in fewer Newton iterations."""
    import knee3d.experiments.passive as passive
    angles = [0.0, 5.0, 10.0, 15.0, 20.0, 35.0, 40.0, 45.0, 60.0]
    predicted = passive.passive_path(knee, angles)
    monkeypatch.setattr(passive, "PATH_PREDICTOR", "last")
    last = passive.passive_path(knee, angles)
    assert all(r.converged for r in predicted.results + last.results)
    for a, b in zip(predicted.results, last.results):
        assert np.abs(a.z - b.z).max() < 1e-9
    its = [sum(r.iterations for r in p.results) for p in (predicted, last)]
    assert its[0] < its[1]


# ----------------------------------------------------------------------------------------------
# muscle calibration trials

def test_calibration_trials_start_from_the_tangent_prediction(params, monkeypatch):
    """A trial's equilibria, from the accepted point's tangent prediction z + dz/dx (x - x0), are the
    ones reached from the accepted equilibria themselves (1e-9: m, rad; N relative), in fewer
    Newton iterations."""
    import knee3d.experiments.muscle_calibration as mc
    from knee3d.muscle_parameters import base_muscle_file
    model = mc.TorqueModel(params, load_muscle_set(base_muscle_file()), load_patellofemoral(), [45.0])
    x = np.ones(len(mc.PARAMETER_NAMES))
    _, trial = model.solve(x)
    model.accept(trial)
    model.jacobian(trial)
    x_new = x.copy()
    x_new[:2] = (1.1, 0.9)
    predicted = model.solve(x_new)[1][2]
    monkeypatch.setattr(model, "tangents", None)  # no tangents: from the accepted equilibria
    plain = model.solve(x_new)[1][2]
    for task in mc.TASKS:
        a, b = predicted[task][0], plain[task][0]
        assert a.converged and b.converged
        scale = np.concatenate([np.ones(11), np.full(4, np.abs(b.z[11:]).max())])
        assert np.all(np.abs(a.z - b.z) <= 1e-9 * scale)
        assert a.iterations < b.iterations, task


def test_angle_step_control_at_coarse_spacing(iknee, monkeypatch):
    """Flexion every 10 deg: the step control (predicted error above twice a Newton step's limit:
    shorter steps) reaches the equilibria of the walk without it (1e-7: m, rad; N relative), with
    fewer Newton iterations than the failed-and-halved steps it replaces (measured 104 -> 67)."""
    import dataclasses

    import knee3d.experiments.isometric as iso
    angles = np.arange(0.0, 91.0, 10.0)
    counted = []  # the Newton iterations of every angle solve (retries and shortened steps included)
    orig = iso.solve_with_tangent

    def counting(*args, **kw):
        res, dz = orig(*args, **kw)
        counted.append(res.iterations)
        return res, dz

    monkeypatch.setattr(iso, "solve_with_tangent", counting)
    controlled = iso.isometric_sweep(iknee, IsometricTask("flexion"), angles).results
    with_control = sum(counted)
    counted.clear()
    monkeypatch.setattr(iso, "ANGLE_CONTINUATION",
                        dataclasses.replace(iso.ANGLE_CONTINUATION, error_tol=None, grow=1.0))
    plain = iso.isometric_sweep(iknee, IsometricTask("flexion"), angles).results
    assert all(r.converged for r in controlled + plain)
    for a, b in zip(controlled, plain):
        scale = np.concatenate([np.ones(11), np.full(4, np.abs(b.z[11:]).max())])
        assert np.all(np.abs(a.z - b.z) <= 1e-7 * scale)
    assert with_control < sum(counted)
