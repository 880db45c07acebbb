"""The compiled fast path of the wrap solver (knee3d.paths) against the module's reference pieces.

PathSet.evaluate runs every warm ellipsoid problem in one compiled call (:func:`_ell_warm_batch`:
predictor, Newton, derivatives from the last Newton factor, quadrant test) on arrays that mirror the
``_warm`` dict. These tests check that each shortcut computes what the slower route computes:
written-out band Cholesky and multi-column solves against dense linear algebra and against the
one-column solver, the trimmed final model pass against the full model, the compiled quadrant test
against numpy's mean, the batched warm solve against the per-problem Newton + derivative functions,
and the warm-start bookkeeping (snapshot/restore, pickling, replaced entries, restarts); and the
stacked bodies the kernels take (kinematics.BodyStack: rows, flags, the number of coordinates).
"""

import copy
import math
import pickle

import numpy as np
import pytest

from knee3d import paths as P
from knee3d.kinematics import NQ, KneeKinematics
from knee3d.ligaments import LigamentSet
from knee3d.muscles import lenhart_pose_to_q


@pytest.fixture(scope="module")
def kinematics(params):
    return KneeKinematics(params.shank.mass_kg, params.shank.com_m)


@pytest.fixture(scope="module")
def muscle_set():
    from knee3d.muscle_parameters import load_muscle_set
    return load_muscle_set()


def _poses():
    """Knee flexion 10-70 deg (Lenhart pose, patellar flexion 0.6 of it) with small tibial offsets."""
    rng = np.random.default_rng(3)
    out = []
    for deg in (10.0, 25.0, 40.0, 55.0, 70.0):
        q = lenhart_pose_to_q(math.radians(deg), math.radians(0.6 * deg))
        q[0:3] += rng.normal(scale=1e-3, size=3)
        q[4:6] += rng.normal(scale=0.02, size=2)
        out.append(q)
    return out


def _ligament_paths(params):
    return LigamentSet(params).paths


def _same(a, b):
    """Two PathEvaluations bit for bit (lengths, first and second derivatives, contact flags)."""
    return (np.array_equal(a.length, b.length) and np.array_equal(a.jacobian, b.jacobian)
            and np.array_equal(a.hessian, b.hessian) and np.array_equal(a.wrap_active, b.wrap_active))


# ---------------------------------------------------------------------------------------------- kernels

def test_pairwise_sum_is_numpys_reduction(rng):
    """The kernels' quadrant test sums like np.add.reduce (pairwise, blocks of 8 and 128), so its
    sign agrees with numpy's even where the sum cancels to round-off."""
    for n in (3, 8, 9, 31, 33, 127, 128, 129, 130, 257, 300):
        for trial in range(40):
            y = rng.standard_normal((n + 2, 3)) * 10.0 ** rng.integers(-6, 6, (n + 2, 3))
            if trial % 2:
                y[1:-1, 1] -= np.mean(y[1:-1, 1])  # cancellation
            for ax in range(3):
                assert P._pairwise_sum(y, 1, n, ax) == np.add.reduce(y[1:-1, ax])


def test_compiled_quadrant_test_is_on_side(rng):
    for trial in range(300):
        y = rng.standard_normal((33, 3))
        y[1:-1, trial % 3] -= np.mean(y[1:-1, trial % 3]) * (trial % 2)  # means at round-off half the time
        for side in P._ELLIPSOID_SIDES.values():
            assert P._side_ok(y, P._side_code(side)) == P._on_side(y, side)


