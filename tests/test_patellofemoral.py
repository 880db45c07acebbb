"""Patellofemoral geometry and rigid contact (knee3d.patellofemoral)."""

import math
import re

import numpy as np
import pytest

from knee3d.errors import ContactError, ParameterError
from knee3d.kinematics import NQ, KneeKinematics, point_jacobians, wrench_generalized_force
from knee3d.patellofemoral import (FACETS, PatellofemoralContact, default_patellofemoral_path,
                                   flat_patellofemoral_path, load_patellofemoral, seat_patella)

TILT = 0.1  # rad, rotation about the patellar long axis (q[11]; positive = medial tilt) of the track below (docs)
K_MIN = 5.0  # 1/m, least principal curvature the fit imposes (docs/scripts/fit_patellofemoral.py K_MIN_PER_M)
CONVEX_GRID = (73, 25)  # (theta, z) nodes of that constraint over each portion's fitted domain (CONVEX_GRID there)


@pytest.fixture(scope="module")
def geometry():
    """Kim's flat facets (patellofemoral-flat.toml)."""
    return load_patellofemoral(flat_patellofemoral_path())


@pytest.fixture(scope="module")
def curved():
    """The default: second-order facets."""
    return load_patellofemoral()


@pytest.fixture(scope="module")
def kinematics():
    return KneeKinematics(3.5, [0.0, -0.2, 0.0])


@pytest.fixture(scope="module")
def track(geometry, kinematics):
    """Seated patella (both gaps zero, patellar ligament at its zero-pose length) every 10 deg."""
    contact = PatellofemoralContact(geometry)
    out = []
    for phi in np.radians(np.arange(0, 121, 10)):
        q = np.zeros(NQ)
        q[3], q[11] = phi, TILT
        out.append(seat_patella(contact, kinematics, q))
    return out


@pytest.fixture(scope="module")
def curved_track(curved, kinematics):
    """The track above with the curved facets."""
    contact = PatellofemoralContact(curved)
    out = []
    for phi in np.radians(np.arange(0, 121, 10)):
        q = np.zeros(NQ)
        q[3], q[11] = phi, TILT
        out.append(seat_patella(contact, kinematics, q))
    return out


def _fd(fun, x, h):
    cols = []
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = h
        cols.append((np.asarray(fun(x + e)) - np.asarray(fun(x - e))) / (2 * h))
    return np.stack(cols, -1)


# ---------------------------------------------------------------------------------- surfaces
@pytest.mark.parametrize("side", FACETS)
def test_surface_value_gradient_hessian_match_finite_differences(geometry, side, rng):
    s = geometry.groove(side)
    th = rng.uniform(*s.theta_range_rad, 6)
    z = rng.uniform(*s.z_range_m, 6)
    on = s.point(th, z)
    np.testing.assert_allclose(s.value(on), 0.0, atol=1e-15)
    for x in on + rng.normal(0, 0.002, on.shape):  # on and off the surface
        g = _fd(lambda y: s.value(y), x, 2e-7)  # truncation h^2 |f_xxx| / 6 ~ 1e-10 (P_zzz up to ~4e3 1/m^2)
        np.testing.assert_allclose(s.gradient(x), g, rtol=1e-7, atol=1e-9)
        H = _fd(lambda y: s.gradient(y), x, 1e-6)
        np.testing.assert_allclose(s.hessian(x), H, rtol=1e-6, atol=1e-6 * np.abs(H).max())
        np.testing.assert_allclose(s.hessian(x), s.hessian(x).T, atol=1e-12)


