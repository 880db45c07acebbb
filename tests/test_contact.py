import dataclasses
import decimal

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import integrate

from knee3d.contact import (TibiofemoralContact, blankevoort1991_contact_energy, blankevoort1991_contact_force,
                            blankevoort1991_contact_stiffness, blankevoort1991_peak_pressure, paraboloid_contact_area,
                            paraboloid_contact_energy, paraboloid_contact_force, paraboloid_contact_stiffness,
                            paraboloid_peak_pressure)
from knee3d.equilibrium import PassiveKnee, SolverOptions, TibialLoad, solve_equilibrium
from knee3d.errors import ContactError
from knee3d.kinematics import NQ, wrench_generalized_force
from conftest import central_difference

pose = st.lists(st.floats(-1, 1), min_size=6, max_size=6)
K, H, R1, R2 = 18.97e6, 0.006, 0.020, 0.030  # aggregate modulus (Pa), layer thickness, radii (m)

# per law: (force, stiffness dF/ddelta, energy, peak pressure, local pressure p(d), dp/dd)
LAWS = {
    "linear": (paraboloid_contact_force, paraboloid_contact_stiffness, paraboloid_contact_energy,
               paraboloid_peak_pressure, lambda d: K * d / H, lambda d: K / H),
    "blankevoort1991": (blankevoort1991_contact_force, blankevoort1991_contact_stiffness,
                        blankevoort1991_contact_energy, blankevoort1991_peak_pressure,
                        lambda d: -K * np.log1p(-d / H), lambda d: K / (H - d)),
}


def _with_law(params, law):
    return dataclasses.replace(params, contact={c: dataclasses.replace(v, layer_law=law)
                                                for c, v in params.contact.items()})


@pytest.fixture(scope="module")
def knee_blankevoort(params):
    return PassiveKnee(_with_law(params, "blankevoort1991"))


@pytest.fixture(scope="module")
def knee_linear(params):
    return PassiveKnee(_with_law(params, "linear"))


def _q(v, flexion=0.6):
    q = np.zeros(NQ)
    q[:6] = np.array(v) * np.array([0.002, 0.001, 0.002, 0.6, 0.05, 0.15]) + [0, 0.0008, 0, flexion, 0, 0]
    return q


def _seat(knee, q, depth, deepest=True):
    """q shifted along the tibial long axis until the deepest (or shallowest) compartment overlaps by ``depth``."""
    q = q.copy()
    tib = knee.kinematics.compute(q, False).tibia
    d = knee.contact.evaluate(tib, False, False).depth
    q[:3] += (depth - (d.max() if deepest else d.min())) * tib.rotation[:, 1]
    return q


def _over_ellipse(fun, delta):
    """Integral of fun(d) over the ellipse d = delta - x^2/2R1 - y^2/2R2 > 0 (four quarters, scipy dblquad)."""
    a, b = np.sqrt(2 * R1 * delta), np.sqrt(2 * R2 * delta)
    val, _ = integrate.dblquad(lambda y, x: fun(max(delta - x**2 / (2 * R1) - y**2 / (2 * R2), 0.0)), 0, a, 0,
                               lambda x: b * np.sqrt(max(1 - (x / a) ** 2, 0.0)), epsabs=0, epsrel=1e-11)
    return 4 * val


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("ratio", [0.01, 0.05, 0.25, 0.5, 0.67, 0.9])
def test_closed_forms_match_quadrature_of_the_pressure(law, ratio):
    """F = int p dA, dF/ddelta = int dp/dd dA (p(0) = 0: no boundary term), U = int int_0^d p dA,
    p_max = p(delta), area = pi a1 a2, against scipy quadrature over the contact ellipse."""
    force, stiffness, energy, peak, p, dp = LAWS[law]
    delta = ratio * H
    np.testing.assert_allclose(force(delta, K, H, R1, R2), _over_ellipse(p, delta), rtol=1e-9)
    np.testing.assert_allclose(stiffness(delta, K, H, R1, R2), _over_ellipse(dp, delta), rtol=1e-9)
    density = lambda d: integrate.quad(p, 0.0, d, epsabs=0, epsrel=1e-12)[0]  # noqa: E731 (energy per area)
    np.testing.assert_allclose(energy(delta, K, H, R1, R2), _over_ellipse(density, delta), rtol=1e-8)
    np.testing.assert_allclose(peak(delta, K, H), p(delta), rtol=1e-13)
    np.testing.assert_allclose(paraboloid_contact_area(delta, R1, R2), _over_ellipse(lambda d: 1.0, delta), rtol=1e-9)


