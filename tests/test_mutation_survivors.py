"""Tests for the survivors of a mutation run (issue 11, item 6): cosmic-ray 8.9 on the force laws
(ligaments, contact, hill), the element kernels, ``KneeModel.assemble`` and the solver (problems.py),
with the fast safety-net suites as the test command. Each test names the mutations it kills; the
survivors judged equivalent or harmless are listed in the run's report, not here.

* ``continuation``: the secant predictor, the clamp of the last step to the target, the fallback on a
  last failure (and not after a success), the stop once the failures are used up, the solve counts.
  The knee's callers reach these only in sweeps outside the fast suites (the passive load
  continuation first tries the full load, which converges), so they are pinned on a toy "solve"
  whose solution is known: z(t) = (t, t^2).
* ``newton``: a trial point whose evaluation raises a recoverable error shortens the step; the log's
  numbering. On a scalar toy problem (x^3 = 8).
* Kernels: the facets' smoothed Fischer-Burmeister rows against their formula (the smoothing itself
  is below every solver tolerance); the pad's unit force, point and direction, with dG/dq in every
  column (the isometric Jacobian never reads the flexion column, the only one the direction turns
  in); the Hill solver out to extreme stretch and its normalized fibre length; the fibre-force
  kernel against the public Millard curves beyond their ends with a non-zero active minimum.
"""

import dataclasses
import math

import numpy as np
import pytest

from knee3d.elements import FB_SMOOTHING_N, KAPPA_GAP, _facets_into, _pad_unit_kernel
from knee3d.errors import ContactError
from knee3d.hill import HillModel, _curve_arrays, _fiber_force_scalar
from knee3d.kinematics import KneeKinematics
from knee3d.muscle_curves import active_force_length_curve, fiber_force_length_curve
from knee3d.muscle_parameters import HillConstants, load_muscle_set
from knee3d.problems import Block, ContinuationRules, Evaluation, Problem, Status, continuation, newton


class Solved:
    """What ``continuation`` needs of a solve's result."""

    def __init__(self, z, converged=True):
        self.z = np.asarray(z, float)
        self.converged = converged


def exact(t):
    return np.array([t, t * t])


class Recorder:
    """solve(t, z_start): converges to exact(t) unless ``fail(t, z_start, call)``; records the calls."""

    def __init__(self, fail=lambda t, z, call: False):
        self.calls = []
        self.fail = fail

    def __call__(self, t, z_start):
        self.calls.append((t, np.array(z_start, float)))
        return Solved(exact(t), converged=not self.fail(t, z_start, len(self.calls)))


# ------------------------------------------------------------------------------------------------
# the predictor

def test_secant_predictor_is_the_line_through_the_last_two_solutions():
    """From solutions at t = 0.2 and 0.5 (two of them: the secant needs exactly two; a step of 0.3,
    below 1), the start handed to the solve at 0.9 is z1 + (z1 - z0) (t - t1) / (t1 - t0).
    Kills: ``len(history) >= 3``, ``abs(t1 - t0) > 1.000000000000001``, and ``- (t1 - t0)``,
    ``/ (t1 + t0)``, ``(t * t1)`` in the secant (problems.py, ``_predict``)."""
    solve = Recorder()
    hist = [(0.2, exact(0.2)), (0.5, exact(0.5))]
    path = continuation(solve, hist, 0.9, ContinuationRules(predictor="secant"))
    assert path.reached and path.solves == 1
    t, z_start = solve.calls[0]
    assert t == pytest.approx(0.9, abs=1e-15)
    z0, z1 = exact(0.2), exact(0.5)
    np.testing.assert_allclose(z_start, z1 + (z1 - z0) * (0.9 - 0.5) / (0.5 - 0.2), rtol=1e-14)


def test_last_predictor_and_a_single_solution_start_from_the_last_solution():
    for predictor, hist in (("last", [(0.2, exact(0.2)), (0.5, exact(0.5))]), ("secant", [(0.5, exact(0.5))])):
        solve = Recorder()
        continuation(solve, hist, 0.9, ContinuationRules(predictor=predictor))
        np.testing.assert_array_equal(solve.calls[0][1], exact(0.5))


