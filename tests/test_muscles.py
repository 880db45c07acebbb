"""Tests of knee3d.muscles and knee3d.muscle_parameters (paths, wrapping, Hill model, loader)."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from knee3d.errors import ParameterError
from knee3d.kinematics import KneeKinematics
from knee3d.muscle_parameters import MUSCLE_NAMES, base_muscle_file, load_muscle_set
from knee3d.muscles import (HillModel, MusclePaths, cylinder_wrap, ellipsoid_wrap,
                            lenhart_pose_to_q, muscle_generalized_force)

FIXTURE = Path(__file__).parent / "fixtures" / "opensim-lenhart2015-muscle-lengths.csv"
ELLIPSOID_MUSCLES = ("GASLAT", "GASMED", "GRA")


@pytest.fixture(scope="module")
def muscle_set():
    return load_muscle_set()


@pytest.fixture(scope="module")
def model(muscle_set):
    from knee3d.parameters import load_parameters
    shank = load_parameters().shank
    kin = KneeKinematics(shank.mass_kg, shank.com_m)
    return kin, MusclePaths(muscle_set)


def poses():
    rng = np.random.default_rng(7)
    out = []
    for knee_deg, pf_deg in ((5, 10), (45, 30), (95, 60)):
        q = lenhart_pose_to_q(math.radians(knee_deg), math.radians(pf_deg))
        q[0:3] += rng.normal(scale=2e-3, size=3)
        q[4:6] += rng.normal(scale=0.05, size=2)
        q[6:9] += rng.normal(scale=2e-3, size=3)
        q[10:12] += rng.normal(scale=0.05, size=2)
        out.append(q)
    # patella translated posteriorly-distally: all four quadriceps wrap over KnExt cylinders
    out.append(lenhart_pose_to_q(1.0, math.radians(30), pf_translation_m=(0.03, -0.03, 0.004)))
    return out


# ---------------------------------------------------------------------------------- parameters

def test_default_file_loads(muscle_set):
    assert muscle_set.names == MUSCLE_NAMES
    assert all(m.max_isometric_force > 0 and m.optimal_fiber_length > 0 for m in muscle_set.muscles)
    with pytest.raises(KeyError, match="valid names"):
        muscle_set.muscle("QUAD")


@pytest.mark.parametrize("old,new,field", [
    ("[muscles.TFL]", "[muscles.TFLX]", "muscles.TFLX: not in any muscle group"),  # a muscle in no group
    ("max_isometric_force = 848.8", "max_isometric_force = -848.8", "muscles.RF.max_isometric_force"),
    ("max_isometric_force = 848.8", "max_isometric_force = nan", "muscles.RF.max_isometric_force"),
    ("max_isometric_force = 848.8", "max_isometric_force = 848.8\nmax_force = 1.0", "unknown key"),
    ("tendon_slack_length = 0.3405283560854377", "tendon_slack_length = 0.0",
     "muscles.RF.tendon_slack_length"),
    ('curves = "millard2012"', 'curves = "hill1938"', "hill.curves"),
    ("minimum_activation = 0.01  #", "minimum_activation = 1.0  #", "hill.minimum_activation"),
    ("minimum_activation = 0.01  #", "minimum_activation = -0.01  #", "hill.minimum_activation"),
    ("active_minimum_value = 0.0", "active_minimum_value = -0.1", "hill.active_minimum_value"),
    ("active_shallow_ascending_slope = 0.8616", "", r"missing key\(s\) \['active_shallow_ascending_slope'\]"),
    ("passive_strain_at_one_norm_force = 2.0", "passive_strain_at_one_norm_force = -2.0",
     "muscles.RF.passive_strain_at_one_norm_force"),
])
def test_bad_file_raises_parameter_error(tmp_path, old, new, field):
    text = base_muscle_file().read_text()
    assert old in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(old, new, 1))
    with pytest.raises(ParameterError, match=field) as exc:
        load_muscle_set(bad)
    assert str(bad) in str(exc.value)


def test_base_file_carries_the_source_models_curves():
    """lenhart2015.osim: Millard curves, activation floor 0.01, active minimum 0, passive strain 2 for
    the quadriceps and gastrocnemii (per muscle) and OpenSim's 0.7 for the others."""
    ms = load_muscle_set(base_muscle_file())
    assert ms.hill.curves == "millard2012" and ms.hill.minimum_activation == 0.01
    assert ms.hill.active_minimum_value == 0.0 and ms.hill.passive_strain_at_one_norm_force == 0.7
    stiff = {"RF", "VMED", "VINT", "VLAT", "GASLAT", "GASMED"}
    for m in ms.muscles:
        assert m.passive_strain_at_one_norm_force == (2.0 if m.name in stiff else None), m.name
    hill = HillModel(ms)
    np.testing.assert_array_equal(hill.passive_strain, [2.0 if n in stiff else 0.7 for n in ms.names])