def _random_structured_hessian(rng, N1):
    """A positive definite H = T - cr v v^T with T block tridiagonal (2x2 blocks)."""
    n = 2 * N1
    B = rng.standard_normal((n, n)) * (np.abs(np.subtract.outer(np.arange(n) // 2, np.arange(n) // 2)) <= 1)
    T = B @ B.T  # bandwidth 2 blocks: reduce to block tridiagonal by masking, then make it dominant
    T *= np.abs(np.subtract.outer(np.arange(n) // 2, np.arange(n) // 2)) <= 1
    T += n * np.eye(n)
    Hd = np.array([T[2 * k:2 * k + 2, 2 * k:2 * k + 2] for k in range(N1)])
    Ho = np.array([T[2 * k:2 * k + 2, 2 * k + 2:2 * k + 4] for k in range(N1 - 1)])
    v = rng.standard_normal(n)
    cr = 0.5 / (v @ np.linalg.solve(T, v))  # 1 - cr v^T T^-1 v = 1/2 > 0
    return T, Hd, Ho, cr, v


def test_band_factor_and_solves_match_dense_linear_algebra(rng):
    N1 = 33
    n = 2 * N1
    T, Hd, Ho, cr, v = _random_structured_hessian(rng, N1)
    H = T - cr * np.outer(v, v)
    Lb, z2 = np.empty((n, 4)), np.empty(n)
    ok, den = P._hessian_factor(Hd, Ho, cr, v, Lb, z2)
    assert ok and den > 0.0
    L = np.linalg.cholesky(T)
    for d in range(4):
        np.testing.assert_allclose(Lb[d:, d], np.diagonal(L, -d), rtol=1e-12, atol=1e-12 * np.abs(L).max())
    np.testing.assert_allclose(den, 1.0 - cr * v @ np.linalg.solve(T, v), rtol=1e-12)
    B = rng.standard_normal((6, n))
    B[3:, :n - 2] = 0.0  # as F_th,p: the last three columns are zero above row n-2
    out = np.empty(n)
    cols = []
    for c in range(6):
        P._hessian_solve(Lb, cr, v, z2, den, B[c], out)
        cols.append(out.copy())
        np.testing.assert_allclose(out, np.linalg.solve(H, B[c]), rtol=1e-10, atol=1e-12)
    # the side-by-side solves (forward from row n-2 for the last three) are the same arithmetic
    X = np.ascontiguousarray(B.T)
    P._band_forward_cols(Lb, X, 0, 3, 0)
    P._band_forward_cols(Lb, X, 3, 6, n - 2)
    P._band_back_cols(Lb, X)
    P._sherman_morrison_cols(cr, v, z2, den, X, np.empty(6))
    assert np.array_equal(X, np.array(cols).T)
    # a matrix that is not positive definite is reported as such
    Hd_bad = Hd.copy()
    Hd_bad[N1 // 2] = -Hd_bad[N1 // 2]
    assert not P._band_cholesky(Hd_bad, Ho, np.empty((n, 4)))


def test_structured_eigenvalues_match_the_dense_ones(rng):
    """The damped solver's O(N) extreme eigenvalues of H = T - cr v v^T (bisection on the block
    LDL^T inertia count with the rank-one correction) against numpy's eigvalsh and the dense
    Householder + Sturm bisection it replaced, on indefinite and definite structured matrices."""
    for trial in range(200):
        N1 = int(rng.integers(2, 40))
        n = 2 * N1
        if trial % 2:
            _, Hd, Ho, cr, v = _random_structured_hessian(rng, N1)
        else:  # indefinite, with a wide range of scales
            Hd = rng.standard_normal((N1, 2, 2)) * 10.0 ** rng.integers(-3, 3)
            Hd = Hd + Hd.transpose(0, 2, 1)
            Ho = rng.standard_normal((N1 - 1, 2, 2))
            v = rng.standard_normal(n)
            cr = abs(rng.standard_normal()) * 10.0 ** rng.integers(-3, 2)
        H = P._dense_hessian(Hd, Ho, cr, v)
        w = np.linalg.eigvalsh(H)
        lo, hi = P._structured_extreme_eigenvalues(Hd, Ho, cr, v, True)
        lo_d, hi_d = P._extreme_eigenvalues(H, True)
        scale = np.abs(w).max()
        assert abs(lo - w[0]) < 1e-13 * scale and abs(hi - w[-1]) < 1e-13 * scale
        assert abs(lo - lo_d) < 1e-13 * scale and abs(hi - hi_d) < 1e-13 * scale
        assert P._structured_extreme_eigenvalues(Hd, Ho, cr, v, False)[0] == lo


def test_damped_kernel_on_a_cold_start_reaches_the_restarts_point():
    """The compiled damped loop from the cold great-circle start, finished by Newton, lands on the
    point the restart returns (same length, vertices to round-off)."""
    p1, p2, dims = np.array([0.03, -0.02, 0.015]), np.array([-0.035, 0.01, -0.012]), np.array([0.02, 0.025, 0.018])
    N = 32
    W = np.concatenate([1.0 / dims[None] ** 2, [[0.0]]], axis=1)
    k, th0 = P._ellipsoid_cold_start(p1, p2, dims, N)
    D = P._chart_matrix(k, dims)[None]
    t = P._ellipsoid_damped(th0, p1[None], p2[None], D, W, N)
    _, m, ok = P._ellipsoid_newton(t[None], p1[None], p2[None], D, W, N, max_iter=30)
    assert ok[0]
    _, _, L, grad, _, y, _ = P._ellipsoid_fallback(p1, p2, dims, N, None, 0, (-1, 1.0))
    assert abs(m["F"][0] - L) < 1e-14
    np.testing.assert_allclose(m["y"][0], y, atol=1e-10)


def _wrapped_problem():
    """One ellipsoid wrap problem (the medial-ligament ellipsoid, quadrant -z) near its solution."""
    dims = np.array([0.03, 0.018, 0.012])
    p1, p2 = np.array([0.035, 0.004, -0.01]), np.array([-0.034, -0.006, -0.008])
    warm = {}
    P.ellipsoid_wrap(p1, p2, dims, 32, _warm=warm, quadrant="-z")
    return dims, p1, p2, warm


def test_final_model_pass_is_the_models():
    """_ell_final_into (the end of each warm solve) gives the full model's F, y, end tangents and end
    chart derivatives, also where the end guards and the quadrant penalty are active."""
    dims, p1, p2, warm = _wrapped_problem()
    k = warm["k"]
    D = P._chart_matrix(k, dims)
    N1 = warm["th"].shape[0]
    for shift, code in ((0.0, -3.0), (0.4, -3.0), (0.4, 3.0), (-0.6, 0.0)):
        th = warm["th"].copy()
        th[:, 1] += shift  # moves vertices off the surface path: guards / wrong side
        W = np.concatenate([1 / dims ** 2, [code]])
        full = [np.empty(s) for s in ((N1, 3), (N1, 3, 2), (N1, 3, 3), (N1, 3), (N1, 3), 2 * N1, 3, 3, 2, (2, 3))]
        F, l1, l2, _, _ = P._ell_model_into(th, p1, p2, D, W, 32, *full)
        y, Jy, e1, e2 = np.empty((N1, 3)), np.full((N1, 3, 2), np.nan), np.empty(3), np.empty(3)
        Ff, l1f, l2f = P._ell_final_into(th, p1, p2, D, W, 32, y, Jy, e1, e2)
        assert (Ff, l1f, l2f) == (F, l1, l2)
        assert np.array_equal(y, full[0]) and np.array_equal(e1, full[6]) and np.array_equal(e2, full[7])
        assert np.array_equal(Jy[[0, -1]], full[1][[0, -1]])


def test_batched_warm_solve_is_predictor_newton_and_derivatives():
    """_ell_warm_batch against the per-problem pieces: first-order predictor, _ellipsoid_newton (12
    iterations, step 2e-8, |g| 1e-8) and _ell_derivatives, then the quadrant test; if that fails,
    the same from the unpredicted previous solution, then (a wrap with a quadrant) the damped
    solver from it finished by Newton (30 iterations)."""
    dims, p1, p2, warm = _wrapped_problem()
    N1 = 33
    rng = np.random.default_rng(5)
    n_solved = n_retried = n_damped = 0
    for trial in range(8):
        q1, q2 = p1 + rng.normal(scale=5e-4, size=3), p2 + rng.normal(scale=5e-4, size=3)
        pcat = np.concatenate([q1, q2])
        # reference: the per-problem route (the predictor's sums in the kernel's order)
        pred = np.array([sum((warm["S"][i, c] * (pcat[c] - warm["p"][c]) for c in range(6)), 0.0)
                         for i in range(2 * N1)])
        D = P._chart_matrix(warm["k"], dims)[None]
        W = np.concatenate([1 / dims ** 2, [P._side_code((2, -1.0))]])[None]
        starts = [warm["th"] + pred.reshape(N1, 2), warm["th"]] if np.abs(pred).max() < 0.3 else [warm["th"]]
        for th0 in starts + ["damped"]:
            if isinstance(th0, str):  # the damped solver from the previous solution, then Newton (30 iterations)
                t0 = P._ellipsoid_damped(warm["th"][None], q1[None], q2[None], D, W, 32)
                th, m, ok = P._ellipsoid_newton(t0, q1[None], q2[None], D, W, 32, max_iter=30)
            else:
                th, m, ok = P._ellipsoid_newton(th0[None], q1[None], q2[None], D, W, 32)
            grad, hess, S, factored = P._ell_derivatives(m["e1"], m["e2"], m["l1"], m["l2"], m["Jy"], m["Hd"],
                                                         m["Ho"], m["cr"], m["v"])
            solved = ok[0] and factored[0] and P._on_side(m["y"][0], (2, -1.0))
            if solved:
                break
        n_retried += solved and th0 is warm["th"] and len(starts) == 2
        n_damped += solved and isinstance(th0, str)
        # the batch (of one)
        state = np.array([P.WRAP_ELLIPSOID])
        lw, gw, hw, yv = np.empty(1), np.empty((1, 6)), np.empty((1, 6, 6)), np.empty((1, N1, 3))
        th_new, S_new = np.empty((1, N1, 2)), np.empty((1, 2 * N1, 6))
        nfail = P._ell_warm_batch(np.array([[q1, q2]]), dims[None], np.array([-3.0]), 32, warm["th"][None],
                                  warm["p"][None], warm["S"][None], np.array([warm["k"]]), state, lw, gw, hw, yv,
                                  th_new, S_new)
        if not solved:  # (a large step: Newton fails; left for the restart path)
            assert nfail == 1 and state[0] == P.WRAP_ELLIPSOID_RESTART
            continue
        n_solved += 1
        assert nfail == 0 and state[0] == P.WRAP_ELLIPSOID
        # the same arithmetic (the factor of the last Newton iterate is the one _ell_derivatives
        # recomputes; the final pass is the model's): equal bit for bit
        assert lw[0] == m["F"][0] and np.array_equal(yv[0], m["y"][0]) and np.array_equal(th_new[0], th[0])
        assert np.array_equal(gw[0], grad[0]) and np.array_equal(hw[0], hess[0]) and np.array_equal(S_new[0], S[0])
    assert n_solved >= 5 and n_retried >= 1
    assert n_damped >= 1  # (one trial takes a step too large for Newton from either warm start)
    # no warm start (k = -1), or the wrong side: left for the restart path
    state = np.array([P.WRAP_ELLIPSOID, P.WRAP_ELLIPSOID])
    u = np.array([[p1, p2], [p1, p2]])
    nfail = P._ell_warm_batch(u, np.array([dims, dims]), np.array([-3.0, 3.0]), 32, np.array([warm["th"]] * 2),
                              np.array([warm["p"]] * 2), np.array([warm["S"]] * 2), np.array([-1, warm["k"]]),
                              state, np.empty(2), np.empty((2, 6)), np.empty((2, 6, 6)), np.empty((2, N1, 3)),
                              np.empty((2, N1, 2)), np.empty((2, 2 * N1, 6)))
    assert nfail == 2 and list(state) == [P.WRAP_ELLIPSOID_RESTART] * 2


# ----------------------------------------------------------------------------------- warm-start bookkeeping

def test_workspace_holds_the_last_solution(params, kinematics):
    """The warm starts live in the workspace (the PathSet is constant): after an evaluate each
    ellipsoid wrap's entry holds that pose's solution (k >= 0, its end points in ``wp``)."""
    ps = _ligament_paths(params)
    ws = ps.workspace()
    constants = copy.deepcopy(ps.__dict__.get("_constants"))
    for q in _poses():
        ps.evaluate(kinematics.compute(q), workspace=ws)
    assert ps._ell_wraps, "the packaged ligaments wrap over ellipsoids"
    solved = [j for j in ps._ell_wraps if ws.wk[j] >= 0]
    assert solved, "the packaged ligaments wrap at these poses"
    for j in solved:
        assert ws.wth[j].shape == (33, 2) and ws.wS[j].shape == (66, 6)
    for k, v in constants.items():  # the PathSet itself did not change
        assert np.array_equal(ps._constants[k], v)


def test_snapshot_restore_and_pickle_reproduce_results(params, kinematics):
    """Results depend on the warm starts only through the workspace: restoring a snapshot, or
    unpickling or deep-copying a workspace, gives the same numbers bit for bit."""
    A, B, C = (kinematics.compute(q) for q in _poses()[1:4])
    ps = _ligament_paths(params)
    ws = ps.workspace()
    ps.evaluate(A, workspace=ws)
    snap = ws.snapshot()
    frozen = pickle.dumps(ws)
    twin = pickle.loads(frozen)
    rB = ps.evaluate(B, workspace=ws)
    ps.evaluate(C, workspace=ws)
    ws.restore(snap)
    assert _same(ps.evaluate(B, workspace=ws), rB)
    assert _same(ps.evaluate(B, workspace=twin), rB)
    assert _same(ps.evaluate(C, workspace=copy.deepcopy(twin)), ps.evaluate(C, workspace=twin))
    assert _same(pickle.loads(pickle.dumps(ps)).evaluate(B, workspace=pickle.loads(frozen)), rB)


def test_cold_and_far_starts_reach_the_same_paths(params, kinematics):
    """Without a workspace a segment is solved from the cold start (as in a fresh one); from
    another pose's solution (restored), the predictor and Newton (or the restart) reach the same
    path, to the solver's tolerance."""
    states = [kinematics.compute(q) for q in _poses()]
    ps = _ligament_paths(params)
    ws = ps.workspace()
    ps.evaluate(states[2], workspace=ws)
    far = ws.snapshot()  # the solution at 40 deg
    cold = ps.evaluate(states[1])
    assert _same(cold, ps.evaluate(states[1], workspace=ps.workspace()))
    ws.restore(far)
    a = ps.evaluate(states[1], workspace=ws)
    twin = ps.workspace()
    twin.restore(far)
    assert _same(a, ps.evaluate(states[1], workspace=twin))  # the restored entries were the starts
    np.testing.assert_allclose(a.length, cold.length, rtol=0, atol=1e-10)  # (a far start: solver tolerance)


def test_restart_after_a_failed_warm_newton(params, kinematics):
    """A warm start that Newton cannot use (vertices 0.5 rad off: the first step exceeds 0.3 rad)
    is restarted (damped solver, cold starts) and lands on the cold path; the workspace then
    holds the new solution."""
    st = kinematics.compute(_poses()[2])
    ps = _ligament_paths(params)
    ws = ps.workspace()
    ref = ps.evaluate(st, workspace=ws)
    solved = {j: ws.wth[j].copy() for j in ps._ell_wraps if ws.wk[j] >= 0}
    assert solved
    for j in solved:
        ws.wth[j] += 0.5
    a = ps.evaluate(st, workspace=ws)
    np.testing.assert_allclose(a.length, ref.length, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.jacobian, ref.jacobian, rtol=0, atol=1e-9)
    for j, th in solved.items():  # the entries hold the restarted solutions
        assert np.abs(ws.wth[j] - th).max() < 1e-6
    b = ps.evaluate(st, workspace=ws)  # warm again from them
    np.testing.assert_allclose(b.length, ref.length, rtol=0, atol=1e-12)


def test_first_and_second_order_evaluations_agree(params, kinematics):
    ps = _ligament_paths(params)
    st = kinematics.compute(_poses()[3])
    ws = ps.workspace()
    ps.evaluate(st, workspace=ws)
    a = ps.evaluate(st, workspace=ws)
    b = ps.evaluate(st, second_order=False, workspace=ws)  # (b: one more Newton step from a)
    np.testing.assert_allclose(b.length, a.length, rtol=1e-14)
    np.testing.assert_allclose(b.jacobian, a.jacobian, rtol=0, atol=1e-12)
    assert b.hessian is None and a.hessian.shape == (len(ps.names), NQ, NQ)


# ----------------------------------------------------------------------------------- the stacked bodies

def test_body_stack_rows_are_the_states_bodies(params, kinematics):
    """KinematicState.stacked(): row 0 the fixed femur (identity, zeros, no columns), rows 1 and 2
    the tibia's and patella's arrays as computed; a missing Jacobian derivative is a zero row,
    flagged; one stack per state (the elements evaluated at it share it)."""
    q = _poses()[1]
    for kw in ({}, {"patella": False}, {"derivatives": False}):
        st = kinematics.compute(q, **kw)
        s = st.stacked()
        assert st.stacked() is s
        assert np.array_equal(s.rotation[0], np.eye(3)) and not s.translation[0].any()
        assert not s.jacobian[0].any() and not s.jacobian_derivative[0].any()
        for name in ("tibia", "patella"):
            b, body = P.BODY_INDEX[name], st.body(name)
            assert np.array_equal(s.rotation[b], body.rotation) and np.array_equal(s.translation[b], body.translation)
            assert np.array_equal(s.jacobian[b], body.jacobian)
            cols = kinematics.body_columns(name)
            assert tuple(s.columns[b]) == (cols.start, cols.stop)
            has = body.jacobian_derivative is not None
            assert s.has_derivative[b] == has
            dJ = body.jacobian_derivative if has else np.zeros_like(s.jacobian_derivative[b])
            assert np.array_equal(s.jacobian_derivative[b], dJ)
        assert s.columns[0, 0] == s.columns[0, 1] and s.has_derivative[0]


def test_second_order_needs_the_derivatives_of_the_bodies_used(params, kinematics, muscle_set):
    """Second order needs dJ of every body a path's points or wraps are fixed to, and only those: the
    ligaments (femur to tibia) evaluate without the patella's."""
    from knee3d.errors import Knee3dError
    from knee3d.muscles import MusclePaths
    st = kinematics.compute(_poses()[1], patella=False)
    full = kinematics.compute(_poses()[1])
    lig = _ligament_paths(params)
    assert _same(lig.evaluate(st), lig.evaluate(full))
    with pytest.raises(Knee3dError, match="jacobian_derivative"):
        MusclePaths(muscle_set).evaluate(st)
    with pytest.raises(Knee3dError, match="jacobian_derivative"):
        lig.evaluate(kinematics.compute(_poses()[1], derivatives=False))
    assert lig.evaluate(kinematics.compute(_poses()[1], derivatives=False), second_order=False).hessian is None


def test_number_of_coordinates_comes_from_the_state(params, kinematics, muscle_set):
    """nq is read from the stacked Jacobians: the same bodies with two extra (zero) coordinates give
    the same lengths, the same derivatives in the first 12 columns and zeros in the others; a
    workspace is sized for one nq."""
    from knee3d.errors import Knee3dError
    from knee3d.kinematics import BodyState, KinematicState
    from knee3d.muscles import MusclePaths

    def padded(b, extra=2):
        J = np.zeros((6, NQ + extra))
        J[:, :NQ] = b.jacobian
        dJ = np.zeros((6, NQ + extra, NQ + extra))
        dJ[:, :NQ, :NQ] = b.jacobian_derivative
        return BodyState(b.rotation, b.translation, J, dJ)

    for ps in (_ligament_paths(params), MusclePaths(muscle_set)):
        ws, wide = ps.workspace(), ps.workspace(NQ + 2)
        for q in _poses()[:3]:
            st = kinematics.compute(q)
            big = KinematicState(np.concatenate([q, [0.0, 0.0]]), padded(st.tibia), padded(st.patella))
            a, b = ps.evaluate(st, workspace=ws), ps.evaluate(big, workspace=wide)
            assert b.jacobian.shape == (len(ps.names), NQ + 2) and b.hessian.shape == (len(ps.names), NQ + 2, NQ + 2)
            assert np.array_equal(a.length, b.length) and np.array_equal(a.jacobian, b.jacobian[:, :NQ])
            assert np.array_equal(a.hessian, b.hessian[:, :NQ, :NQ])
            assert not b.jacobian[:, NQ:].any() and not b.hessian[:, NQ:].any() and not b.hessian[:, :, NQ:].any()
        with pytest.raises(Knee3dError, match="workspace for 14 coordinates"):
            ps.evaluate(st, workspace=wide)