# ------------------------------------------------------------------------------------------------
# the steps

def test_the_last_step_is_clamped_to_the_target():
    """first_step 0.3 doubled after each success: 0.3, 0.9, then 1.0 (not 2.1), and the walk ends
    there. Kills ``... or ...`` -> ``... and ...`` in the clamp (problems.py, ``continuation``)."""
    for target, sign in ((1.0, 1.0), (-1.0, -1.0)):
        solve = Recorder()
        path = continuation(solve, [(0.0, exact(0.0))], target, ContinuationRules(first_step=0.3, grow=2.0))
        assert path.reached and path.t_reached == target
        np.testing.assert_allclose([t for t, _ in solve.calls], [0.3 * sign, 0.9 * sign, target], rtol=1e-14)
        assert [t for t, _ in path.history] == [0.0] + [t for t, _ in solve.calls]


def test_fallback_is_tried_on_the_last_failure_only():
    """A solve that always fails, no retries left (max_failures 0): the fallback's converged result
    completes the step. A solve that converges: the fallback is never called. Kills
    ``not ok and last_chance`` -> ``ok and last_chance`` (problems.py, ``continuation``)."""
    called = []

    def fallback(t):
        called.append(t)
        return Solved(exact(t))

    path = continuation(Recorder(fail=lambda t, z, call: True), [(0.0, exact(0.0))], 1.0,
                        ContinuationRules(max_failures=0), fallback=fallback)
    assert path.reached and called == [1.0]
    np.testing.assert_array_equal(path.last_z, exact(1.0))

    called.clear()
    path = continuation(Recorder(), [(0.0, exact(0.0))], 1.0, ContinuationRules(max_failures=0), fallback=fallback)
    assert path.reached and called == []


def test_a_walk_that_starts_at_its_target_solves_nothing():
    """Kills ``ContinuationPath(None, True, t_last, hist, 0)`` -> ``..., 1)`` (problems.py, ``continuation``)."""
    solve = Recorder()
    path = continuation(solve, [(0.0, exact(0.0)), (1.0, exact(1.0))], 1.0)
    assert path.reached and path.result is None and path.solves == 0 and solve.calls == []
    assert path.t_reached == 1.0 and path.t_failed is None


def test_a_walk_that_runs_out_of_failures_stops():
    """A solve that always fails: max_failures 2 allows three attempts (the step halved after each of the
    first two), then the walk stops, with the last attempted value. Kills ``break`` -> ``continue``
    (problems.py, ``continuation``: the walk would go on to ``max_steps`` solves at the same step)."""
    solve = Recorder(fail=lambda t, z, call: True)
    path = continuation(solve, [(0.0, exact(0.0))], 1.0, ContinuationRules(max_failures=2, max_steps=50))
    assert not path.reached and path.t_reached == 0.0
    assert path.solves == len(solve.calls) == 3
    np.testing.assert_allclose([t for t, _ in solve.calls], [1.0, 0.5, 0.25], rtol=1e-15)
    assert path.t_failed == 0.25


def test_retry_from_last_counts_both_solves():
    """A predicted start that fails is retried from the last solution: two solves, both counted (the
    budget ``max_steps`` counts solves). Kills ``solves += 1`` -> ``solves += 2`` in the retry
    (problems.py, ``continuation.attempt``)."""
    solve = Recorder(fail=lambda t, z, call: call == 1)
    hist = [(0.0, exact(0.0)), (0.5, exact(0.5))]
    path = continuation(solve, hist, 1.0, ContinuationRules(retry_from_last=True))
    assert path.reached
    assert path.solves == len(solve.calls) == 2
    np.testing.assert_array_equal(solve.calls[1][1], exact(0.5))  # the retry starts from the last solution


# ------------------------------------------------------------------------------------------------
# the facets' complementarity rows

