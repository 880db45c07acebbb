"""Millard2012 muscle curves (knee3d.muscle_curves) against OpenSim 4.6 samples and themselves.

The OpenSim samples (tests/data/millard_curves_opensim.csv) are made by
docs/scripts/sample_opensim_millard_curves.py; opensim is not imported here.
"""

import csv
import math
from pathlib import Path

import numba
import numpy as np
import pytest

from knee3d.errors import ParameterError
from knee3d.muscle_curves import (BezierCurve,
                                  active_force_length_curve, bezier_value, fiber_force_length_curve,
                                  tendon_force_length_curve)

DATA = Path(__file__).parent / "data" / "millard_curves_opensim.csv"

CURVES = {
    "active_default": active_force_length_curve(),
    "active_lenhart": active_force_length_curve(minimum_value=0.0),
    "passive_default": fiber_force_length_curve(),
    "passive_lenhart": fiber_force_length_curve(strain_at_one_norm_force=2.0),
    "tendon_default": tendon_force_length_curve(),
}


@pytest.fixture(scope="module")
def opensim_samples():
    rows = {}
    with DATA.open() as fh:
        for row in csv.DictReader(line for line in fh if not line.startswith("#")):
            rows.setdefault(row["curve"], []).append([float(row[k]) for k in ("x", "value", "d1", "d2")])
    return {name: np.array(v) for name, v in rows.items()}


# OpenSim stops its Newton solve of x(u) = x at |x(u) - x| <= 100 eps = 2.2e-14, so its value,
# slope and curvature carry errors up to 2.2e-14 |y'|, |y''|, |y'''| (|y'| <= 28 on these curves,
# |y''| <= 5.8e3); the tolerances below are that bound with a small margin, nothing looser.
VALUE_TOL = 1e-12
SLOPE_TOL = 1e-10
CURVATURE_RTOL = 1e-9


@pytest.mark.parametrize("name", sorted(CURVES))
def test_matches_opensim(name, opensim_samples):
    ref = opensim_samples[name]
    curve = CURVES[name]
    x = ref[:, 0]
    # the fixture covers the extrapolated lines on both sides and the whole Bezier domain
    assert x.min() < curve.x_start and x.max() > curve.x_end
    assert np.sum((x >= curve.x_start) & (x <= curve.x_end)) >= 150
    assert curve.x_start in x and curve.x_end in x
    y, d1, d2 = curve.value_d2(x)
    np.testing.assert_allclose(y, ref[:, 1], rtol=0, atol=VALUE_TOL)
    np.testing.assert_allclose(d1, ref[:, 2], rtol=0, atol=SLOPE_TOL)
    assert np.all(np.abs(d2 - ref[:, 3]) <= CURVATURE_RTOL * (1 + np.abs(ref[:, 3])))


def test_packaged_base_file_gives_the_source_model_curves(opensim_samples):
    """The curves built from knee3d's Lenhart 2015 muscle file ([hill] and the per-muscle passive
    strains) are those OpenSim builds from lenhart2015.osim's own muscle elements (vasmed_r:
    passive strain 2; semiten_r: default 0.7; both active minimum_value 0; default tendon)."""
    from knee3d.muscle_parameters import base_muscle_file, load_muscle_set
    ms = load_muscle_set(base_muscle_file())
    h = ms.hill
    act = active_force_length_curve(h.active_min_norm_fiber_length, h.active_transition_norm_fiber_length,
                                    h.active_max_norm_fiber_length, h.active_shallow_ascending_slope,
                                    h.active_minimum_value)
    ref = opensim_samples["active_lenhart"]
    np.testing.assert_allclose(act(ref[:, 0]), ref[:, 1], rtol=0, atol=VALUE_TOL)
    for muscle, passive in (("VMED", "passive_lenhart"), ("GASMED", "passive_lenhart"),
                            ("TEN", "passive_default"), ("BFSH", "passive_default")):
        m = ms.muscle(muscle)
        e1 = h.passive_strain_at_one_norm_force if m.passive_strain_at_one_norm_force is None \
            else m.passive_strain_at_one_norm_force
        ref = opensim_samples[passive]
        np.testing.assert_allclose(fiber_force_length_curve(0.0, e1)(ref[:, 0]), ref[:, 1], rtol=0, atol=VALUE_TOL)
    ten = tendon_force_length_curve()
    # knee3d's linear tendon passes through the file's tendon curve at one normalized force
    assert ten(1.0 + h.tendon_strain_at_one_norm_force) == pytest.approx(1.0, abs=1e-12)


def _grid(curve, n=1201):
    w = curve.x_end - curve.x_start
    return np.linspace(curve.x_start - 0.1 * w, curve.x_end + 0.1 * w, n), w