@pytest.mark.parametrize("law", LAWS)
def test_energy_derivative_is_force_and_force_derivative_is_stiffness(law):
    force, stiffness, energy, _, _, _ = LAWS[law]
    for ratio in (0.003, 0.05, 0.0999, 0.1001, 0.3, 0.67, 0.95):
        # step small against both delta and h - delta: central-difference truncation
        # (e^2/6) d^3/ddelta^3 ~ 1e-10 relative, round-off below 1e-9
        delta, e = ratio * H, 1e-5 * min(ratio, 1 - ratio) * H
        dU = (energy(delta + e, K, H, R1, R2) - energy(delta - e, K, H, R1, R2)) / (2 * e)
        dF = (force(delta + e, K, H, R1, R2) - force(delta - e, K, H, R1, R2)) / (2 * e)
        np.testing.assert_allclose(dU, force(delta, K, H, R1, R2), rtol=1e-7)
        np.testing.assert_allclose(dF, stiffness(delta, K, H, R1, R2), rtol=1e-7)


@pytest.mark.parametrize("law", LAWS)
def test_no_load_without_contact(law):
    force, stiffness, energy, peak, _, _ = LAWS[law]
    for delta in (0.0, -1e-4):
        assert force(delta, K, H, R1, R2) == 0.0 and stiffness(delta, K, H, R1, R2) == 0.0
        assert energy(delta, K, H, R1, R2) == 0.0 and peak(delta, K, H) == 0.0
        assert paraboloid_contact_area(delta, R1, R2) == 0.0


def test_blankevoort_law_matches_high_precision_closed_form():
    """The closed forms (series below delta/h = 0.1, where delta + (h - delta) ln(1 - delta/h) cancels)
    against the same formulas in 60-digit decimal arithmetic, from delta/h = 1e-7 to 0.999."""
    decimal.getcontext().prec = 60
    D = decimal.Decimal
    s, h = D(2) * D(np.pi) * D(K) * (D(R1) * D(R2)).sqrt(), D(H)
    for ratio in np.concatenate([np.geomspace(1e-7, 0.999, 60), [0.1 * (1 - 1e-12), 0.1, 0.1 * (1 + 1e-12)]]):
        d = D(float(ratio * H))
        L = (1 - d / h).ln()
        F = s * (d + (h - d) * L)
        U = s * (D(3) * d * d / 4 - h * d / 2 - (h - d) ** 2 * L / 2)
        np.testing.assert_allclose(blankevoort1991_contact_force(float(d), K, H, R1, R2), float(F), rtol=1e-13)
        np.testing.assert_allclose(blankevoort1991_contact_energy(float(d), K, H, R1, R2), float(U), rtol=1e-13)
        np.testing.assert_allclose(blankevoort1991_contact_stiffness(float(d), K, H, R1, R2), float(-s * L),
                                   rtol=1e-14)