def _facet_rows(gap, lam, nq=4, seed=0):
    rng = np.random.default_rng(seed)
    dgap, d2gap = rng.normal(size=(2, nq)), rng.normal(size=(2, nq, nq))
    out = dict(tau=np.zeros(nq), dtau=np.zeros((nq, nq)), G=np.zeros((nq, 3)), h=np.zeros(3), dh=np.zeros((3, nq)),
               dh_dlam=np.zeros((3, 3)))
    _facets_into(np.asarray(gap, float), dgap, d2gap, np.asarray(lam, float), True, 1, 1, out["tau"], out["dtau"],
                 out["G"], out["h"], out["dh"], out["dh_dlam"])
    return out, dgap, d2gap


def test_facet_rows_are_the_smoothed_fischer_burmeister_function():
    """h = kappa g + lambda - sqrt((kappa g)^2 + lambda^2 + 2 mu^2) (the element's docstring), written
    into rows e, e+1 and columns m, m+1, with its exact derivatives and the forces lambda dg/dq. The
    smoothing is pinned where it is all there is (g = lambda = 0: h = -sqrt(2) mu) and by its meaning
    (h = 0 on kappa g lambda = mu^2). Kills ``2 * FB_SMOOTHING_N ** 2`` -> ``1 * ...`` (elements.py,
    ``_facets_into``): the smoothing moves the solved gaps by ~1e-17 m, below every tolerance."""
    mu = FB_SMOOTHING_N
    out, _, _ = _facet_rows([0.0, 0.0], [0.0, 0.0])
    np.testing.assert_allclose(out["h"][1:], -np.sqrt(2.0) * mu, rtol=1e-12)
    lam = 250.0
    out, _, _ = _facet_rows([mu ** 2 / (KAPPA_GAP * lam), 2e-3], [lam, 0.0])
    assert abs(out["h"][1]) <= 1e-12 * lam  # on the smoothed complementarity curve
    gap, lam = np.array([3e-6, -1e-6]), np.array([120.0, 0.4])
    out, dgap, d2gap = _facet_rows(gap, lam)
    a = KAPPA_GAP * gap
    root = np.sqrt(a * a + lam * lam + 2 * mu ** 2)
    np.testing.assert_allclose(out["h"][1:], a + lam - root, rtol=1e-13)
    np.testing.assert_allclose(out["dh"][1:], (1 - a / root)[:, None] * KAPPA_GAP * dgap, rtol=1e-13)
    np.testing.assert_allclose(np.diag(out["dh_dlam"][1:, 1:]), 1 - lam / root, rtol=1e-13)
    np.testing.assert_allclose(out["G"][:, 1:], dgap.T, rtol=0, atol=0)
    np.testing.assert_allclose(out["tau"], lam @ dgap, rtol=1e-13)
    np.testing.assert_allclose(out["dtau"], np.einsum("c,ckj->kj", lam, d2gap), rtol=1e-13)
    assert out["h"][0] == 0 and np.all(out["G"][:, 0] == 0)  # nothing outside its rows and columns


# ------------------------------------------------------------------------------------------------
# newton on toy problems

class Cube(Problem):
    """A scalar problem of its own: x^3 - 8 = 0 (no model: newton needs only the problem's interface)."""

    model = None
    name = "cube"
    unknown_blocks = (Block("x", 0, 1, "1", "multiplier"),)
    equation_blocks = (Block("r", 0, 1, "1", "constraint", tolerance=1e-12),)

    def q(self, z):
        return np.zeros(0)

    def evaluate(self, data, z, derivatives=True):
        x = float(z[0])
        return Evaluation(z, self.q(z), None, None, None, np.array([x ** 3 - 8.0]),
                          np.array([[3.0 * x * x]]) if derivatives else None)


class FencedCube(Cube):
    """The cube whose evaluation fails (a recoverable ContactError, as a crushed layer) beyond x = 2.2."""

    def evaluate(self, data, z, derivatives=True):
        if z[0] > 2.2:
            raise ContactError("beyond the fence")
        return super().evaluate(data, z, derivatives)