@pytest.mark.parametrize("name", sorted(CURVES))
def test_derivatives_match_finite_differences(name):
    """dy/dx and d2y/dx2 vs central differences of the kernel's own y and dy/dx: relative error
    <= 2e-6 at h = 1e-5 x domain width, shrinking ~h^2 (x50 at least for h / 10): the derivatives
    are exact, not approximations. Points within 3h of a joint are skipped (d3y/dx3 jumps there)."""
    curve = CURVES[name]
    x, w = _grid(curve)
    _, d1, d2 = curve.value_d2(x)
    errors = []
    for h in (1e-4 * w, 1e-5 * w):
        far = np.min(np.abs(x[:, None] - curve.joints[None, :]), axis=1) > 3 * h
        xs = x[far]
        fd1 = (curve(xs + h) - curve(xs - h)) / (2 * h)
        fd2 = (curve.value(xs + h)[1] - curve.value(xs - h)[1]) / (2 * h)
        errors.append((np.abs(fd1 - d1[far]).max() / np.abs(d1).max(),
                       np.abs(fd2 - d2[far]).max() / np.abs(d2).max()))
    (e1_coarse, e2_coarse), (e1, e2) = errors
    assert e1 <= 2e-6 and e2 <= 2e-6
    assert e1_coarse > 50 * e1 and e2_coarse > 50 * e2


@pytest.mark.parametrize("name", sorted(CURVES))
def test_continuous_value_and_slope_at_every_joint(name):
    """Value, slope and curvature (0: corners end on their tangent lines) agree on both sides of
    every section joint, and the Bezier ends on the extrapolation lines."""
    curve = CURVES[name]
    ends = curve.joints
    assert ends.size == curve.n_sections + 1
    for xj in ends:
        left = curve.value_d2(np.nextafter(xj, -np.inf))
        at = curve.value_d2(xj)
        right = curve.value_d2(np.nextafter(xj, np.inf))
        for side in (left, right):
            assert abs(side[0] - at[0]) <= 1e-14
            assert abs(side[1] - at[1]) <= 1e-11 * (1 + abs(at[1]))
            assert abs(side[2]) <= 1e-8 * np.abs(curve.value_d2(_grid(curve)[0])[2]).max()
    # the two sections meeting at a joint, evaluated at u = 1 and u = 0 of their own control points
    for k in range(curve.n_sections - 1):
        assert curve.x_points[k, 5] == curve.x_points[k + 1, 0]
        assert curve.y_points[k, 5] == curve.y_points[k + 1, 0]
        s_in = (curve.y_points[k, 5] - curve.y_points[k, 4]) / (curve.x_points[k, 5] - curve.x_points[k, 4])
        s_out = (curve.y_points[k + 1, 1] - curve.y_points[k + 1, 0]) / (curve.x_points[k + 1, 1]
                                                                         - curve.x_points[k + 1, 0])
        assert s_in == pytest.approx(s_out, rel=1e-12, abs=1e-14)
    y0, s0, _ = curve.value_d2(curve.x_start)
    y1, s1, _ = curve.value_d2(curve.x_end)
    assert y0 == curve.y_start and y1 == pytest.approx(curve.y_end, abs=1e-15)
    assert s0 == pytest.approx(curve.slope_start, abs=1e-12)
    assert s1 == pytest.approx(curve.slope_end, rel=1e-12, abs=1e-12)


def test_defining_points_of_the_curves():
    """The points the construction is defined by (Millard 2013): f_L(1) = 1 with zero slope and
    f_L = minimum_value from max length on; f_PE = 0 up to l = 1 + e0 and (1 + e1) -> 1 with
    slope 2/(e1 - e0); f_T(1 + 0.049) = 1 with slope 1.375/0.049."""
    for ymin in (0.0, 0.1):
        fl = active_force_length_curve(minimum_value=ymin)
        assert fl.value(1.0) == (1.0, 0.0)
        assert fl.value(2.0) == (ymin, 0.0) and fl.value(0.2) == (ymin, 0.0)
        y, _ = fl.value(np.linspace(0.3, 2.2, 400))
        assert y.max() == 1.0 and y.min() == ymin
    for e1 in (0.7, 2.0):
        fp = fiber_force_length_curve(strain_at_one_norm_force=e1)
        assert fp.value(0.8) == (0.0, 0.0)
        y, s = fp.value(1.0 + e1)
        assert y == pytest.approx(1.0, abs=1e-15) and s == pytest.approx(2.0 / e1, rel=1e-13)
        assert np.all(np.diff(fp(np.linspace(1.0, 1.0 + 2 * e1, 300))) >= 0)
    y, s = tendon_force_length_curve().value(1.049)
    assert y == pytest.approx(1.0, abs=1e-14) and s == pytest.approx(1.375 / 0.049, rel=1e-13)