def test_per_muscle_passive_strain_changes_only_that_muscle(muscle_set):
    """Stretched passive muscles: a stiffer passive curve (smaller strain at F0) on one muscle
    raises that muscle's force and leaves the others unchanged."""
    hill = HillModel(muscle_set)
    l0 = np.array([m.optimal_fiber_length for m in muscle_set.muscles])
    lts = np.array([m.tendon_slack_length for m in muscle_set.muscles])
    L = lts + 1.4 * l0
    a = np.zeros(13)
    base = hill.solve(L, a).tendon_force
    stiffer = HillModel(muscle_set.replace_muscle("VLAT", passive_strain_at_one_norm_force=0.5)).solve(L, a).tendon_force
    i = muscle_set.names.index("VLAT")
    assert stiffer[i] > 1.5 * base[i] > 0
    np.testing.assert_array_equal(np.delete(stiffer, i), np.delete(base, i))


def test_shank_mass_belongs_to_the_knee_file(tmp_path):
    bad = tmp_path / "shank.toml"
    bad.write_text(base_muscle_file().read_text() + "\n[shank]\nmass_kg = 4.0\ncenter_of_mass = [0.0, -0.25, 0.0]\n")
    with pytest.raises(ParameterError, match="shank: the shank's mass .* knee parameter file"):
        load_muscle_set(bad)


def test_a_muscle_file_holds_any_set_of_muscles(tmp_path, model):
    """Any non-empty set of the grouped muscles loads, in MUSCLE_NAMES order (here 12: SAR left out),
    and its paths and Hill model evaluate; no muscle, or a muscle in no group, is one error line
    naming the file and the field."""
    text = base_muscle_file().read_text()
    start = text.index("# sart_r")
    end = text.index("# tfl_r")
    twelve = tmp_path / "twelve.toml"
    twelve.write_text(text[:start] + text[end:])
    ms = load_muscle_set(twelve)
    assert ms.names == tuple(n for n in MUSCLE_NAMES if n != "SAR")
    full = load_muscle_set(base_muscle_file())
    assert all(m == full.muscle(m.name) for m in ms.muscles)
    st = model[0].compute(lenhart_pose_to_q(math.radians(40.0), math.radians(24.0)))
    ev, ref = MusclePaths(ms).evaluate(st), MusclePaths(full).evaluate(st)
    keep = [full.names.index(n) for n in ms.names]
    assert ev.jacobian.shape == (12, 12) and ev.hessian.shape == (12, 12, 12)
    np.testing.assert_allclose(ev.length, ref.length[keep], rtol=0, atol=1e-12)
    np.testing.assert_allclose(ev.jacobian, ref.jacobian[keep], rtol=0, atol=1e-12)
    assert HillModel(ms).solve(ev.length, np.ones(12)).tendon_force.shape == (12,)

    empty = tmp_path / "empty.toml"
    empty.write_text(text[:text.index("[muscles.RF]")] + "[muscles]\n")
    with pytest.raises(ParameterError, match=r"muscles: no muscle") as exc:
        load_muscle_set(empty)
    assert str(empty) in str(exc.value) and "\n" not in str(exc.value)
    stranger = tmp_path / "stranger.toml"
    stranger.write_text(text.replace("[muscles.TFL]", "[muscles.ADDMAG]"))
    with pytest.raises(ParameterError, match=r"muscles\.ADDMAG: not in any muscle group") as exc:
        load_muscle_set(stranger)
    assert str(stranger) in str(exc.value) and "\n" not in str(exc.value)