@pytest.mark.parametrize("side", FACETS)
def test_parametric_derivatives_and_outward_normal(geometry, side, rng):
    s = geometry.groove(side)
    u = np.array([rng.uniform(*s.theta_range_rad), rng.uniform(*s.z_range_m)])
    x, xu, xuu = s.point_derivatives(*u)
    np.testing.assert_allclose(xu, _fd(lambda v: s.point(*v), u, 1e-7), rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(xuu, _fd(lambda v: s.point_derivatives(*v)[1], u, 1e-6), rtol=1e-5, atol=1e-8)
    # the implicit gradient is normal to the parametric tangents and points away from the axis
    g = s.gradient(x)
    np.testing.assert_allclose(g @ xu, 0.0, atol=1e-12)
    radial = np.array([x[0] - s.axis_point_m[0], x[1] - s.axis_point_m[1], 0.0])
    assert g @ radial > 0


def test_principal_curvatures_of_a_cylinder_profile(geometry):
    """A constant profile rho = R is a circular cylinder: curvatures 0 and 1/R (convex > 0)."""
    import dataclasses
    s = geometry.groove("medial")
    R = 0.025
    cyl = dataclasses.replace(s, coefficients_m=(R,) + (0.0,) * 14)
    k, d1, d2 = cyl.principal_curvatures(cyl.point(0.3, 0.0))
    np.testing.assert_allclose(k, [0.0, 1.0 / R], atol=1e-9)
    assert abs(d1[2]) == pytest.approx(1.0)  # flat along the axis


def _domain_grid(s, n):
    """n[0] angles over the fitted theta range, at each n[1] heights across the support's z extent (the
    fit's constraint grid for n = CONVEX_GRID)."""
    tg = np.linspace(*s.theta_range_rad, n[0])
    lo = np.interp(tg, s.support_theta_rad, s.support_z_min_m)
    hi = np.interp(tg, s.support_theta_rad, s.support_z_max_m)
    f = np.linspace(0.0, 1.0, n[1])
    return np.repeat(tg, n[1]), (lo[:, None] + f[None, :] * (hi - lo)[:, None]).ravel()


@pytest.mark.parametrize("side", FACETS)
def test_shipped_grooves_are_strictly_convex_over_their_fitted_domain(geometry, side):
    """A flat facet touches only the convex hull, so each portion is fitted convex: k1 >= K_MIN at the fit's
    grid nodes and halfway between them (the grid refined 2x contains the fit's nodes), by the surface's own
    curvature (shape operator of the implicit form), independent of the fit's formula."""
    s = geometry.groove(side)
    fine = tuple(2 * (m - 1) + 1 for m in CONVEX_GRID)
    T, Z = _domain_grid(s, fine)
    assert np.all(s.contains(T, Z, margin_m=1e-12))  # the grid spans the fitted domain (to rounding)
    k = np.array([s.principal_curvatures(x)[0] for x in s.point(T, Z)])
    assert k[:, 0].min() >= K_MIN, (k[:, 0].min(), np.degrees(T[k[:, 0].argmin()]), Z[k[:, 0].argmin()])


# ---------------------------------------------------------------------------------- geometry
def test_facets_meet_at_130_degrees_and_face_the_femur(geometry):
    assert math.degrees(geometry.interfacet_angle_rad) == pytest.approx(130.0, abs=1e-9)
    for f in geometry.facets:
        n = np.array(f.normal)
        assert np.linalg.norm(n) == pytest.approx(1.0)
        assert n[0] < -0.8  # the femur lies posterior (-x_P) of the patella's articular face
    nm, nl = (np.array(f.normal) for f in geometry.facets)
    assert nm[2] < 0 < nl[2]  # medial facet faces medially, lateral facet laterally


def test_patellar_ligament_and_stabilizer_lengths_are_consistent(geometry):
    offset = np.array([0.053, 0.005, 0.004])  # lenhart2015.osim pf_r default, patella origin in F at q = 0
    lig = geometry.patellar_ligament
    L0 = np.linalg.norm(np.array(lig.patella_point_m) + offset - np.array(lig.tibia_point_m))
    assert lig.length_zero_pose_m == pytest.approx(L0, rel=1e-12)
    assert abs(lig.slack_length_mean_m - L0) < 0.001  # the strands are near slack at q = 0
    for s in geometry.stabilizers:
        L = np.linalg.norm(np.array(s.patella_point_m) + offset - np.array(s.femur_point_m))
        assert s.reference_length_m == pytest.approx(L, rel=1e-12)
        assert s.slack_length_m * (1 + s.reference_strain) == pytest.approx(L)
        side = -1 if s.name == "mPFL" else 1
        assert side * s.femur_point_m[2] > 0.03  # on the epicondyle of its side


# ---------------------------------------------------------------------------------- contact
def test_contact_conditions_hold_at_the_returned_points(geometry, kinematics, track, rng):
    contact = PatellofemoralContact(geometry)
    for q, _ in track[1::3]:
        q = q + np.concatenate([np.zeros(6), rng.normal(0, [0.001, 0.001, 0.001, 0.01, 0.01, 0.01])])
        cs = contact.evaluate(kinematics.compute(q), derivatives=False)
        for i, s in enumerate(geometry.grooves):
            x, n = cs.groove_points[i], cs.normals[i]
            assert s.value(x) == pytest.approx(0.0, abs=1e-14)
            gn = s.gradient(x) / np.linalg.norm(s.gradient(x))
            np.testing.assert_allclose(gn, -n, atol=1e-11)  # outward groove normal = -n: t_a . n_b = 0
            _, xu, _ = s.point_derivatives(*cs.surface_coordinates[i])
            np.testing.assert_allclose(n @ xu / np.linalg.norm(xu, axis=0), 0.0, atol=1e-11)
            d = cs.groove_points[i] - cs.facet_points[i]  # R_ab along the normal: t_a . R_ab = 0
            np.testing.assert_allclose(d @ xu, 0.0, atol=1e-14)
            assert d @ n == pytest.approx(cs.gap[i], abs=1e-15)
        # the facet point lies on the facet plane
        st = kinematics.compute(q)
        p = st.patella.points_to_world(contact.facet_points_body)
        np.testing.assert_allclose(np.einsum("ij,ij->i", cs.facet_points - p, cs.normals), 0.0, atol=1e-15)


def test_cold_start_and_warm_start_agree(geometry, kinematics, track):
    q, _ = track[6]
    st = kinematics.compute(q)
    warm = PatellofemoralContact(geometry)
    for qq, _ in track[:7]:
        warm.evaluate(kinematics.compute(qq), derivatives=False)
    a = warm.evaluate(st, derivatives=False)
    b = PatellofemoralContact(geometry).evaluate(st, derivatives=False)
    np.testing.assert_allclose(a.groove_points, b.groove_points, atol=1e-12)


def _assert_gap_derivatives(geometry, kinematics, q0):
    """dg/dq, d2g/dq2 (and its symmetry) and dx/dq against central differences of the gap, with the
    contact pair re-solved at each perturbed pose (a pose near q0, off the track)."""
    q = q0 + np.array([0, 0, 0, 0, 0, 0, 0.0005, -0.0003, 0.0004, 0.01, -0.02, 0.015])
    contact = PatellofemoralContact(geometry)
    cs = contact.evaluate(kinematics.compute(q))
    gap = lambda v: contact.evaluate(kinematics.compute(v), derivatives=False).gap
    dg = lambda v: contact.evaluate(kinematics.compute(v)).dgap_dq
    np.testing.assert_allclose(cs.dgap_dq, _fd(gap, q, 1e-6), rtol=1e-6, atol=1e-9)
    d2 = _fd(dg, q, 1e-6)
    scale = np.abs(d2).max()
    np.testing.assert_allclose(cs.d2gap_dq2, d2, atol=1e-6 * scale)
    np.testing.assert_allclose(cs.d2gap_dq2, cs.d2gap_dq2.transpose(0, 2, 1), atol=1e-10 * scale)
    assert np.all(cs.dgap_dq[:, :6] == 0)  # the gap does not depend on the tibia
    dx = lambda v: contact.evaluate(kinematics.compute(v), derivatives=False).groove_points
    np.testing.assert_allclose(cs.dgroove_points_dq, _fd(dx, q, 1e-6), atol=1e-6)


@pytest.mark.parametrize("index", [1, 5, 9, 12])
def test_gap_derivatives_match_finite_differences(geometry, kinematics, track, index):
    _assert_gap_derivatives(geometry, kinematics, track[index][0])


@pytest.mark.parametrize("facets", ["flat", "curved"])
def test_normal_force_generalized_force_is_lambda_dg_dq(facets, request, kinematics):
    """Virtual work: -lambda n at the contact point on the patella gives J^T f = lambda dg/dq, at the
    facet point or at the groove point (same line of action), for the flat and the curved facets."""
    geometry = request.getfixturevalue("geometry" if facets == "flat" else "curved")
    track = request.getfixturevalue("track" if facets == "flat" else "curved_track")
    contact = PatellofemoralContact(geometry)
    lam = np.array([830.0, 1270.0])
    for q, _ in track[::4]:
        st = kinematics.compute(q)
        cs = contact.evaluate(st)
        for pts in (cs.groove_points, cs.facet_points):
            f = -lam[:, None] * cs.normals
            tau, _ = wrench_generalized_force(st.patella, pts, f)
            np.testing.assert_allclose(tau, lam @ cs.dgap_dq, atol=1e-9 * np.abs(tau).max())
            # the same through the point Jacobians of the contact points (J^T f point by point)
            Jp = point_jacobians(pts, st.patella.jacobian)
            np.testing.assert_allclose(np.einsum("mik,mi->k", Jp, f), tau, atol=1e-9 * np.abs(tau).max())


def test_penetration_is_negative_gap(geometry, kinematics, track):
    q, cs0 = track[4]
    contact = PatellofemoralContact(geometry)
    # translate the patella 1 mm toward the femur (along the mean facet normal, patella -> femur)
    m = cs0.normals.mean(0)
    m /= np.linalg.norm(m)
    q1 = q.copy()
    q1[6:9] += 0.001 * m
    cs = contact.evaluate(kinematics.compute(q1), derivatives=False)
    np.testing.assert_allclose(cs.gap, -0.001 * (cs0.normals @ m), atol=2e-5)  # first order: dg = -n . dt
    assert np.all(cs.gap < 0)


# ---------------------------------------------------------------------------------- coverage
def test_fit_covers_the_track_from_0_to_120_degrees(geometry, kinematics, track):
    """Along a plausible track (patellar flexion 0.7 x knee flexion, 5.7 deg lateral tilt,
    inextensible patellar ligament) both facets find convex contacts inside the fitted domain."""
    lig = geometry.patellar_ligament
    theta_prev = np.full(2, -np.inf)
    for (q, cs), phi in zip(track, np.arange(0, 121, 10)):
        assert np.all(cs.within_fit), phi
        np.testing.assert_allclose(cs.gap, 0.0, atol=1e-12)
        assert np.all(cs.curvatures[:, 0] >= K_MIN), (phi, cs.curvatures)
        assert np.all(cs.surface_coordinates[:, 0] > theta_prev)  # the contact moves distally
        theta_prev = cs.surface_coordinates[:, 0]
        st = kinematics.compute(q)
        apex = st.patella.points_to_world(np.array([lig.patella_point_m]))[0]
        tub = st.tibia.points_to_world(np.array([lig.tibia_point_m]))[0]
        assert np.linalg.norm(apex - tub) == pytest.approx(lig.length_zero_pose_m, abs=1e-9)
        # the patella stays in front of / below the femur, within 60 mm of the flexion axis
        assert 0.025 < np.linalg.norm(q[6:8]) < 0.06
        assert abs(q[8]) < 0.01  # mediolateral shift of the patella below 10 mm
        # medial contact on the medial side of the lateral one
        assert cs.groove_points[0, 2] < cs.groove_points[1, 2]
    # at full extension the seated patella lies within 2 mm of Lenhart's default placement
    assert np.linalg.norm(track[0][0][6:9] - [0.053, 0.005, 0.004]) < 0.002


def test_contacts_are_convex_over_widened_tracks(geometry, kinematics):
    """Patellar tilt 0-0.12 rad, patellar flexion 0.6-1.1 x knee flexion, knee flexion 0-110 deg (the
    lightly loaded patella of maximum flexion untilts and flexes with the knee): every pose seats and both
    contacts are strict deepest points. While the patellar flexion is at most 100 deg they lie in the
    fitted domain, where k1 >= K_MIN; beyond (ratios >= 1 in deep flexion) they run past its
    distal-posterior end (theta > 140 deg laterally, the notch edge medially) and are still convex."""
    phis = np.radians(np.arange(0, 111, 5))
    for tilt in np.linspace(0.0, 0.12, 7):
        for ratio in np.linspace(0.6, 1.1, 6):
            contact = PatellofemoralContact(geometry)
            for phi in phis:
                q = np.zeros(NQ)
                q[3], q[11] = phi, tilt
                q, cs = seat_patella(contact, kinematics, q, flexion_ratio=ratio)
                where = (tilt, ratio, math.degrees(phi))
                np.testing.assert_allclose(cs.gap, 0.0, atol=1e-12)
                assert np.all(cs.convex), (where, cs.curvatures)
                if ratio * phi <= math.radians(100.0) + 1e-12:
                    assert np.all(cs.within_fit), (where, cs.surface_coordinates)
                    assert np.all(cs.curvatures[:, 0] >= K_MIN), (where, cs.curvatures)


def test_untilted_medial_facet_rests_on_the_floor_edge(geometry, kinematics, track):
    """The medial facet (32.3 deg) is steeper than the medial wall and the hull's bridge over the floor (22-30
    deg): untilted, it rests on the rounded edge of the medial hull at the groove floor (z = 3 mm), lateral of
    the tilted track's contact, and the contact is convex and inside the fitted domain (the rim band)."""
    contact = PatellofemoralContact(geometry)
    floor = geometry.groove("lateral").z_range_m[0]  # the portions split at the groove floor (z = 3 mm)
    for (_, cs_tilted), phi in zip(track[:10], np.arange(0, 91, 10)):
        q = np.zeros(NQ)
        q[3] = math.radians(phi)
        q, cs = seat_patella(contact, kinematics, q)
        assert np.all(cs.curvatures[:, 0] >= K_MIN) and np.all(cs.within_fit), (phi, cs.curvatures)
        z_m = cs.surface_coordinates[0, 1]
        assert cs_tilted.surface_coordinates[0, 1] < z_m, phi
        assert abs(z_m - floor) < 0.003, (phi, z_m)  # on the rounded floor edge, within the 3 mm rim band


def test_missing_contact_raises_contact_error(geometry, kinematics):
    """A patella turned round (facets facing away from the groove) has no contact point."""
    q = np.zeros(NQ)
    q[6:9] = [0.053, 0.005, 0.004]
    q[11] = math.pi
    with pytest.raises(ContactError, match="medial"):
        PatellofemoralContact(geometry).evaluate(kinematics.compute(q))


# ---------------------------------------------------------------------------------- loader
def _set(text, section, key, value):
    """Replace ``key = ...`` inside ``[section]`` of a TOML text."""
    out, inside = [], False
    for line in text.splitlines():
        if line.startswith("["):
            inside = line.split("]")[0] == f"[{section}"
        if inside and line.startswith(f"{key} ="):
            line = f"{key} = {value}"
        out.append(line)
    return "\n".join(out) + "\n"


def _write(tmp_path, text):
    p = tmp_path / "pf.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("edit, field", [
    (lambda t: re.sub(r"\nstiffness = 900.0", "\n", t, count=1), "stabilizers.mPFL.stiffness"),
    (lambda t: t.replace("[patellar_ligament]", "[patellar_ligament]\ncolour = 1.0"), "patellar_ligament.colour"),
    (lambda t: re.sub(r"\nz_scale_m = [^\n]*", "\nz_scale_m = nan", t, count=1), "groove.medial.z_scale_m"),
    (lambda t: _set(t, "facets.lateral", "normal", "[0.0, 1.0]"), "facets.lateral.normal"),
    (lambda t: _set(t, "facets.medial", "normal", "[-1.0, 0.1, 0.0]"), "facets.medial.normal"),
    (lambda t: _set(t, "groove.lateral", "theta_range_rad", "[1.0, 0.5]"), "groove.lateral.theta_range_rad"),
    (lambda t: _set(t, "patellar_ligament", "length_zero_pose_m", "inf"), "patellar_ligament.length_zero_pose_m"),
    (lambda t: _set(t, "stabilizers.mPFL", "stiffness", "-900.0"), "stabilizers.mPFL.stiffness"),
    (lambda t: re.sub(r"\ncoefficients_m = \[", "\ncoefficients_m = [1.0, ", t, count=1), "groove.medial.coefficients_m"),
])
def test_bad_file_raises_parameter_error_naming_field_and_file(tmp_path, edit, field):
    text = flat_patellofemoral_path().read_text()
    bad = edit(text)
    assert bad != text
    p = _write(tmp_path, bad)
    with pytest.raises(ParameterError) as err:
        load_patellofemoral(p)
    assert field in str(err.value) and str(p) in str(err.value)


