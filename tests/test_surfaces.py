import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from knee3d.surfaces import Plane, Quadric, QuadricStack, gaussian_curvature
from conftest import central_difference

unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: np.linalg.norm(v) > 0.1)


def test_sphere_curvatures():
    R = 0.021
    s = Quadric.sphere([0.01, -0.002, 0.03], R)
    x = np.array([0.01, -0.002, 0.03]) + R * np.array([0.6, -0.8, 0.0])
    assert abs(s.value(x)) < 1e-14
    k, d1, d2 = s.principal_curvatures(x)
    np.testing.assert_allclose(k, [1 / R, 1 / R], rtol=1e-12)
    np.testing.assert_allclose(s.gaussian_curvature(x), 1 / R**2, rtol=1e-12)


def test_ellipsoid_pole_radii_closed_form():
    a, b, c = 0.029, 0.021, 0.022
    s = Quadric.ellipsoid([0, 0, 0], [a, b, c])
    pole = np.array([0.0, -b, 0.0])
    k, d1, d2 = s.principal_curvatures(pole)
    # at the pole of an ellipsoid the normal sections are ellipses: R_x = a^2/b, R_z = c^2/b
    np.testing.assert_allclose(sorted(1 / k), sorted([a**2 / b, c**2 / b]), rtol=1e-12)
    g = s.gradient(pole)
    np.testing.assert_allclose(g / np.linalg.norm(g), [0, -1, 0], atol=1e-15)


@given(unit)
def test_ellipsoid_gaussian_curvature_is_product_and_closed_form(direction):
    a = np.array([0.029, 0.021, 0.022])
    s = Quadric.ellipsoid([0.008, 0.0003, -0.023], a)
    n = np.asarray(direction) / np.linalg.norm(direction)
    x = np.array([0.008, 0.0003, -0.023]) + n * (1 / np.sqrt(np.sum(n**2 / a**2)))
    k, _, _ = s.principal_curvatures(x)
    KG = s.gaussian_curvature(x)
    np.testing.assert_allclose(KG, k[0] * k[1], rtol=1e-10)
    # classical closed form for an ellipsoid: K = 1 / (a b c)^2 / (sum x_i^2 / a_i^4)^2
    u = x - np.array([0.008, 0.0003, -0.023])
    np.testing.assert_allclose(KG, 1 / (np.prod(a) ** 2 * np.sum(u**2 / a**4) ** 2), rtol=1e-10)


@given(unit)
def test_gradients_match_finite_differences(direction):
    s = Quadric(np.array([[900.0, 50, 10], [50, 2000, -30], [10, -30, 1800]]), np.array([1.0, -2, 3]), -0.5)
    x = 0.01 * np.asarray(direction)
    np.testing.assert_allclose(s.gradient(x), central_difference(s.value, x, 1e-7), rtol=1e-6, atol=1e-8)
    stack = QuadricStack([s, Quadric.sphere([0, 0, 0], 0.02)])
    X = np.array([x, x])
    g = stack.gaussian_curvature_gradient(X)[0]
    fd = central_difference(lambda y: stack.gaussian_curvature(np.array([y, y]))[0], x, 1e-7)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    np.testing.assert_allclose(stack.value(X)[0], s.value(x))


def test_plane_slopes_and_flat_curvature():
    slope_p, slope_f = np.radians(7.0), np.radians(2.0)
    pl = Plane.sloped([0, -0.02, 0.02], slope_p, slope_f, +1.0)
    n = pl.normal
    # descends posteriorly: moving to -x lowers y on the plane
    assert np.isclose(np.degrees(np.arctan2(-n[0], n[1])), 7.0)
    # lateral plateau descends laterally (toward +z)
    assert np.isclose(np.degrees(np.arctan2(-n[2], n[1])), -2.0)
    k, _, _ = pl.principal_curvatures(np.zeros(3))
    np.testing.assert_allclose(k, 0.0, atol=1e-15)
    assert gaussian_curvature(n, np.zeros((3, 3))) == 0.0
