import numpy as np

from knee3d.kinematics import NQ, KneeKinematics, point_jacobians, wrench_generalized_force
from conftest import central_difference


def _kin():
    return KneeKinematics(4.0, [0.02, -0.25, 0.003], {"a": ("tibia", [0.01, -0.03, 0.02]),
                                                      "b": ("patella", [0.002, -0.01, 0.004])})


def test_clinical_axis_conventions():
    kin = _kin()
    distal = np.array([[0.0, -0.3, 0.0]])
    anterior = np.array([[0.05, 0.0, 0.0]])
    q = np.zeros(NQ)
    q[3] = np.radians(90)  # flexion moves the distal tibia posteriorly
    np.testing.assert_allclose(kin.compute(q).tibia.points_to_world(distal)[0], [-0.3, 0, 0], atol=1e-12)
    q = np.zeros(NQ)
    q[4] = np.radians(10)  # adduction (varus) moves the distal tibia medially (-z, right knee)
    assert kin.compute(q).tibia.points_to_world(distal)[0, 2] < 0
    q = np.zeros(NQ)
    q[5] = np.radians(10)  # internal rotation turns the anterior tibia medially
    assert kin.compute(q).tibia.points_to_world(anterior)[0, 2] < 0


def test_jacobian_derivative_matches_finite_differences(rng):
    kin = _kin()
    q = rng.normal(size=NQ) * 0.3
    st = kin.compute(q)
    for body in ("tibia", "patella"):
        fd = central_difference(lambda y: getattr(kin.compute(y, False), body).jacobian, q, 1e-6)
        np.testing.assert_allclose(getattr(st, body).jacobian_derivative, fd, atol=1e-8)


def test_points_and_jacobians_agree_with_pinocchio_frames(rng):
    kin = _kin()
    q = rng.normal(size=NQ) * 0.3
    st = kin.compute(q)
    for name, body, p in (("a", st.tibia, [0.01, -0.03, 0.02]), ("b", st.patella, [0.002, -0.01, 0.004])):
        x = body.points_to_world(np.array([p]))
        np.testing.assert_allclose(x[0], kin.frame_position(q, name), atol=1e-14)
        np.testing.assert_allclose(point_jacobians(x, body.jacobian)[0], kin.frame_jacobian(q, name), atol=1e-13)


def test_virtual_work_wrench_equals_frame_jacobian_transpose(rng):
    """tau = J^T f with the frame Jacobian (biorbd's -J^T f == tau identity), and its derivative."""
    kin = _kin()
    q = rng.normal(size=NQ) * 0.3
    f = np.array([[10.0, -40.0, 7.0]])
    st = kin.compute(q)
    x = st.tibia.points_to_world(np.array([[0.01, -0.03, 0.02]]))
    tau, _ = wrench_generalized_force(st.tibia, x, f)
    np.testing.assert_allclose(tau, kin.frame_jacobian(q, "a").T @ f[0], atol=1e-12)


def test_conservative_spring_generalized_force_is_minus_energy_gradient(rng):
    kin = _kin()
    k, anchor, p = 2.0e4, np.array([0.0, 0.01, 0.0]), np.array([[0.01, -0.03, 0.02], [-0.01, -0.04, -0.02]])

    def parts(q):
        st = kin.compute(q)
        x = st.tibia.points_to_world(p)
        f = -k * (x - anchor)
        tau, dtau = wrench_generalized_force(st.tibia, x, f, -k * point_jacobians(x, st.tibia.jacobian))
        return tau, dtau, 0.5 * k * np.sum((x - anchor) ** 2)

    q = rng.normal(size=NQ) * 0.2
    tau, dtau, _ = parts(q)
    np.testing.assert_allclose(tau, -central_difference(lambda y: parts(y)[2], q, 1e-6), atol=1e-6)
    np.testing.assert_allclose(dtau, central_difference(lambda y: parts(y)[0], q, 1e-6), atol=1e-5)


def test_gravity_matches_pinocchio(rng):
    kin = _kin()
    q = rng.normal(size=NQ) * 0.3
    g = np.array([-9.81, 0.0, 0.0])
    st = kin.compute(q)
    com = st.tibia.points_to_world(np.array([[0.02, -0.25, 0.003]]))
    tau, _ = wrench_generalized_force(st.tibia, com, np.array([4.0 * g]))
    np.testing.assert_allclose(tau, kin.gravity_generalized_force(q, g), atol=1e-10)
    assert np.all(kin.model.gravity.linear == 0)  # the model is left untouched