def test_packaged_file_has_its_sources():
    text = flat_patellofemoral_path().read_text()
    assert "fit_patellofemoral.py" in text and "Lenhart" in text and "Apache-2.0" in text


# ---------------------------------------------------------------------------------- curved facets
def _pose(kinematics, q):
    st = kinematics.compute(q)
    return st, st.patella.rotation, st.patella.translation


def test_packaged_files_share_groove_ligament_and_stabilizers(geometry, curved):
    """The curved file differs from the default in its facets only; the default's facets are planes."""
    assert curved.grooves == geometry.grooves
    assert curved.patellar_ligament == geometry.patellar_ligament
    assert curved.stabilizers == geometry.stabilizers
    assert all(f.flat for f in geometry.facets) and not any(f.flat for f in curved.facets)
    text = default_patellofemoral_path().read_text()
    assert "fit_patellofemoral.py" in text and "Lenhart" in text and "Apache-2.0" in text


@pytest.mark.parametrize("side", FACETS)
def test_facet_surface_derivatives_normal_and_curvature(curved, side, rng):
    """y(u, v) of the facet graph: its point and normal at (0, 0), tangents normal to normal_at, the second
    derivatives n0 . y_ab = -k_ab (curvatures at the point), the compiled kernel's y, y_u, n and dn/du against
    the numpy methods and central differences."""
    from knee3d.patellofemoral import facet_into
    f = curved.facet(side)
    np.testing.assert_allclose(f.point(0.0, 0.0), f.point_m, atol=1e-17)
    np.testing.assert_allclose(f.normal_at(0.0, 0.0), f.normal, atol=1e-16)
    E = f.frame
    np.testing.assert_allclose(E.T @ E, np.eye(3), atol=1e-15)
    assert np.linalg.det(E) == pytest.approx(1.0)
    h = 1e-4
    ypp = (f.point(h, 0) - 2 * f.point(0, 0) + f.point(-h, 0)) / h**2
    yqq = (f.point(0, h) - 2 * f.point(0, 0) + f.point(0, -h)) / h**2
    ypq = (f.point(h, h) - f.point(h, -h) - f.point(-h, h) + f.point(-h, -h)) / (4 * h * h)
    k_uu, k_uv, k_vv = f.curvatures_per_m
    np.testing.assert_allclose([ypp @ E[:, 2], ypq @ E[:, 2], yqq @ E[:, 2]], [-k_uu, -k_uv, -k_vv], rtol=1e-6)
    k, d1, d2 = f.principal_curvatures()
    np.testing.assert_allclose(k, np.linalg.eigvalsh(f.curvature_tensor))
    assert abs(d1 @ E[:, 2]) < 1e-15 and abs(d2 @ E[:, 2]) < 1e-15
    for u, v in rng.uniform(-0.012, 0.012, (4, 2)):
        fu = (f.point(u + 1e-7, v) - f.point(u - 1e-7, v)) / 2e-7
        fv = (f.point(u, v + 1e-7) - f.point(u, v - 1e-7)) / 2e-7
        n = f.normal_at(u, v)
        np.testing.assert_allclose([fu @ n, fv @ n], 0.0, atol=1e-9)
        np.testing.assert_allclose(np.cross(fu, fv) / np.linalg.norm(np.cross(fu, fv)), n, atol=1e-8)
        y, yu, nk, nu = np.empty(3), np.empty((3, 2)), np.empty(3), np.empty((3, 2))
        W = facet_into(np.asarray(f.point_m), E, np.asarray(f.curvatures_per_m), u, v, y, yu, nk, nu)
        np.testing.assert_allclose(y, f.point(u, v), atol=1e-17)
        np.testing.assert_allclose(nk, n, atol=1e-15)
        np.testing.assert_allclose(yu, np.stack([fu, fv], 1), atol=1e-8)
        np.testing.assert_allclose(yu, f.point_derivatives(u, v)[1], atol=1e-16)
        dn = _fd(lambda w: f.normal_at(*w), np.array([u, v]), 1e-7)
        np.testing.assert_allclose(nu, dn, atol=1e-6)
        assert W == pytest.approx(1.0 / (n @ E[:, 2]))