def test_newton_shortens_a_step_whose_trial_point_fails():
    """From x = 1 the Newton step lands at 3.33, where the evaluation raises a recoverable error: the
    step is halved (to 2.17, accepted), not abandoned; the solve converges. Kills ``continue`` ->
    ``break`` after ``alpha *= 0.5`` in the line search's ``except recoverable`` (problems.py,
    ``newton``: every Levenberg-Marquardt step lands beyond the fence too, so the solve would end
    LINE_SEARCH_FAILED)."""
    sol = newton(FencedCube(), None, np.array([1.0]))
    assert sol.status == Status.CONVERGED and sol.z[0] == pytest.approx(2.0, rel=1e-13)
    assert sol.log[0].step_kind == "newton" and sol.log[0].step_length == 0.5


def test_newton_log_numbers_its_iterations_from_one():
    """One record per accepted step, numbered 1, 2, ... with the residual after it. Kills
    ``it + 1`` -> ``it + 2`` in the log (problems.py, ``newton``)."""
    sol = newton(Cube(), None, np.array([1.0]))
    assert sol.status == Status.CONVERGED and sol.z[0] == pytest.approx(2.0, rel=1e-13)
    assert [rec.iteration for rec in sol.log] == list(range(1, sol.iterations + 1))
    assert sol.iterations >= 4
    assert sol.log[-1].residual_norm == pytest.approx(abs(sol.r[0]), abs=1e-300)
    assert all(rec.step_kind == "newton" and 0 < rec.step_length <= 1.0 for rec in sol.log)


# ------------------------------------------------------------------------------------------------
# the pad's unit force: its q-derivative in every column

def test_pad_unit_force_derivative_in_every_column_including_flexion():
    """dG/dq of the pad's unit force against central differences of G over all twelve coordinates at
    a pose with varus (so that the tibial axis leaves the sagittal plane: |w| < 1). The pad direction
    e = w/|w| turns only with flexion (varus and internal rotation leave it in place), and flexion is
    prescribed in the isometric problem, so its Jacobian never reads that column: the element's
    contract (exact q-derivatives) is checked here, and the pad point and direction themselves with a
    point off the sagittal plane (the knee's pad point has z = 0). Kills ``de = s / nw`` -> ``s * nw``
    and ``pad_body[2] * Rt[a, 2]`` -> ``pad_body[2] / Rt[a, 2]`` (elements.py, ``_pad_unit_kernel``)."""
    kin = KneeKinematics(3.5, (0.0, -0.2, 0.0))
    pad = np.array([0.02, -0.28, 0.01])
    q0 = np.array([1e-3, -2e-3, 5e-4, 0.9, 0.09, -0.3, 0.03, -0.01, 0.02, 0.2, 0.05, -0.04])

    def unit(q, derivatives=True):
        t = kin.compute(q, derivatives).tibia
        dJ = t.jacobian_derivative if derivatives else np.zeros((6, 12, 12))
        return _pad_unit_kernel(t.rotation, t.translation, t.jacobian, dJ, pad, derivatives)

    x, e, G, dG = unit(q0)
    tib = kin.compute(q0, False).tibia
    np.testing.assert_allclose(x, tib.rotation @ pad + tib.translation, rtol=1e-14, atol=1e-15)
    y = tib.rotation[:, 1]
    np.testing.assert_allclose(e, np.array([y[1], -y[0], 0.0]) / np.hypot(y[0], y[1]), rtol=1e-14, atol=1e-15)
    assert 1.0 - np.hypot(y[0], y[1]) > 3e-3  # out of the sagittal plane
    h = 1e-6
    fd = np.empty((12, 12))
    for j in range(12):
        dq = np.zeros(12)
        dq[j] = h
        fd[:, j] = (unit(q0 + dq, False)[2] - unit(q0 - dq, False)[2]) / (2 * h)
    err = np.abs(dG - fd).max() / np.abs(fd).max()
    assert err <= 1e-8, err
    assert np.abs(fd[:, 3]).max() > 0.1  # the flexion column carries the direction's turn


# ------------------------------------------------------------------------------------------------
# the Hill solver: its bracket, its outputs