def test_replace_muscle_is_a_validated_copy(muscle_set):
    new = muscle_set.replace_muscle("RF", max_isometric_force=1000.0)
    assert new.muscle("RF").max_isometric_force == 1000.0
    assert muscle_set.muscle("RF").max_isometric_force != 1000.0
    with pytest.raises(ParameterError, match="max_isometric_force"):
        muscle_set.replace_muscle("RF", max_isometric_force=0.0)


# ---------------------------------------------------------------------------------- paths

@pytest.mark.parametrize("k", range(4))
def test_first_and_second_derivatives_match_finite_differences(model, k):
    kin, paths = model
    q = poses()[k]
    ev = paths.evaluate(kin.compute(q))
    h = 1e-6
    dL_fd = np.zeros((13, 12))
    d2L_fd = np.zeros((13, 12, 12))
    for j in range(12):
        e = np.zeros(12)
        e[j] = h
        ep, em = paths.evaluate(kin.compute(q + e)), paths.evaluate(kin.compute(q - e))
        dL_fd[:, j] = (ep.length - em.length) / (2 * h)
        d2L_fd[:, :, j] = (ep.jacobian - em.jacobian) / (2 * h)
    # moment arms are -dL/dq: analytic first derivatives vs central differences of the length
    np.testing.assert_allclose(ev.moment_arms, -dL_fd, atol=1e-7)
    np.testing.assert_allclose(ev.hessian, d2L_fd, atol=2e-5)
    np.testing.assert_allclose(ev.hessian, np.swapaxes(ev.hessian, 1, 2), atol=1e-9)
    if k == 3:
        assert ev.wrap_active[[paths.names.index(n) for n in ("RF", "VMED", "VINT", "VLAT")]].all()


def test_wraps_are_exercised(model):
    kin, paths = model
    flags = np.array([paths.evaluate(kin.compute(q), second_order=False).wrap_active for q in poses()])
    for name in ("RF", "VMED", "VINT", "VLAT", "GASLAT", "GASMED", "GRA"):
        assert flags[:, paths.names.index(name)].any(), name


def _brute_force_cylinder(p1, p2, R):
    """min over tangent points (a, za, b, zb) of |p1-T1| + helix(T1,T2) + |T2-p2| (ccw helix)."""
    def f(v):
        a, za, b, zb = v
        t1 = np.array([R * np.cos(a), R * np.sin(a), za])
        t2 = np.array([R * np.cos(b), R * np.sin(b), zb])
        # the straight parts must not enter the cylinder: (p - T) . radial(T) >= 0
        vis = min(0.0, (p1 - t1)[:2] @ t1[:2]) ** 2 + min(0.0, (p2 - t2)[:2] @ t2[:2]) ** 2
        return (np.linalg.norm(p1 - t1) + np.hypot(R * (b - a), zb - za) + np.linalg.norm(p2 - t2)
                + 1e6 * vis)
    x0 = [np.arctan2(p1[1], p1[0]) + 0.5, p1[2], np.arctan2(p2[1], p2[0]) - 0.5, p2[2]]
    res = minimize(f, x0, method="Nelder-Mead", options={"xatol": 1e-12, "fatol": 1e-14, "maxiter": 20000})
    return res.fun


def test_cylinder_matches_analytic_geodesic():
    R = 0.025
    p1 = np.array([0.06, -0.03, -0.02])   # angle -0.46 rad
    p2 = np.array([-0.04, 0.05, 0.03])    # angle 2.25 rad: counter-clockwise is the short way
    L, g, H, active, T = cylinder_wrap(p1, p2, R)
    assert active
    # closed form derived here: unroll the cylinder; the path is a straight line in the plane
    rho1, rho2 = np.hypot(*p1[:2]), np.hypot(*p2[:2])
    sep = np.arctan2(p2[1], p2[0]) - np.arctan2(p1[1], p1[0])
    arc = R * (sep - np.arccos(R / rho1) - np.arccos(R / rho2))
    straight = np.sqrt(rho1 ** 2 - R ** 2) + np.sqrt(rho2 ** 2 - R ** 2)
    expected = np.hypot(straight + arc, p2[2] - p1[2])
    assert L == pytest.approx(expected, rel=1e-13)
    assert L == pytest.approx(_brute_force_cylinder(p1, p2, R), abs=1e-9)
    # tangent points on the surface, tangent lines perpendicular to the radius there
    np.testing.assert_allclose(np.hypot(T[:, 0], T[:, 1]), R, rtol=1e-12)
    assert abs((p1 - T[0])[:2] @ T[0, :2]) < 1e-12
    assert abs((p2 - T[1])[:2] @ T[1, :2]) < 1e-12
    # envelope theorem: dL/dp1 = unit vector from T1 to p1
    np.testing.assert_allclose(g[:3], (p1 - T[0]) / np.linalg.norm(p1 - T[0]), atol=1e-12)
    # a line that misses the cylinder is straight
    L0, *_ , act0, _ = cylinder_wrap(p1, p1 + np.array([0.0, 0.05, 0.01]), R)
    assert not act0 and L0 == pytest.approx(np.hypot(0.05, 0.01))