@pytest.mark.parametrize("side", FACETS)
def test_curved_facets_fit_the_packaged_cartilage_mesh(geometry, curved, side):
    """Against the packaged (decimated) Lenhart 2015 patellar cartilage, the faces the fit selects (the facet's
    side of the ridge, normal within 37 deg of the flat facet's) lie within the fit's own rms + 0.05 mm of the
    curved facet (residual along its normal, area weighted) and at most 2 mm from it; the second-order terms
    remove at least a third of the least-squares plane's rms (medial 0.28 vs 0.84 mm, lateral 0.56 vs 0.90 mm);
    99 % of the faces project inside the facet's outline."""
    import tomllib
    from knee3d.outputs.meshes import mesh_directory, read_mesh
    m = read_mesh(mesh_directory() / "lenhart2015-R-patella-cartilage.stl", "patella_cartilage", "patella", "cartilage")
    tri = m.vertices[m.faces]
    cen = tri.mean(1)
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cr, axis=1) / 2
    fn = cr / (2 * area[:, None])
    (nm, pm), (nl, pl) = [(np.asarray(f.normal), np.asarray(f.point_m)) for f in geometry.facets]
    d = np.cross(nm, nl)
    r0 = np.linalg.solve(np.stack([nm, nl, d]), np.array([nm @ pm, nl @ pl, 0.0]))  # on the ridge
    medial = (cen - r0) @ (nm - nl) > 0
    flat, f = geometry.facet(side), curved.facet(side)
    k = (medial if side == "medial" else ~medial) & (fn @ np.asarray(flat.normal) > 0.8)
    a = area[k]
    u, v = f.coordinates(cen[k])
    res = (cen[k] - np.asarray(f.point_m)) @ np.asarray(f.normal) - f.height(u, v)
    rms = np.sqrt(np.sum(a * res**2) / a.sum())
    w = (cen[k] - np.asarray(f.point_m)) @ np.asarray(f.normal)
    A = np.stack([np.ones_like(u), u, v], 1) * np.sqrt(a)[:, None]  # least-squares plane w = c0 + c1 u + c2 v
    c, *_ = np.linalg.lstsq(A, w * np.sqrt(a), rcond=None)
    rms_plane = np.linalg.norm(A @ c - w * np.sqrt(a)) / np.sqrt(a.sum())
    rms_file = tomllib.loads(default_patellofemoral_path().read_text())["facets"][side]["rms_m"]
    assert rms < rms_file + 5e-5 and np.abs(res).max() < 0.002, (rms, rms_file)
    assert rms < 2.0 / 3.0 * rms_plane, (rms, rms_plane)
    assert np.mean(f.contains(u, v)) > 0.99