def test_hill_solver_converges_out_to_extreme_stretch():
    """The bracket [0, F0 (L/l_Ts - 1)/eps0] holds the root at every length: the solve converges (strict:
    it raises otherwise) from slack to 2.5 optimal fibre lengths of stretch, with either curve family
    (Thelen's exponential passive curve reaches > 10 F0 there). The Hill safety net samples 0.3 to 1.7.
    Kills ``(L[m] - lts[m]) / c`` -> ``(L[m] * lts[m]) / c`` (hill.py, ``_hill_solve_kernel``: a bracket
    end below the root once F_T > F0 L / eps0; BFSH at 2.2 l0 with the Thelen curves)."""
    ms = load_muscle_set()
    for hill_constants in (ms.hill, HillConstants()):
        mset = dataclasses.replace(ms, hill=hill_constants)
        hill = HillModel(mset)
        lts = np.array([m.tendon_slack_length for m in mset.muscles])
        l0 = np.array([m.optimal_fiber_length for m in mset.muscles])
        for stretch in np.arange(-0.1, 2.55, 0.1):
            for a in (0.0, 1.0):
                sol = hill.solve(lts + stretch * l0, np.full(lts.size, a))
                assert np.all(sol.converged) and np.all(np.isfinite(sol.tendon_force))


def test_hill_normalized_fiber_length_is_the_fiber_length_over_the_optimal():
    """``normalized_fiber_length`` = l_M / l0 (NaN for a slack unit). Kills ``lm / l0[m]`` ->
    ``lm - l0[m]`` (hill.py, ``_hill_solve_kernel``): the Hill safety net checks the fibre, tendon
    and pennation it reports, not this output."""
    muscle_set = load_muscle_set()
    hill = HillModel(muscle_set)
    lts = np.array([m.tendon_slack_length for m in muscle_set.muscles])
    l0 = np.array([m.optimal_fiber_length for m in muscle_set.muscles])
    L = lts + np.linspace(-0.2, 1.4, lts.size) * l0
    sol = hill.solve(L, np.full(lts.size, 0.7))
    taut = L > lts
    assert taut.sum() >= 10 and (~taut).sum() >= 1
    np.testing.assert_allclose(sol.normalized_fiber_length[taut], sol.fiber_length[taut] / l0[taut], rtol=1e-15)
    assert np.all(np.isnan(sol.normalized_fiber_length[~taut]))


# ------------------------------------------------------------------------------------------------
# the Hill kernel's active curve beyond its ends

def test_fiber_force_kernel_follows_the_public_curves_beyond_their_ends():
    """F_M cos(alpha) of the compiled kernel against the public Millard curves, at fibre lengths from
    below the active curve's start to beyond its end, with a non-zero active minimum (0.1): outside
    its domain the active curve is the line through (x_end, y_end) with slope_end. The packaged
    constants have y_end = slope_start = 0, which hides an argument mix-up there. Kills ``aend[3]``
    -> ``aend[4]`` in ``_fiber_force_scalar`` (hill.py)."""
    ms = load_muscle_set()
    h = dataclasses.replace(ms.hill, active_minimum_value=0.1)
    e0 = h.passive_strain_at_one_norm_force
    kind, consts, (axp, ayp, aend), (pxp, pyp, pend) = _curve_arrays(h, np.array([e0]))
    act = active_force_length_curve(h.active_min_norm_fiber_length, h.active_transition_norm_fiber_length,
                                    h.active_max_norm_fiber_length, h.active_shallow_ascending_slope,
                                    h.active_minimum_value)
    pas = fiber_force_length_curve(0.0, e0)
    F0, l0, w = 500.0, 0.1, 0.02
    beyond = 0
    for ln in np.linspace(0.3, 2.0, 35):
        x = math.sqrt((ln * l0) ** 2 - w * w)
        for a in (0.3, 1.0):
            F, _ = _fiber_force_scalar(x, a, F0, l0, w, kind, consts, e0, axp, ayp, aend, pxp[0], pyp[0], pend[0])
            want = F0 * (a * float(act(ln)) + float(pas(ln))) * x / (ln * l0)
            assert F == pytest.approx(want, rel=1e-12, abs=1e-9 * F0), (ln, a)
        beyond += ln > h.active_max_norm_fiber_length
    assert beyond >= 3