def test_blankevoort_law_tends_to_linear_law_at_third_order():
    """F_B - F_lin = pi K sqrt(R1R2) delta^3/(3h^2) + O(delta^4): observed order 3 (polyfit), likewise
    order 4 for the energy and order 2 for the stiffness; the relative difference of F tends to 0."""
    delta = np.geomspace(1e-3, 1e-2, 8) * H
    diffs = {
        "force": blankevoort1991_contact_force(delta, K, H, R1, R2) - paraboloid_contact_force(delta, K, H, R1, R2),
        "energy": blankevoort1991_contact_energy(delta, K, H, R1, R2) - paraboloid_contact_energy(delta, K, H, R1, R2),
        "stiffness": (blankevoort1991_contact_stiffness(delta, K, H, R1, R2)
                      - paraboloid_contact_stiffness(delta, K, H, R1, R2)),
    }
    for name, order in (("force", 3), ("energy", 4), ("stiffness", 2)):
        slope = np.polyfit(np.log(delta), np.log(diffs[name]), 1)[0]
        assert abs(slope - order) < 0.01, (name, slope)
    leading = np.pi * K * np.sqrt(R1 * R2) * delta**3 / (3 * H**2)
    np.testing.assert_allclose(diffs["force"][0], leading[0], rtol=1e-3)  # next term: (delta/2h) relative
    rel = diffs["force"] / paraboloid_contact_force(delta, K, H, R1, R2)
    np.testing.assert_allclose(rel, delta / (3 * H), rtol=1e-2)  # F_B / F_lin = 1 + delta/(3h) + ...


def test_blankevoort_law_is_undefined_for_a_crushed_layer():
    for delta in (H, 1.2 * H):
        for fun in (blankevoort1991_contact_force, blankevoort1991_contact_stiffness, blankevoort1991_contact_energy):
            assert np.isnan(fun(delta, K, H, R1, R2))
        assert np.isnan(blankevoort1991_peak_pressure(delta, K, H))
        assert np.isfinite(paraboloid_contact_force(delta, K, H, R1, R2))  # the linear law has no limit
    # just below: the force stays below its bound 2 pi K h sqrt(R1 R2) while the stiffness diverges
    f_max = 2 * np.pi * K * H * np.sqrt(R1 * R2)
    assert f_max * (1 - 1e-6) < blankevoort1991_contact_force(H * (1 - 1e-9), K, H, R1, R2) < f_max
    assert blankevoort1991_contact_stiffness(H * (1 - 1e-9), K, H, R1, R2) > 20 * f_max / H