def test_curved_contact_conditions_hold_at_the_returned_points(curved, kinematics, curved_track, rng):
    """Kim's conditions for two curved surfaces at the returned pair: groove tangents normal to the facet normal
    n(y) (the groove's outward normal is -n), facet tangents normal to x - y, so x - y = g n; x on the groove,
    y on the facet (its (u, v) and normal by the numpy surface), g = n . (x - y)."""
    contact = PatellofemoralContact(curved)
    for q, _ in curved_track[1::3]:
        q = q + np.concatenate([np.zeros(6), rng.normal(0, [0.001, 0.001, 0.001, 0.01, 0.01, 0.01])])
        st, R, t = _pose(kinematics, q)
        cs = contact.evaluate(st, derivatives=False)
        for i, (s, f) in enumerate(zip(curved.grooves, curved.facets)):
            x, y, n = cs.groove_points[i], cs.facet_points[i], cs.normals[i]
            assert s.value(x) == pytest.approx(0.0, abs=1e-14)
            np.testing.assert_allclose(s.gradient(x) / np.linalg.norm(s.gradient(x)), -n, atol=1e-11)
            _, xu, _ = s.point_derivatives(*cs.surface_coordinates[i])
            np.testing.assert_allclose(n @ xu / np.linalg.norm(xu, axis=0), 0.0, atol=1e-11)
            u, v = cs.facet_coordinates[i]
            np.testing.assert_allclose(y, R @ f.point(u, v) + t, atol=1e-16)
            np.testing.assert_allclose(n, R @ f.normal_at(u, v), atol=1e-15)
            yu = R @ f.point_derivatives(u, v)[1]  # the solver's tolerance: 1e-15 m + 1e-12 |x - y|
            np.testing.assert_allclose((x - y) @ yu / np.linalg.norm(yu, axis=0), 0.0,
                                       atol=1e-15 + 1e-12 * np.linalg.norm(x - y))
            np.testing.assert_allclose(x - y, cs.gap[i] * n, atol=1e-14)
            assert cs.gap[i] == pytest.approx(n @ (x - y), abs=1e-17)
        assert np.all(cs.convex) and np.all(cs.within_fit)