def _fd_grad_hess(fun, p, h=1e-7):
    g = np.zeros(6)
    H = np.zeros((6, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        rp, rm = fun(p + e), fun(p - e)
        g[j] = (rp[0] - rm[0]) / (2 * h)
        H[:, j] = (rp[1] - rm[1]) / (2 * h)
    return g, H


@pytest.mark.parametrize("kind", ["cylinder", "ellipsoid"])
def test_wrap_gradient_and_hessian(kind):
    p = np.array([0.06, -0.03, -0.02, -0.04, 0.05, 0.03])
    if kind == "cylinder":
        fun = lambda x: cylinder_wrap(x[:3], x[3:], 0.025)[:3]
    else:
        fun = lambda x: ellipsoid_wrap(x[:3], x[3:], (0.03, 0.025, 0.05), 16)[:3]
    L, g, H = fun(p)
    g_fd, H_fd = _fd_grad_hess(fun, p)
    np.testing.assert_allclose(g, g_fd, atol=1e-7)
    np.testing.assert_allclose(H, H_fd, atol=1e-4 * np.abs(H).max())


def test_ellipsoid_on_a_sphere_converges_to_the_great_circle():
    R = 0.03
    p1, p2 = np.array([0.05, 0.01, 0.02]), np.array([-0.04, -0.035, -0.01])
    # great circle in the plane of p1, p2 and the centre (derived here)
    d1, d2 = np.linalg.norm(p1), np.linalg.norm(p2)
    sep = np.arccos(p1 @ p2 / (d1 * d2))
    theta = sep - np.arccos(R / d1) - np.arccos(R / d2)
    exact = np.sqrt(d1 ** 2 - R ** 2) + np.sqrt(d2 ** 2 - R ** 2) + R * theta
    errs = []
    ns = (8, 16, 32)
    for n in ns:
        L = ellipsoid_wrap(p1, p2, (R, R, R), n)[0]
        # an inscribed polygon is shorter than the arc, by about n equal chords of the exact arc,
        # R theta - 2 n R sin(theta / 2n) ~ R theta^3 / (24 n^2) (its end points may also slide)
        assert 0.0 < exact - L <= 1.5 * R * theta ** 3 / (24 * n ** 2)
        errs.append(exact - L)
    order = -np.polyfit(np.log(ns), np.log(errs), 1)[0]
    assert order == pytest.approx(2.0, abs=0.2)


# ---------------------------------------------------------------------------------- OpenSim fixture

def _fixture_rows():
    with open(FIXTURE) as fh:
        return list(csv.DictReader(fh))


def test_against_opensim_fixture(model):
    """Lenhart 2015 in OpenSim 4.6: straight and cylinder-wrapped paths agree to the table's
    rounding (1e-6 m); ellipsoid-wrapped paths (OpenSim's own approximate ellipsoid algorithm vs
    our equal-chord geodesic) to 0.1 mm in length and 0.5 mm in moment arm."""
    kin, paths = model
    rows = _fixture_rows()
    cache = {}
    worst = {}
    for r in rows:
        key = (r["knee_flex_deg"], r["pf_flex_deg"])
        if key not in cache:
            q = lenhart_pose_to_q(math.radians(float(key[0])), math.radians(float(key[1])))
            cache[key] = paths.evaluate(kin.compute(q), second_order=False)
        ev = cache[key]
        i = paths.names.index(r["muscle"])
        e = (abs(ev.length[i] - float(r["length_m"])),
             abs(ev.moment_arms[i, 3] - float(r["knee_flex_moment_arm_m"])),
             abs(ev.moment_arms[i, 9] - float(r["pf_flex_moment_arm_m"])))
        worst[r["muscle"]] = np.maximum(worst.get(r["muscle"], 0.0), e)
    assert set(worst) == set(MUSCLE_NAMES)
    for name, (eL, eknee, epf) in worst.items():
        if name in ELLIPSOID_MUSCLES:
            assert eL < 1e-4 and eknee < 5e-4 and epf < 1e-6, (name, eL, eknee, epf)
        else:
            assert eL < 1.5e-6 and eknee < 1.5e-6 and epf < 1.5e-6, (name, eL, eknee, epf)


# ---------------------------------------------------------------------------------- Hill model

def _direct_balance(ms, F_T, L, a):
    """Force balance written out independently: F_T - F0 (a f_L + f_PE) cos(alpha), with the curves
    evaluated through their public forms (Thelen 2003 formulas, or the Millard 2012 BezierCurves that
    tests/test_muscle_curves.py checks against OpenSim)."""
    from knee3d.muscle_curves import active_force_length_curve, fiber_force_length_curve
    out = []
    h = ms.hill
    if h.curves == "millard2012":
        act = active_force_length_curve(h.active_min_norm_fiber_length, h.active_transition_norm_fiber_length,
                                        h.active_max_norm_fiber_length, h.active_shallow_ascending_slope,
                                        h.active_minimum_value)
    for m, F, Lm, am in zip(ms.muscles, F_T, L, a):
        lt = m.tendon_slack_length * (1 + h.tendon_strain_at_one_norm_force * F / m.max_isometric_force)
        w = m.optimal_fiber_length * math.sin(m.pennation_angle_at_optimal)
        lm = math.hypot(w, Lm - lt)
        ln = lm / m.optimal_fiber_length
        e0 = h.passive_strain_at_one_norm_force if m.passive_strain_at_one_norm_force is None \
            else m.passive_strain_at_one_norm_force
        if h.curves == "millard2012":
            fl = act.value(ln)[0]
            fp = fiber_force_length_curve(0.0, e0).value(ln)[0]
        else:
            fl = math.exp(-(ln - 1) ** 2 / h.active_force_length_width)
            b = 0.005  # the documented C1 blend of the passive onset over |l/l0 - 1| < b
            d = ln - 1
            z = d if d >= b else (0.0 if d <= -b else (d + b) ** 2 / (4 * b))
            fp = (math.exp(h.passive_force_shape * z / e0) - 1) / (math.exp(h.passive_force_shape) - 1)
        out.append(F - m.max_isometric_force * (am * fl + fp) * (Lm - lt) / lm)
    return np.array(out)


@pytest.fixture(scope="module", params=["millard2012", "thelen2003"])
def hill_muscles(request, muscle_set):
    """The muscles with each curve family (Thelen: the Thelen 2003 constants of HillConstants)."""
    import dataclasses
    from knee3d.muscle_parameters import HillConstants
    if request.param == muscle_set.hill.curves:
        return muscle_set
    if request.param == "thelen2003":
        hill = HillConstants()
    else:
        hill = HillConstants(curves="millard2012", passive_strain_at_one_norm_force=0.7,
                             tendon_strain_at_one_norm_force=0.049, minimum_activation=0.01, active_minimum_value=0.0)
    return dataclasses.replace(muscle_set, hill=hill)


def test_passive_onset_blend_is_c1_and_small():
    from knee3d.muscles import PASSIVE_ONSET_BLEND as b, passive_force_length
    k, e0 = 5.0, 0.6
    for l in (1 - b, 1 + b):
        lo, dlo = passive_force_length(l - 1e-9, k, e0)
        hi, dhi = passive_force_length(l + 1e-9, k, e0)
        np.testing.assert_allclose([lo, dlo], [hi, dhi], atol=1e-7)
    # departure from the unblended Thelen curve is at most its slope at onset times b/4
    l = np.linspace(0.98, 1.02, 401)
    thelen = np.where(l > 1, np.expm1(k * (l - 1) / e0) / np.expm1(k), 0.0)
    f, _ = passive_force_length(l, k, e0)
    assert np.abs(f - thelen).max() <= (k / e0 / np.expm1(k)) * b / 4 * 1.01


@pytest.mark.parametrize("a_val", [0.0, 0.3, 1.0])
def test_hill_solution_satisfies_force_balance(hill_muscles, a_val):
    muscle_set = hill_muscles
    hill = HillModel(muscle_set)
    l0 = np.array([m.optimal_fiber_length for m in muscle_set.muscles])
    lts = np.array([m.tendon_slack_length for m in muscle_set.muscles])
    for stretch in (0.7, 1.0, 1.3):
        L = lts + stretch * l0
        a = np.full(13, a_val)
        sol = hill.solve(L, a)
        assert sol.converged.all()
        np.testing.assert_allclose(_direct_balance(muscle_set, sol.tendon_force, L, a), 0.0, atol=1e-6)
        assert (sol.tendon_force >= 0).all()
        # exact dF/dL (implicit function theorem) vs central differences of the solve
        h = 1e-7
        fd = (hill.solve(L + h, a).tendon_force - hill.solve(L - h, a).tendon_force) / (2 * h)
        np.testing.assert_allclose(sol.dforce_dlength, fd, rtol=1e-5, atol=1e-3)


def test_hill_slack_tendon_gives_zero_force(hill_muscles):
    muscle_set = hill_muscles
    hill = HillModel(muscle_set)
    lts = np.array([m.tendon_slack_length for m in muscle_set.muscles])
    sol = hill.solve(0.99 * lts, np.ones(13))
    assert (sol.tendon_force == 0).all() and (sol.dforce_dlength == 0).all()


def test_generalized_force_and_its_jacobian(muscle_set, model):
    kin, paths = model
    hill = HillModel(muscle_set)
    a = np.linspace(0.1, 1.0, 13)

    def tau(q):
        ev = paths.evaluate(kin.compute(q))
        sol = hill.solve(ev.length, a)
        return muscle_generalized_force(sol.tendon_force, sol.dforce_dlength, ev.jacobian, ev.hessian)

    q = poses()[1]
    t0, jac = tau(q)
    ev = paths.evaluate(kin.compute(q))
    np.testing.assert_allclose(t0, -hill.solve(ev.length, a).tendon_force @ ev.jacobian)
    h = 1e-6
    fd = np.column_stack([(tau(q + h * e)[0] - tau(q - h * e)[0]) / (2 * h) for e in np.eye(12)])
    np.testing.assert_allclose(jac, fd, atol=1e-3 * np.abs(jac).max())


def test_ellipsoid_warm_start_does_not_change_the_result(muscle_set, model):
    """The warm-started batched Newton (predictor from the last solution) and a fresh instance
    (damped cold start) converge to the same vertex path, so L, dL/dq, d2L/dq2 agree."""
    kin, _ = model
    warm = MusclePaths(muscle_set)
    for deg in (5.0, 15.0, 30.0, 40.0):  # continuation; cold starts fail near 25, 35, 45 deg (docs)
        st = kin.compute(lenhart_pose_to_q(math.radians(deg), math.radians(30)))
        a = warm.evaluate(st)
        b = MusclePaths(muscle_set).evaluate(st)
        assert a.wrap_active[[warm.names.index(n) for n in ELLIPSOID_MUSCLES]].any()
        np.testing.assert_allclose(a.length, b.length, atol=1e-12)
        np.testing.assert_allclose(a.jacobian, b.jacobian, atol=1e-9)
        np.testing.assert_allclose(a.hessian, b.hessian, atol=1e-6)


@pytest.mark.parametrize("changes,field", [
    ({"curves": "hill1938"}, "hill.curves"), ({"minimum_activation": 1.0}, "hill.minimum_activation"),
    ({"active_minimum_value": -0.1}, "hill.active_minimum_value"),
    ({"passive_strain_at_one_norm_force": 0.0}, "hill.passive_strain_at_one_norm_force"),
    ({"tendon_strain_at_one_norm_force": float("nan")}, "hill.tendon_strain_at_one_norm_force"),
])
def test_hill_constants_are_validated(muscle_set, changes, field):
    """The same checks for a file, dataclasses.replace and a sensitivity-study path."""
    import dataclasses
    from knee3d.experiments.sensitivity.model import ModelParameters
    with pytest.raises(ParameterError, match=field):
        dataclasses.replace(muscle_set.hill, **changes)
    (name, value), = changes.items()
    if name != "curves":
        with pytest.raises(ParameterError, match=field):
            ModelParameters.load().with_value(f"muscles.hill.{name}", value)