@given(pose)
def test_contact_conditions_hold_at_returned_point(knee, v):
    tib = knee.kinematics.compute(_q(v)).tibia
    con = knee.contact.evaluate(tib)
    for i, surf in enumerate(knee.contact.femoral_surfaces):
        x = con.femur_points[i]
        assert abs(surf.value(x)) < 1e-12  # on the femoral surface
        g = surf.gradient(x)
        n_a = g / np.linalg.norm(g)
        t1 = np.cross(n_a, [1.0, 0, 0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n_a, t1)
        n_b = con.normals[i]
        r_ab = con.tibia_points[i] - x
        for t in (t1, t2):
            assert abs(t @ n_b) < 1e-11  # Kim eq. 1
            assert abs(t @ r_ab) < 1e-14  # Kim eq. 2 (metres)
        # the tibial point lies on the plateau plane
        plane = knee.contact.plateaus[i]
        p_world = tib.points_to_world(plane.point[None])[0]
        assert abs((con.tibia_points[i] - p_world) @ n_b) < 1e-15
        # depth is the distance along the common normal
        np.testing.assert_allclose(np.linalg.norm(r_ab), abs(con.depth[i]), atol=1e-15)


def test_newton_point_matches_ellipsoid_closed_form_from_any_start(knee, rng):
    contact = TibiofemoralContact(knee.params)
    for _ in range(10):
        n = np.array([0.0, 1.0, 0.0]) + rng.normal(size=3) * 0.4
        n /= np.linalg.norm(n)
        normals = np.array([n, n])
        x, mu, _ = contact.find_contact_points(normals)  # cold (no workspace)
        for i, comp in enumerate(contact.names):
            c = np.array(knee.params.condyles[comp].center_m)
            a = np.array(knee.params.condyles[comp].semi_axes_m)
            # the point of an ellipsoid with outward normal -n: c - A^-1 n / sqrt(n^T A^-1 n)
            Ainv = np.diag(a**2)
            expect = c - Ainv @ n / np.sqrt(n @ Ainv @ n)
            np.testing.assert_allclose(x[i], expect, atol=1e-12)
        # a warm start from elsewhere on the surface converges to the same point
        ws = contact.workspace()
        ws.set(0, x[0] + 0.004)
        ws.set(1, x[1] - 0.004)
        x2, _, _ = contact.find_contact_points(normals, workspace=ws)
        np.testing.assert_allclose(x2, x, atol=1e-12)


def _generalized_contact_force(knee, y):
    tib = knee.kinematics.compute(y).tibia
    c = knee.contact.evaluate(tib, details=False)
    return wrench_generalized_force(tib, c.femur_points, c.forces_on_tibia, c.dforces_dq, dx_dq=c.dpoints_dq)


def _assert_derivative_matches_finite_differences(knee, q):
    _, dt = _generalized_contact_force(knee, q)
    fd = central_difference(lambda y: _generalized_contact_force(knee, y)[0], q, 1e-8)
    scale = max(np.abs(fd).max(), 1.0)
    np.testing.assert_allclose(dt, fd, atol=2e-6 * scale)


@given(pose)
def test_force_derivative_matches_finite_differences(knee, v):
    _assert_derivative_matches_finite_differences(knee, _q(v))


@given(pose, st.floats(0.05, 0.9))
def test_blankevoort_force_derivative_matches_finite_differences(knee_blankevoort, v, ratio):
    """The nonlinear law at depths up to 0.9 h (the deeper compartment seated at ``ratio``)."""
    k = knee_blankevoort
    q = _seat(k, _q(v), ratio * k.contact.layer_thickness.max())
    assert k.contact.evaluate(k.kinematics.compute(q).tibia).depth_ratio.max() < 0.95
    _assert_derivative_matches_finite_differences(k, q)


@pytest.mark.parametrize("law, ratio", [("linear", 0.3), ("linear", 1.2), ("blankevoort1991", 0.3),
                                         ("blankevoort1991", 0.85)])
def test_constant_curvature_contact_force_is_minus_energy_gradient(params, rng, law, ratio):
    """For spherical condyles sqrt(R1 R2) = R is constant, so J^T f = -dU/dq exactly (the deeper
    compartment seated at ``ratio`` h, poses where the other one is unloaded drawn again)."""
    sph = {c: dataclasses.replace(params.condyles[c], bone_semi_axes_m=(0.019, 0.019, 0.019))
           for c in params.condyles}
    k = PassiveKnee(_with_law(dataclasses.replace(params, condyles=sph), law))
    tested = 0
    while tested < 5:
        q = _seat(k, _q(rng.uniform(-1, 1, 6)), ratio * k.contact.layer_thickness.max())
        tib = k.kinematics.compute(q).tibia
        c = k.contact.evaluate(tib)
        if not np.all(c.depth > 0):
            continue
        tested += 1

        def energy(y):
            return k.contact.evaluate(k.kinematics.compute(y, False).tibia, False, False).energy

        tau, _ = wrench_generalized_force(tib, c.femur_points, c.forces_on_tibia)
        np.testing.assert_allclose(tau[:6], -central_difference(energy, q, 1e-8)[:6], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(c.radii, 0.022, rtol=1e-12)


@pytest.mark.parametrize("law", LAWS)
def test_kernel_force_energy_pressure_match_the_law_functions(params, law):
    """Contact state of the compiled kernel against the module-level law functions at its own depth and radii."""
    force, _, energy, peak, _, _ = LAWS[law]
    k = PassiveKnee(_with_law(params, law))
    assert k.contact.layer_laws == (law, law)
    for ratio in (0.1, 0.4, 0.8):
        q = _seat(k, _q(np.zeros(6)), ratio * k.contact.layer_thickness.max())
        c = k.contact.evaluate(k.kinematics.compute(q).tibia)
        Ks, hs = k.contact.aggregate_modulus, k.contact.layer_thickness
        r1, r2 = c.radii[:, 0], c.radii[:, 1]
        np.testing.assert_allclose(c.force, force(c.depth, Ks, hs, r1, r2), rtol=1e-10)
        np.testing.assert_allclose(c.energy, energy(c.depth, Ks, hs, r1, r2).sum(), rtol=1e-10)
        np.testing.assert_allclose(c.peak_pressure, peak(c.depth, Ks, hs), rtol=1e-13)
        np.testing.assert_allclose(c.area, paraboloid_contact_area(c.depth, r1, r2), rtol=1e-12)


def test_mixed_laws_per_compartment(params, knee_linear, knee_blankevoort):
    """Each compartment follows its own law: a medial-only Blankevoort knee gives the Blankevoort
    medial force and the linear lateral force at the same pose."""
    contact = dict(_with_law(params, "linear").contact)
    contact["medial"] = dataclasses.replace(contact["medial"], layer_law="blankevoort1991")
    mixed = PassiveKnee(dataclasses.replace(params, contact=contact))
    assert mixed.contact.layer_laws == ("blankevoort1991", "linear")
    q = _seat(knee_linear, _q(np.zeros(6)), 0.5 * params.contact["medial"].layer_thickness)
    states = [k.contact.evaluate(k.kinematics.compute(q).tibia) for k in (mixed, knee_linear, knee_blankevoort)]
    assert np.all(states[1].force > 0)
    np.testing.assert_allclose(states[0].force, [states[2].force[0], states[1].force[1]], rtol=1e-12)
    assert states[2].force[0] > states[1].force[0]


def test_crushed_layer_raises_contact_error_naming_the_compartment(knee_linear, knee_blankevoort):
    """delta >= h: the Blankevoort law is undefined, evaluate raises ContactError with the compartment
    and the depth ratio (the geometry, hence the depth, does not depend on the law)."""
    knee = knee_linear
    h = knee.contact.layer_thickness
    q = _seat(knee, _q(np.zeros(6)), 1.05 * h.max())
    lin = knee.contact.evaluate(knee.kinematics.compute(q).tibia)  # the linear law is defined there
    assert lin.depth_ratio.max() > 1 and np.all(np.isfinite(lin.force))
    i = int(np.flatnonzero(lin.depth_ratio >= 1)[0])
    with pytest.raises(ContactError, match=rf"{knee.contact.names[i]} .*crushed.*delta/h = {lin.depth_ratio[i]:.4f}"):
        knee_blankevoort.contact.evaluate(knee_blankevoort.kinematics.compute(q).tibia)


def test_newton_never_accepts_a_crushed_layer(params):
    """A compression beyond what the layers can carry (F -> 2 pi K h sqrt(R1 R2) as delta -> h):
    no equilibrium; the line search rejects the trial points past delta = h (counted here) and the
    solve ends unconverged at an uncrushed state without raising. (Layers 5x softer than the default
    knee's, so that the load stays below the 20 kN that TibialLoad refuses as beyond any knee.)"""
    soft = _with_law(params, "blankevoort1991")
    soft = dataclasses.replace(soft, contact={c: dataclasses.replace(v, youngs_modulus=v.youngs_modulus / 5)
                                              for c, v in soft.contact.items()})
    k = PassiveKnee(soft)
    c = solve_equilibrium(k, 0.5, TibialLoad(compression_N=20.0)).state.contact
    capacity = 2 * np.pi * k.contact.aggregate_modulus * k.contact.layer_thickness * np.sqrt(c.radii.prod(axis=1))
    evaluate, rejected = k.contact.evaluate, []

    def counting(*args, **kwargs):
        try:
            return evaluate(*args, **kwargs)
        except ContactError as exc:
            rejected.append(str(exc))
            raise

    k.contact.evaluate = counting
    try:
        # the knee slides and rotates as it is crushed (about 80 iterations to reach delta = h)
        res = solve_equilibrium(k, 0.5, TibialLoad(compression_N=1.5 * capacity.sum()),
                                options=SolverOptions(max_iterations=300))
    finally:
        del k.contact.evaluate
    assert not res.converged and res.state is not None
    assert rejected and all("crushed" in m for m in rejected)
    assert np.all(res.state.contact.depth_ratio < 1)


def test_lift_off(knee):
    q = np.zeros(NQ)
    q[1] = -0.01  # tibia pulled 10 mm distally: both compartments separate
    c = knee.contact.evaluate(knee.kinematics.compute(q).tibia)
    assert np.all(c.depth < 0)
    assert np.all(c.force == 0) and np.all(c.dforces_dq == 0)