def _cylinder_knee(curved, kinematics, q, R_cyl, k, d, thetas=(0.6, 0.7), zs=(-0.010, 0.015)):
    """The curved geometry with both groove portions replaced by the cylinder rho = R_cyl about the groove's axis,
    and each facet (curvatures k, k_uv = 0, u along the axis) placed at the pose q with its point on the ray at
    theta from the axis, d beyond the cylinder, its normal toward the axis: by symmetry the contact is at the facet
    point and the cylinder point below it, gap d, relative curvatures k_uu (along the axis) and k_vv + 1/R_cyl."""
    import dataclasses
    st, R, t = _pose(kinematics, q)
    grooves = tuple(dataclasses.replace(g, coefficients_m=(R_cyl,) + (0.0,) * 14) for g in curved.grooves)
    xc, yc = curved.grooves[0].axis_point_m
    facets, expected = [], []
    for f, th, z in zip(curved.facets, thetas, zs):
        e = np.array([math.cos(th), -math.sin(th), 0.0])
        p = np.array([xc, yc, z]) + (R_cyl + d) * e
        facets.append(dataclasses.replace(f, point_m=tuple(R.T @ (p - t)), normal=tuple(R.T @ -e),
                                          u_axis=tuple(R.T @ np.array([0.0, 0.0, 1.0])), curvatures_per_m=k))
        expected.append((th, z, np.array([xc, yc, z]) + R_cyl * e, p))
    return dataclasses.replace(curved, grooves=grooves, facets=tuple(facets)), st, expected


