import dataclasses

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from knee3d.contact import TibiofemoralContact, paraboloid_contact_energy, paraboloid_contact_force
from knee3d.kinematics import NQ, wrench_generalized_force
from conftest import central_difference

pose = st.lists(st.floats(-1, 1), min_size=6, max_size=6)


def _q(v, flexion=0.6):
    q = np.zeros(NQ)
    q[:6] = np.array(v) * np.array([0.002, 0.001, 0.002, 0.6, 0.05, 0.15]) + [0, 0.0008, 0, flexion, 0, 0]
    return q


def test_closed_form_force_matches_integrated_pressure():
    K, h, R1, R2, delta = 18.97e6, 0.006, 0.020, 0.030, 0.001
    a, b = np.sqrt(2 * R1 * delta), np.sqrt(2 * R2 * delta)
    n = 1201
    x = np.linspace(-a, a, n)
    y = np.linspace(-b, b, n)
    X, Y = np.meshgrid(x, y, indexing="ij")
    d = np.clip(delta - X**2 / (2 * R1) - Y**2 / (2 * R2), 0, None)
    w = np.full(n, 1.0)
    w[0] = w[-1] = 0.5  # trapezoid weights
    integral = (K / h) * np.einsum("i,j,ij->", w, w, d) * (x[1] - x[0]) * (y[1] - y[0])
    np.testing.assert_allclose(paraboloid_contact_force(delta, K, h, R1, R2), integral, rtol=2e-4)
    energy = (K / (2 * h)) * np.einsum("i,j,ij->", w, w, d**2) * (x[1] - x[0]) * (y[1] - y[0])
    np.testing.assert_allclose(paraboloid_contact_energy(delta, K, h, R1, R2), energy, rtol=2e-4)
    # dU/d(delta) = F
    dU = (paraboloid_contact_energy(delta + 1e-9, K, h, R1, R2) - paraboloid_contact_energy(delta - 1e-9, K, h, R1, R2)) / 2e-9
    np.testing.assert_allclose(dU, paraboloid_contact_force(delta, K, h, R1, R2), rtol=1e-6)
    assert paraboloid_contact_force(-1e-4, K, h, R1, R2) == 0.0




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
        contact._warm = [None, None]
        x, mu, _ = contact.find_contact_points(normals)
        for i, comp in enumerate(contact.names):
            c = np.array(knee.params.condyles[comp].center_m)
            a = np.array(knee.params.condyles[comp].semi_axes_m)
            # the point of an ellipsoid with outward normal -n: c - A^-1 n / sqrt(n^T A^-1 n)
            Ainv = np.diag(a**2)
            expect = c - Ainv @ n / np.sqrt(n @ Ainv @ n)
            np.testing.assert_allclose(x[i], expect, atol=1e-12)
        # a warm start from elsewhere on the surface converges to the same point
        contact._warm = [x[0] + 0.004, x[1] - 0.004]
        x2, _, _ = contact.find_contact_points(normals)
        np.testing.assert_allclose(x2, x, atol=1e-12)


@given(pose)
def test_force_derivative_matches_finite_differences(knee, v):
    q = _q(v)

    def tau(y):
        tib = knee.kinematics.compute(y).tibia
        c = knee.contact.evaluate(tib, details=False)
        return wrench_generalized_force(tib, c.femur_points, c.forces_on_tibia, c.dforces_dq, dx_dq=c.dpoints_dq)

    _, dt = tau(q)
    fd = central_difference(lambda y: tau(y)[0], q, 1e-8)
    scale = max(np.abs(fd).max(), 1.0)
    np.testing.assert_allclose(dt, fd, atol=2e-6 * scale)


def test_constant_curvature_contact_force_is_minus_energy_gradient(params, rng):
    """For spherical condyles sqrt(R1 R2) = R is constant, so J^T f = -dU/dq exactly."""
    sph = {c: dataclasses.replace(params.condyles[c], bone_semi_axes_m=(0.019, 0.019, 0.019))
           for c in params.condyles}
    p = dataclasses.replace(params, condyles=sph)
    from knee3d.equilibrium import PassiveKnee
    k = PassiveKnee(p)
    for _ in range(5):
        q = _q(rng.uniform(-1, 1, 6))
        c0 = k.contact.evaluate(k.kinematics.compute(q, False).tibia, False, False)
        q[:3] += (5e-4 - c0.depth.min()) * k.kinematics.compute(q, False).tibia.rotation[:, 1]  # both loaded

        def energy(y):
            return k.contact.evaluate(k.kinematics.compute(y, False).tibia, False, False).energy

        tib = k.kinematics.compute(q).tibia
        c = k.contact.evaluate(tib)
        assert np.all(c.depth > 0)
        tau, _ = wrench_generalized_force(tib, c.femur_points, c.forces_on_tibia)
        np.testing.assert_allclose(tau[:6], -central_difference(energy, q, 1e-8)[:6], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(c.radii, 0.022, rtol=1e-12)


def test_lift_off(knee):
    q = np.zeros(NQ)
    q[1] = -0.01  # tibia pulled 10 mm distally: both compartments separate
    c = knee.contact.evaluate(knee.kinematics.compute(q).tibia)
    assert np.all(c.depth < 0)
    assert np.all(c.force == 0) and np.all(c.dforces_dq == 0)