def test_value_shapes_and_nan():
    curve = CURVES["active_lenhart"]
    y, d = curve.value(0.8)
    assert isinstance(y, float) and isinstance(d, float)
    x = np.linspace(0.5, 1.5, 12).reshape(3, 4)
    y, d, dd = curve.value_d2(x)
    assert y.shape == d.shape == dd.shape == (3, 4)
    assert y[1, 2] == curve(x[1, 2])
    assert all(math.isnan(v) for v in curve.value_d2(float("nan")))


@numba.njit(cache=True)
def _sum_from_njit(xp, yp, x0, x1, y0, y1, s0, s1, xs):
    total = 0.0
    for x in xs:
        y, _, _ = bezier_value(xp, yp, x0, x1, y0, y1, s0, s1, x)
        total += y
    return total


def test_kernel_callable_from_njit_code():
    curve = CURVES["passive_lenhart"]
    xs = np.linspace(0.9, 3.3, 50)
    assert _sum_from_njit(*curve.kernel_args(), xs) == pytest.approx(curve(xs).sum(), rel=1e-15)


@pytest.mark.parametrize("builder, kwargs, field", [
    (active_force_length_curve, {"transition_norm_fiber_length": 1.0}, "transition_norm_fiber_length"),
    (active_force_length_curve, {"transition_norm_fiber_length": 1.2}, "transition_norm_fiber_length"),
    (active_force_length_curve, {"transition_norm_fiber_length": 0.4}, "transition_norm_fiber_length"),
    (active_force_length_curve, {"min_norm_active_fiber_length": -0.1}, "min_norm_active_fiber_length"),
    (active_force_length_curve, {"max_norm_active_fiber_length": float("nan")}, "max_norm_active_fiber_length"),
    (active_force_length_curve, {"max_norm_active_fiber_length": 0.95}, "max_norm_active_fiber_length"),
    (active_force_length_curve, {"minimum_value": -0.1}, "minimum_value"),
    (active_force_length_curve, {"minimum_value": 1.0}, "minimum_value"),
    (active_force_length_curve, {"shallow_ascending_slope": 4.0}, "shallow_ascending_slope"),
    (active_force_length_curve, {"shallow_ascending_slope": "steep"}, "shallow_ascending_slope"),
    (fiber_force_length_curve, {"strain_at_one_norm_force": -0.1}, "strain_at_one_norm_force"),
    (fiber_force_length_curve, {"strain_at_one_norm_force": float("nan")}, "strain_at_one_norm_force"),
    (fiber_force_length_curve, {"strain_at_zero_force": 0.8}, "strain_at_one_norm_force"),
    (fiber_force_length_curve, {"strain_at_zero_force": -1.5}, "strain_at_zero_force"),
    (fiber_force_length_curve, {"stiffness_at_one_norm_force": 1.0}, "stiffness_at_one_norm_force"),
    (fiber_force_length_curve, {"stiffness_at_low_force": 0.0}, "stiffness_at_low_force"),
    (fiber_force_length_curve, {"stiffness_at_low_force": float("inf")}, "stiffness_at_low_force"),
    (fiber_force_length_curve, {"curviness": 1.5}, "curviness"),
    (tendon_force_length_curve, {"strain_at_one_norm_force": 0.0}, "strain_at_one_norm_force"),
    (tendon_force_length_curve, {"stiffness_at_one_norm_force": 10.0}, "stiffness_at_one_norm_force"),
    (tendon_force_length_curve, {"norm_force_at_toe_end": 1.0}, "norm_force_at_toe_end"),
    (tendon_force_length_curve, {"curviness": float("nan")}, "curviness"),
])
def test_bad_builder_input_names_the_argument(builder, kwargs, field):
    with pytest.raises(ParameterError, match=field):
        builder(**kwargs)


def test_bad_control_points_rejected():
    good = CURVES["passive_default"]
    xp = np.array(good.x_points)
    with pytest.raises(ParameterError, match="shape"):
        BezierCurve(xp[:, :5], good.y_points[:, :5], good.x_start, good.x_end, 0.0, 1.0, 0.0, 1.0)
    xp[0, 3] = xp[0, 1] - 0.01  # x(u) no longer monotone
    with pytest.raises(ParameterError, match="non-decreasing"):
        BezierCurve(xp, good.y_points, good.x_start, good.x_end, 0.0, 1.0, 0.0, 1.0)
    with pytest.raises(ParameterError, match="x_start"):
        BezierCurve(good.x_points, good.y_points, good.x_start - 0.1, good.x_end, 0.0, 1.0, 0.0, 1.0)
    with pytest.raises(ParameterError, match="slope_end"):
        BezierCurve(good.x_points, good.y_points, good.x_start, good.x_end, 0.0, 1.0, 0.0, float("nan"))
    assert not good.x_points.flags.writeable