@pytest.mark.parametrize("k", [(20.0, 0.0, -15.0), (45.0, 0.0, 30.0), (10.0, 0.0, 0.0)])
def test_curved_contact_with_a_cylinder_in_closed_form(curved, kinematics, curved_track, k):
    """A second-order facet over a cylinder, symmetric about the facet point (see _cylinder_knee): contact pair,
    gap and relative principal curvatures in closed form; a concave facet (k_vv < 0) less curved than the cylinder
    is still a unique (convex) contact. (A plane would touch the cylinder along a generator: k_uu > 0.)"""
    R_cyl, d = 0.025, 4e-4
    q = curved_track[5][0]
    geo, st, expected = _cylinder_knee(curved, kinematics, q, R_cyl, k, d)
    cs = PatellofemoralContact(geo).evaluate(st)
    for i, (th, z, x, p) in enumerate(expected):
        np.testing.assert_allclose(cs.surface_coordinates[i], [th, z], atol=1e-12)
        np.testing.assert_allclose(cs.facet_coordinates[i], 0.0, atol=1e-14)
        np.testing.assert_allclose(cs.groove_points[i], x, atol=1e-15)
        np.testing.assert_allclose(cs.facet_points[i], p, atol=1e-15)
        assert cs.gap[i] == pytest.approx(d, abs=1e-15)
        np.testing.assert_allclose(cs.curvatures[i], sorted([k[0], k[2] + 1.0 / R_cyl]), atol=1e-9)
        assert cs.convex[i]


def test_facet_more_concave_than_the_groove_is_flagged_non_convex(curved, kinematics, curved_track):
    """Concave along the cylinder's axis (k_uu < 0: the straight generator is the groove's flat direction) the
    relative curvature there is k_uu < 0: the stationary pair at the symmetric point is not a deepest one (the
    facet would rest on its rims), and the contact says so."""
    geo, st, expected = _cylinder_knee(curved, kinematics, curved_track[5][0], 0.025, (-10.0, 0.0, 5.0), 4e-4)
    cs = PatellofemoralContact(geo).evaluate(st)
    np.testing.assert_allclose(cs.curvatures[:, 0], -10.0, atol=1e-9)
    assert not np.any(cs.convex)


@pytest.mark.parametrize("index", [1, 5, 9, 12])
def test_curved_gap_derivatives_match_finite_differences(curved, kinematics, curved_track, index):
    """dg/dq, d2g/dq2 (and its symmetry) and dx/dq of the curved contact against central differences of the gap
    with the contact pair re-solved at each perturbed pose."""
    _assert_gap_derivatives(curved, kinematics, curved_track[index][0])


def test_flat_facets_solved_as_curved_reproduce_the_plane_kernel(geometry, kinematics, track):
    """The four-unknown curved contact with zero curvature gives the plane kernel's results to the solvers'
    tolerance: both stop at |t . n| / |t| < 1e-12, within 1e-12 / k1 < 2e-13 m of the exact groove point
    (k1 >= 5 1/m); the gap is stationary there, so it agrees to round-off."""
    a = PatellofemoralContact(geometry)
    b = PatellofemoralContact(geometry, closed_form_flat=False)
    for q0, _ in track:
        q = q0 + np.array([0, 0, 0, 0, 0, 0, 0.0005, -0.0003, 0.0004, 0.01, -0.02, 0.015])
        st = kinematics.compute(q)
        ca, cb = a.evaluate(st), b.evaluate(st)
        for key, atol in (("groove_points", 2e-13), ("facet_points", 2e-13), ("normals", 0.0), ("gap", 1e-16),
                          ("surface_coordinates", 1e-11), ("facet_coordinates", 2e-13)):
            np.testing.assert_allclose(getattr(cb, key), getattr(ca, key), rtol=0, atol=atol, err_msg=key)
        np.testing.assert_allclose(cb.curvatures, ca.curvatures, rtol=1e-10)
        np.testing.assert_allclose(cb.dgap_dq, ca.dgap_dq, rtol=0, atol=1e-11 * np.abs(ca.dgap_dq).max())
        np.testing.assert_allclose(cb.d2gap_dq2, ca.d2gap_dq2, rtol=0, atol=1e-10 * np.abs(ca.d2gap_dq2).max())
        np.testing.assert_allclose(cb.dgroove_points_dq, ca.dgroove_points_dq, rtol=0, atol=1e-10)
        assert np.array_equal(cb.convex, ca.convex) and np.array_equal(cb.within_fit, ca.within_fit)


def test_curved_cold_start_and_warm_start_agree(curved, kinematics, curved_track):
    q, _ = curved_track[6]
    st = kinematics.compute(q)
    warm = PatellofemoralContact(curved)
    for qq, _ in curved_track[:7]:
        warm.evaluate(kinematics.compute(qq), derivatives=False)
    a = warm.evaluate(st, derivatives=False)
    b = PatellofemoralContact(curved).evaluate(st, derivatives=False)
    np.testing.assert_allclose(a.groove_points, b.groove_points, atol=1e-12)
    np.testing.assert_allclose(a.facet_points, b.facet_points, atol=1e-12)


def test_curved_penetration_is_negative_gap(curved, kinematics, curved_track):
    q, cs0 = curved_track[4]
    m = cs0.normals.mean(0)
    m /= np.linalg.norm(m)
    q1 = q.copy()
    q1[6:9] += 0.001 * m
    cs = PatellofemoralContact(curved).evaluate(kinematics.compute(q1), derivatives=False)
    np.testing.assert_allclose(cs.gap, -0.001 * (cs0.normals @ m), atol=2e-5)
    assert np.all(cs.gap < 0)


def test_curved_contacts_are_convex_over_widened_tracks(curved, kinematics):
    """Relative curvature positive along tracks around the isometric sweeps' poses (lateral tilt -0.05..0.12 rad,
    patellar flexion 0.6-1.1 x knee flexion, knee flexion 0-110 deg): every pose seats, both pairs are strict
    deepest points (the medial facet is convex; the lateral facet's mediolateral concavity, -3 1/m, stays below
    the groove's k1 >= 5 1/m); inside the groove's fitted domain while the patellar flexion is at most 95 deg
    (the curved facets touch the groove more distally than planes), where k1 >= 8 1/m."""
    for tilt in (-0.05, 0.0, 0.06, 0.12):
        for ratio in (0.6, 0.8, 1.0, 1.1):
            contact = PatellofemoralContact(curved)
            for phi in np.radians(np.arange(0, 111, 10)):
                q = np.zeros(NQ)
                q[3], q[11] = phi, tilt
                q, cs = seat_patella(contact, kinematics, q, flexion_ratio=ratio)
                where = (tilt, ratio, math.degrees(phi))
                np.testing.assert_allclose(cs.gap, 0.0, atol=1e-12)
                assert np.all(cs.convex), (where, cs.curvatures)
                if ratio * phi <= math.radians(95.0) + 1e-12:
                    assert np.all(cs.within_fit), (where, cs.surface_coordinates)
                    assert np.all(cs.curvatures[:, 0] >= 8.0), (where, cs.curvatures)


def test_curved_missing_contact_raises_contact_error(curved, kinematics):
    q = np.zeros(NQ)
    q[6:9] = [0.053, 0.005, 0.004]
    q[11] = math.pi
    with pytest.raises(ContactError, match="medial"):
        PatellofemoralContact(curved).evaluate(kinematics.compute(q))


def _reverse(text, section, key):
    """Reverse the list ``key`` of ``[section]`` (a clockwise outline)."""
    import tomllib
    vals = tomllib.loads(text)
    for part in section.split("."):
        vals = vals[part]
    return _set(text, section, key, "[" + ", ".join(repr(v) for v in vals[key][::-1]) + "]")


def _shift(text, section, key, by):
    import tomllib
    vals = tomllib.loads(text)
    for part in section.split("."):
        vals = vals[part]
    return _set(text, section, key, "[" + ", ".join(repr(v + by) for v in vals[key]) + "]")


@pytest.mark.parametrize("edit, field", [
    (lambda t: _set(t, "facets.medial", "u_axis", "[0.0, 0.0, 0.9]"), "facets.medial.u_axis"),
    (lambda t: _set(t, "facets.lateral", "u_axis", "[0.0, 1.0, 0.0]"), "facets.lateral.u_axis"),  # not normal to n
    (lambda t: _set(t, "facets.medial", "curvatures_per_m", "[5000.0, 0.0, 10.0]"), "facets.medial.curvatures_per_m"),
    (lambda t: _set(t, "facets.medial", "curvatures_per_m", "[45.0, 20.0]"), "facets.medial.curvatures_per_m"),
    (lambda t: _set(t, "facets.lateral", "curvatures_per_m", "[1.0, nan, 2.0]"), "facets.lateral.curvatures_per_m"),
    (lambda t: re.sub(r"\ncurvatures_per_m = [^\n]*", "\n", t, count=1), "facets.medial.curvatures_per_m"),
    (lambda t: _reverse(_reverse(t, "facets.lateral", "outline_u_m"), "facets.lateral", "outline_v_m"),
     "facets.lateral.outline_u_m"),  # clockwise
    (lambda t: _set(t, "facets.medial", "outline_v_m", "[0.0, 0.01, 0.0]"), "facets.medial.outline_v_m"),
    (lambda t: _shift(t, "facets.medial", "outline_u_m", 0.05), "facets.medial.outline_u_m"),  # point outside
    (lambda t: _set(t, "facets.lateral", "outline_u_m", "[0.01, -0.01]"), "facets.lateral.outline_u_m"),
    (lambda t: t.replace("[facets.medial]", "[facets.medial]\nradius_m = 0.02"), "facets.medial.radius_m"),
    (lambda t: _set(t, "facets", "interfacet_angle_deg", "130.0"), "facets.interfacet_angle_deg"),
])
def test_bad_facet_table_raises_parameter_error_naming_field_and_file(tmp_path, edit, field):
    text = default_patellofemoral_path().read_text()
    bad = edit(text)
    assert bad != text
    p = _write(tmp_path, bad)
    with pytest.raises(ParameterError) as err:
        load_patellofemoral(p)
    assert field in str(err.value) and str(p) in str(err.value)
