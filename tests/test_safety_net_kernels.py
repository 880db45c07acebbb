"""Safety net (issue 11, item 6): the compiled force-law kernels against the published laws, written
out here independently from their equations, at random inputs covering every branch.

* Ligaments: Blankevoort et al. (1991) in its published form with the spring parameter eps_l,
  F = k eps^2 / (4 eps_l) for 0 <= eps <= 2 eps_l, F = k (eps - eps_l) above, F = 0 for eps < 0
  (OpenSim ``Blankevoort1991Ligament``, eps_l = 0.03; knee3d's ``transition_strain`` is 2 eps_l),
  against the compiled ``_blankevoort_kernel`` and through ``LigamentSet.evaluate`` at random poses.
  A consistent change of the transition factor (toe region k eps^2 / (c eps_t) with c != 2, and its
  derivative and energy changed to match) keeps every energy/finite-difference test green; these
  comparisons catch it.
* Tibiofemoral layer laws (contact.py docstring): linear p = K d/h and Blankevoort 1991
  p = -K ln(1 - d/h), their integrals Phi and Psi in 60-digit decimal arithmetic, against the compiled
  ``_layer_law``; and the contact element itself (closed-form contact point of an axis-aligned
  ellipsoid, its Gaussian curvature, the depth) at random tibial poses, with both laws.
* Plateau planes: their normals against the slopes of the parameter file, recomputed here
  (a swapped posterior/frontal slope or periphery sign moves a normal by degrees).
* Hill model: the isometric equation F_T = F0 (a f_L + f_PE) cos(alpha) with the linear tendon and
  constant-thickness pennation (muscles.py docstring), Thelen 2003 curves written out here and the
  Millard 2012 curves through their public Bezier objects, at random lengths and activations.

Measured agreement (this machine; tolerances in brackets): ligament kernel vs reference <= 4e-16
relative (1e-13); layer laws, linear 2.5e-16, Blankevoort 6e-14 where its closed form cancels just
above delta/h = 0.1 (1e-13, the law's documented accuracy, plus the input's rounding amplified by the
law's condition number near a crushed layer); contact point 1.1e-14 m (1e-13 m: the contact Newton's
own tolerance is 1e-14 m), force 2.6e-13 relative (1e-10), force and point derivatives 2.4e-10 and
8e-11 of their largest entry (2e-9, 1e-9); Hill residual 9.7e-11 F0 (1e-10 F0, the solver's own
tolerance), dF_T/dL 2.2e-7 relative with the Millard curves and 4.4e-8 with Thelen's (1e-6; the
finite differences of the reference, through the Bezier curves' own root solve, are the floor).
"""

import dataclasses
import decimal
import math
import tomllib

import numpy as np
import pytest
from scipy import integrate

from knee3d.contact import (TibiofemoralContact, _layer_law, blankevoort1991_contact_energy,
                            blankevoort1991_contact_force, blankevoort1991_contact_stiffness,
                            blankevoort1991_peak_pressure, paraboloid_contact_energy, paraboloid_contact_force,
                            paraboloid_contact_stiffness, paraboloid_peak_pressure)
from knee3d.equilibrium import PassiveKnee
from knee3d.errors import ContactError
from knee3d.isometric import IsometricKnee
from knee3d.ligaments import LigamentSet, _blankevoort_kernel, blankevoort_energy, blankevoort_force
from knee3d.muscle_curves import active_force_length_curve, fiber_force_length_curve
from knee3d.muscle_parameters import HillConstants, load_muscle_set
from knee3d.muscles import HillModel
from knee3d.parameters import default_parameter_path, load_parameters
from knee3d.patellofemoral import load_patellofemoral

EPS_L = 0.03  # Blankevoort 1991 / OpenSim Blankevoort1991Ligament spring parameter (transition at 2 eps_l)


# ------------------------------------------------------------------------------------------------
# reference laws, written from their equations

def ref_blankevoort(eps, k, eps_l):
    """Published form: (F, dF/deps, integral_0^eps F)."""
    if eps <= 0.0:
        return 0.0, 0.0, 0.0
    if eps <= 2.0 * eps_l:
        return k * eps * eps / (4.0 * eps_l), k * eps / (2.0 * eps_l), k * eps ** 3 / (12.0 * eps_l)
    toe_energy = k * (2.0 * eps_l) ** 3 / (12.0 * eps_l)  # = 2 k eps_l^2 / 3
    return k * (eps - eps_l), k, toe_energy + k * ((eps - eps_l) ** 2 - eps_l ** 2) / 2.0


def _strain_samples(rng, eps_t, n=400):
    """Strains in every branch: slack, toe, linear, and the two joints exactly."""
    return np.concatenate([rng.uniform(-0.3, 0.0, n // 4), rng.uniform(0.0, eps_t, n // 2),
                           rng.uniform(eps_t, 0.4, n // 4), [0.0, eps_t, -1e-15, 1e-15]])


D = decimal.Decimal


def ref_layer(law, K, h, delta):
    """(p, Phi = int_0^delta p, Psi = int_0^delta Phi) of the layer law at depth delta, 60 digits."""
    with decimal.localcontext() as ctx:
        ctx.prec = 60
        Kd, hd, d = D(K), D(h), D(delta)
        if d <= 0:
            return 0.0, 0.0, 0.0
        if law == "linear":  # p = K d/h
            return float(Kd * d / hd), float(Kd * d * d / (2 * hd)), float(Kd * d ** 3 / (6 * hd))
        if d >= hd:
            return math.nan, math.nan, math.nan
        L = (1 - d / hd).ln()  # p = -K ln(1 - d/h); integrals by parts
        return (float(-Kd * L), float(Kd * (d + (hd - d) * L)),
                float(Kd * (D(3) * d * d / 4 - hd * d / 2 - (hd - d) ** 2 * L / 2)))


# ------------------------------------------------------------------------------------------------
# ligaments

def test_packaged_transition_strain_is_twice_blankevoorts_eps_l():
    """The law's one shape constant, read from the file: eps_t = 2 eps_l = 0.06."""
    raw = tomllib.loads(default_parameter_path().read_text())
    assert raw["ligament_law"]["transition_strain"] == pytest.approx(2 * EPS_L, abs=1e-15)
    assert load_parameters().ligament_law.transition_strain == pytest.approx(2 * EPS_L, abs=1e-15)


@pytest.mark.parametrize("eps_t", [2 * EPS_L, 0.037, 0.11])
def test_compiled_ligament_kernel_matches_the_published_law(eps_t):
    rng = np.random.default_rng(11)
    eps = _strain_samples(rng, eps_t)
    L0 = rng.uniform(0.01, 0.12, eps.size)
    k = rng.uniform(500.0, 12000.0, eps.size)
    L = L0 * (1.0 + eps)
    e, T, dT, U = _blankevoort_kernel(L, L0, k, eps_t)
    ref = np.array([ref_blankevoort(x, ki, eps_t / 2) for x, ki in zip((L - L0) / L0, k)])
    np.testing.assert_allclose(e, (L - L0) / L0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(T, ref[:, 0], rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(dT, ref[:, 1] / L0, rtol=1e-13, atol=1e-10)  # per metre: dF/deps / L0
    np.testing.assert_allclose(U, np.sum(L0 * ref[:, 2]), rtol=1e-12)
    # the public numpy law (used by tests and tables) says the same
    F, dF = blankevoort_force(e, k, eps_t)
    np.testing.assert_allclose(F, ref[:, 0], rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(dF, ref[:, 1], rtol=1e-13, atol=1e-10)
    np.testing.assert_allclose(blankevoort_energy(e, k, eps_t, L0), L0 * ref[:, 2], rtol=1e-12, atol=1e-15)


def test_reference_energy_is_the_integral_of_the_reference_force():
    """The reference itself: energy by quadrature of F (so the comparison above checks U too)."""
    for eps in (0.01, 0.06, 0.09, 0.25):
        quad, _ = integrate.quad(lambda x: ref_blankevoort(x, 3000.0, EPS_L)[0], 0.0, eps, points=[2 * EPS_L],
                                 epsabs=0, epsrel=1e-13)
        assert ref_blankevoort(eps, 3000.0, EPS_L)[2] == pytest.approx(quad, rel=1e-12)


@pytest.fixture(scope="module")
def iso_knee():
    return IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())


def _random_poses(n, seed):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = np.zeros(12)
        phi = rng.uniform(0.0, np.radians(100))
        q[:3] = rng.normal(scale=3e-3, size=3)
        q[3], q[4], q[5] = phi, rng.normal(scale=0.05), rng.normal(scale=0.15)
        beta = 0.7 * phi  # patella roughly where the groove holds it
        q[6:9] = (0.053 * np.cos(beta) + 0.005 * np.sin(beta), -0.053 * np.sin(beta) + 0.005 * np.cos(beta), 0.004)
        q[6:9] += rng.normal(scale=2e-3, size=3)
        q[9], q[10], q[11] = beta, rng.normal(scale=0.05), rng.normal(scale=0.1)
        out.append(q)
    return out


def test_ligament_and_stabilizer_tensions_follow_the_published_law_at_random_poses(iso_knee):
    """LigamentSet.evaluate (path lengths -> compiled law) against the reference law at its own
    lengths, with the slack length recomputed from the reference strain and the path length at q = 0;
    the energies too. Every branch occurs over the poses (checked)."""
    ligs, stabs = iso_knee.passive.ligaments, iso_knee.stabilizers
    params = iso_knee.params
    eps_l = params.ligament_law.transition_strain / 2
    # slack lengths from the reference pose (a fresh set: the reference pose's wraps do not warm-start ours)
    fresh = LigamentSet(params)
    L_ref = fresh.paths.evaluate(iso_knee.kinematics.compute(np.zeros(12)), second_order=False).length
    np.testing.assert_allclose(ligs.slack_length, L_ref / (1 + np.array([l.reference_strain for l in params.ligaments])),
                               rtol=1e-12)
    geo = iso_knee.pf_geometry
    np.testing.assert_allclose(stabs.slack_length, [s.reference_length_m / (1 + s.reference_strain)
                                                    for s in geo.stabilizers], rtol=1e-14)
    branches = set()
    for q in _random_poses(12, 5):
        kin = iso_knee.kinematics.compute(q)
        for lset, k in ((ligs, [l.stiffness for l in params.ligaments]), (stabs, [s.stiffness for s in geo.stabilizers])):
            st = lset.evaluate(kin)
            eps = (st.lengths - lset.slack_length) / lset.slack_length
            ref = np.array([ref_blankevoort(e, ki, eps_l) for e, ki in zip(eps, k)])
            np.testing.assert_allclose(st.strains, eps, rtol=0, atol=1e-14)
            np.testing.assert_allclose(st.tensions, ref[:, 0], rtol=1e-12, atol=1e-10)
            np.testing.assert_allclose(st.dtension_dlength, ref[:, 1] / lset.slack_length, rtol=1e-12, atol=1e-8)
            np.testing.assert_allclose(st.energy, np.sum(lset.slack_length * ref[:, 2]), rtol=1e-12, atol=1e-14)
            # generalized force -sum T dL/dq
            np.testing.assert_allclose(st.generalized_force, -ref[:, 0] @ st.path.jacobian, rtol=1e-12, atol=1e-10)
            branches |= {int(b) for b in np.digitize(eps, [0.0, 2 * eps_l])}
    assert branches == {0, 1, 2}  # slack, toe and linear bundles all occur


# ------------------------------------------------------------------------------------------------
# tibiofemoral layer laws

@pytest.mark.parametrize("law, code", [("linear", 0), ("blankevoort1991", 1)])
def test_compiled_layer_law_matches_the_closed_forms(law, code):
    """Every branch: lift-off (delta <= 0), the series below delta/h = 0.1 (law 1), the closed form above,
    delta -> h, and a crushed layer (law 1: NaN; the linear law is defined at every depth)."""
    rng = np.random.default_rng(3)
    ratio = np.concatenate([rng.uniform(-0.5, 0.0, 20), 10 ** rng.uniform(-7, -1, 60), rng.uniform(0.1, 0.999, 60),
                            [0.0, 0.1, 0.1 * (1 - 1e-13), 0.1 * (1 + 1e-13), 0.999999], rng.uniform(1.0, 1.5, 10)])
    worst = 0.0
    for x in ratio:
        K, h = rng.uniform(5e6, 4e7), rng.uniform(0.002, 0.01)
        got = np.array(_layer_law(code, K, h, x * h))
        want = np.array(ref_layer(law, K, h, x * h))
        if np.isnan(want).any():
            assert np.isnan(got).all(), (x, got)
            continue
        err = np.abs(got - want) / np.maximum(np.abs(want), 1e-300)
        err[want == 0] = np.abs(got[want == 0])
        # the input delta/h is rounded once (1.1e-16 relative); near a crushed layer p = -K ln(1 - x)
        # amplifies that by its condition number x / ((1 - x) |ln(1 - x)|) (7e4 at x = 1 - 1e-6)
        cond = 1.0 if (law == "linear" or x <= 0) else max(1.0, x / ((1 - x) * abs(math.log1p(-x))))
        worst = max(worst, err.max() / cond)
        assert err.max() <= 1e-13 + 4e-16 * cond, (law, x, got, want)
    assert worst > 0 or law == "linear"  # the comparison is not vacuous


@pytest.mark.parametrize("law", ["linear", "blankevoort1991"])
def test_public_contact_law_functions_match_the_closed_forms(law):
    """F = 2 pi sqrt(R1 R2) Phi, dF/ddelta = 2 pi sqrt(R1 R2) p, U = 2 pi sqrt(R1 R2) Psi, p_max = p."""
    fns = {"linear": (paraboloid_contact_force, paraboloid_contact_stiffness, paraboloid_contact_energy,
                      paraboloid_peak_pressure),
           "blankevoort1991": (blankevoort1991_contact_force, blankevoort1991_contact_stiffness,
                               blankevoort1991_contact_energy, blankevoort1991_peak_pressure)}[law]
    rng = np.random.default_rng(4)
    for x in np.concatenate([10 ** rng.uniform(-6, -1, 15), rng.uniform(0.1, 0.99, 15)]):
        K, h, R1, R2 = rng.uniform(5e6, 4e7), rng.uniform(0.002, 0.01), rng.uniform(0.01, 0.05), rng.uniform(0.01, 0.08)
        p, Phi, Psi = ref_layer(law, K, h, x * h)
        s = 2 * math.pi * math.sqrt(R1 * R2)
        np.testing.assert_allclose(fns[0](x * h, K, h, R1, R2), s * Phi, rtol=1e-12)
        np.testing.assert_allclose(fns[1](x * h, K, h, R1, R2), s * p, rtol=1e-12)
        np.testing.assert_allclose(fns[2](x * h, K, h, R1, R2), s * Psi, rtol=1e-12)
        np.testing.assert_allclose(fns[3](x * h, K, h), p, rtol=1e-12)


# ------------------------------------------------------------------------------------------------
# the tibiofemoral contact element and the plateau planes

def _raw_knee():
    return tomllib.loads(default_parameter_path().read_text())


def expected_plateau_normals():
    """Unit normals in T (tibia -> femur) of planes that descend posteriorly (-x) by the posterior slope
    and toward their compartment's periphery (medial -z, lateral +z) by the frontal slope, from the
    file's degrees: y = y0 + tan(s_p) dx + tan(s_f) dz (medial), y0 + tan(s_p) dx - tan(s_f) dz (lateral)."""
    raw = _raw_knee()["plateaus"]
    out = {}
    for comp, side in (("medial", -1.0), ("lateral", +1.0)):
        sp, sf = math.radians(raw[comp]["posterior_slope_deg"]), math.radians(raw[comp]["frontal_slope_deg"])
        n = np.array([-math.tan(sp), 1.0, side * math.tan(sf)])
        out[comp] = n / np.linalg.norm(n)
    return out


def test_plateau_normals_follow_the_files_slopes():
    """A swapped posterior/frontal slope, a swapped periphery sign or swapped compartments move a
    normal by 5 deg (lateral 7 deg posterior against 2 deg frontal) or 4 deg (the frontal sign)."""
    raw = _raw_knee()["plateaus"]
    # the data the docs describe: lateral 7 deg posterior, medial 2; 2 deg toward each periphery
    assert (raw["lateral"]["posterior_slope_deg"], raw["medial"]["posterior_slope_deg"]) == (7.0, 2.0)
    assert (raw["lateral"]["frontal_slope_deg"], raw["medial"]["frontal_slope_deg"]) == (2.0, 2.0)
    contact = TibiofemoralContact(load_parameters())
    want = expected_plateau_normals()
    for i, comp in enumerate(contact.names):
        n = contact.plane_normals_body[i]
        np.testing.assert_allclose(n, want[comp], atol=1e-14)
        # the slopes read back as angles: sagittal tilt posterior-down, frontal tilt periphery-down
        sp = math.degrees(math.atan2(-n[0], n[1]))
        sf = math.degrees(math.atan2((1 if comp == "lateral" else -1) * n[2], n[1]))
        assert sp == pytest.approx(raw[comp]["posterior_slope_deg"], abs=1e-12)
        assert sf == pytest.approx(raw[comp]["frontal_slope_deg"], abs=1e-12)
        np.testing.assert_allclose(contact.plane_points_body[i], raw[comp]["centroid_m"], atol=0)


def _ellipsoid_contact(center, semi, m):
    """Point of an axis-aligned ellipsoid whose outward normal is m (closed form) and the Gaussian
    curvature there: x = c + D^2 m / |D m|, K = 1 / (a b c)^2 / (sum u_i^2 / a_i^4)^2."""
    a = np.asarray(semi, float)
    u = a ** 2 * m / np.sqrt(np.sum(a ** 2 * m ** 2))
    K = 1.0 / (np.prod(a) ** 2 * np.sum(u ** 2 / a ** 4) ** 2)
    return np.asarray(center) + u, K


def _law_params(law):
    p = load_parameters()
    return dataclasses.replace(p, contact={c: dataclasses.replace(v, layer_law=law) for c, v in p.contact.items()})


@pytest.mark.parametrize("law", ["linear", "blankevoort1991"])
def test_contact_element_rebuilt_from_the_geometry(law):
    """At random seated tibial poses: the plateau frame, the contact point (closed form on the condyle
    ellipsoid), the depth, the Gaussian curvature and the force F = 2 pi Phi(delta) / sqrt(K_G) along -n,
    recomputed here from the file's geometry; lifted-off compartments carry nothing."""
    raw = _raw_knee()
    knee = PassiveKnee(_law_params(law))
    contact = knee.contact
    normals_T = expected_plateau_normals()
    rng = np.random.default_rng(21)
    lifted = loaded = 0
    for _ in range(10):
        phi = rng.uniform(0, np.radians(110))
        x = knee.seated_guess(phi, depth_m=rng.uniform(-5e-4, 2.5e-3)) + rng.normal(scale=[5e-4, 1e-4, 5e-4, 0.02, 0.05])
        q = knee.q_from_free(x, phi)
        try:
            tib = knee.kinematics.compute(q).tibia
            st = contact.evaluate(tib)
        except ContactError:  # a random pose may crush a Blankevoort layer (tested elsewhere)
            continue
        for i, comp in enumerate(contact.names):
            c = raw["contact"][comp]
            E, nu, h = c["youngs_modulus"], c["poissons_ratio"], c["layer_thickness"]
            K = (1 - nu) * E / ((1 + nu) * (1 - 2 * nu))
            cond = raw["condyles"][comp]
            semi = np.array(cond["bone_semi_axes_m"]) + cond["cartilage_thickness_m"]
            n = tib.rotation @ normals_T[comp]
            p = tib.rotation @ np.array(raw["plateaus"][comp]["centroid_m"]) + tib.translation
            xf, KG = _ellipsoid_contact(cond["center_m"], semi, -n)
            delta = n @ (p - xf)
            np.testing.assert_allclose(st.normals[i], n, atol=1e-14)
            np.testing.assert_allclose(st.femur_points[i], xf, atol=1e-13)
            np.testing.assert_allclose(st.tibia_points[i], xf + delta * n, atol=1e-13)
            assert st.depth[i] == pytest.approx(delta, abs=1e-14)
            F = 2 * math.pi * ref_layer(law, K, h, delta)[1] / math.sqrt(KG)
            assert st.force[i] == pytest.approx(F, rel=1e-10, abs=1e-12)
            np.testing.assert_allclose(st.forces_on_tibia[i], -F * n, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(np.prod(st.radii[i]), 1.0 / KG, rtol=1e-9)
            assert st.peak_pressure[i] == pytest.approx(ref_layer(law, K, h, delta)[0], rel=1e-10, abs=1e-9)
            lifted += delta <= 0
            loaded += delta > 0
    assert lifted >= 1 and loaded >= 8


def _reference_contact(knee, raw, q):
    """Forces on the tibia (2, 3) and femoral contact points (2, 3) from the closed forms above."""
    tib = knee.kinematics.compute(q, False).tibia
    normals_T = expected_plateau_normals()
    f, x = [], []
    for comp, law in zip(knee.contact.names, knee.contact.layer_laws):
        c, cond = raw["contact"][comp], raw["condyles"][comp]
        E, nu, h = c["youngs_modulus"], c["poissons_ratio"], c["layer_thickness"]
        K = (1 - nu) * E / ((1 + nu) * (1 - 2 * nu))
        n = tib.rotation @ normals_T[comp]
        p = tib.rotation @ np.array(raw["plateaus"][comp]["centroid_m"]) + tib.translation
        semi = np.array(cond["bone_semi_axes_m"]) + cond["cartilage_thickness_m"]
        xf, KG = _ellipsoid_contact(cond["center_m"], semi, -n)
        f.append(-2 * math.pi * ref_layer(law, K, h, n @ (p - xf))[1] / math.sqrt(KG) * n)
        x.append(xf)
    return np.array(f), np.array(x)


@pytest.mark.parametrize("law", ["linear", "blankevoort1991"])
def test_contact_force_derivatives_match_the_closed_form(law):
    """df/dq and dx/dq of the compiled kernel (implicit function theorem on the contact conditions,
    d K_G/dx in closed form) against central differences of the closed-form contact above (no inner
    solver, hence no solver noise), two step sizes each. Measured: forces 2.4e-10 (h = 1e-7) and
    1e-10 (h = 3e-8) of the largest entry, truncation-limited (the Blankevoort layer's third
    derivative over its first, ~1e5 /m^2 at delta = 1.5 mm, gives 2.4e-8 at h = 1e-6); points 3e-11
    (h = 1e-5) and 8e-11 (h = 1e-6). Differences of the kernel itself are limited by its contact-point
    tolerance (1e-14 m / h: 2.5e-7 at h = 1e-6), which is why the reference is the closed form."""
    raw = _raw_knee()
    knee = PassiveKnee(_law_params(law))
    phi = np.radians(40)
    q = knee.q_from_free(knee.seated_guess(phi, depth_m=1.5e-3) + np.array([3e-4, 0, -2e-4, 0.03, -0.08]), phi)
    st = knee.contact.evaluate(knee.kinematics.compute(q).tibia)
    assert np.all(st.depth > 0)
    np.testing.assert_allclose(st.forces_on_tibia, _reference_contact(knee, raw, q)[0], rtol=1e-10)
    for which, steps, tol in ((0, (1e-7, 3e-8), 2e-9), (1, (1e-5, 1e-6), 1e-9)):
        got = (st.dforces_dq, st.dpoints_dq)[which]
        for h in steps:
            fd = np.zeros_like(got)
            for j in range(6):
                e = np.zeros(12)
                e[j] = h
                fd[..., j] = (_reference_contact(knee, raw, q + e)[which]
                              - _reference_contact(knee, raw, q - e)[which]) / (2 * h)
            err = np.abs(got - fd).max() / np.abs(fd).max()
            assert err <= tol, (which, h, err)
            assert np.all(got[..., 6:] == 0)  # the patella's columns: the contact does not move with it


# ------------------------------------------------------------------------------------------------
# Hill model

THELEN = HillConstants()  # the Thelen 2003 constants


def _curves(hill, e0):
    """(f_L, f_PE) of the family: Thelen 2003 written out (with the documented C1 blend of the passive
    onset over |l - 1| < 0.005), Millard 2012 through its public Bezier curves."""
    if hill.curves == "thelen2003":
        def fl(l):
            return math.exp(-(l - 1) ** 2 / hill.active_force_length_width)

        def fp(l):
            b, d = 0.005, l - 1
            z = d if d >= b else (0.0 if d <= -b else (d + b) ** 2 / (4 * b))
            k = hill.passive_force_shape
            return (math.exp(k * z / e0) - 1) / (math.exp(k) - 1)
        return fl, fp
    act = active_force_length_curve(hill.active_min_norm_fiber_length, hill.active_transition_norm_fiber_length,
                                    hill.active_max_norm_fiber_length, hill.active_shallow_ascending_slope,
                                    hill.active_minimum_value)
    pas = fiber_force_length_curve(0.0, e0)
    return (lambda l: float(act(l))), (lambda l: float(pas(l)))


def _hill_residual(m, hill, F, L, a):
    """g(F_T, L_MT) = F_T - F0 (a f_L + f_PE) cos(alpha): tendon l_T = l_Ts (1 + eps0 F/F0), projected fibre
    x = L - l_T, fibre l_M = sqrt(w^2 + x^2) with w = l0 sin(alpha0), cos(alpha) = x / l_M."""
    e0 = hill.passive_strain_at_one_norm_force if m.passive_strain_at_one_norm_force is None \
        else m.passive_strain_at_one_norm_force
    fl, fp = _curves(hill, e0)
    lt = m.tendon_slack_length * (1 + hill.tendon_strain_at_one_norm_force * F / m.max_isometric_force)
    w = m.optimal_fiber_length * math.sin(m.pennation_angle_at_optimal)
    x = L - lt
    lm = math.hypot(w, x)
    ln = lm / m.optimal_fiber_length
    return F - m.max_isometric_force * (a * fl(ln) + fp(ln)) * x / lm


@pytest.mark.parametrize("family", ["millard2012", "thelen2003"])
def test_hill_solution_satisfies_the_isometric_equation(family):
    """Random lengths from slack to stretched fibres and random activations (0 to 1): the tendon force
    solves the reference equation to the solver's tolerance (1e-10 F0), the reported fibre, tendon
    and pennation follow from it, a slack unit carries nothing, and dF_T/dL_MT is the implicit-function
    derivative -g_L / g_F of the reference (central differences of g)."""
    ms = load_muscle_set()
    if family == "thelen2003":
        ms = dataclasses.replace(ms, hill=THELEN)
    assert ms.hill.curves == family
    hill = HillModel(ms)
    rng = np.random.default_rng(8)
    l0 = np.array([m.optimal_fiber_length for m in ms.muscles])
    lts = np.array([m.tendon_slack_length for m in ms.muscles])
    F0 = np.array([m.max_isometric_force for m in ms.muscles])
    worst = 0.0
    for stretch in np.concatenate([rng.uniform(-0.3, 0.0, 2), rng.uniform(0.3, 1.7, 10)]):
        L = lts + stretch * l0 * rng.uniform(0.9, 1.1, l0.size)
        a = rng.uniform(0, 1, l0.size)
        a[rng.integers(0, l0.size, 2)] = 0.0
        sol = hill.solve(L, a)
        assert sol.converged.all()
        for i, m in enumerate(ms.muscles):
            F = sol.tendon_force[i]
            if L[i] <= lts[i]:
                assert F == 0.0 and sol.dforce_dlength[i] == 0.0
                continue
            g = _hill_residual(m, ms.hill, F, L[i], a[i])
            assert abs(g) <= 1e-10 * F0[i] * (1 + 1e-9), (m.name, g)
            lt = lts[i] * (1 + ms.hill.tendon_strain_at_one_norm_force * F / F0[i])
            w = l0[i] * math.sin(m.pennation_angle_at_optimal)
            assert sol.tendon_length[i] == pytest.approx(lt, rel=1e-14)
            assert sol.fiber_length[i] == pytest.approx(math.hypot(w, L[i] - lt), rel=1e-12)
            assert sol.pennation_angle[i] == pytest.approx(math.atan2(w, L[i] - lt), rel=1e-12, abs=1e-15)
            hF, hL = 2e-7 * F0[i], 2e-8  # the active curve bends sharply near its minimum (l/l0 = 0.44): small steps
            gF = (_hill_residual(m, ms.hill, F + hF, L[i], a[i]) - _hill_residual(m, ms.hill, F - hF, L[i], a[i])) / (2 * hF)
            gL = (_hill_residual(m, ms.hill, F, L[i] + hL, a[i]) - _hill_residual(m, ms.hill, F, L[i] - hL, a[i])) / (2 * hL)
            want = -gL / gF
            err = abs(sol.dforce_dlength[i] - want) / max(abs(want), 1e-3 * F0[i] / l0[i])
            worst = max(worst, err)
            assert err <= 1e-6, (m.name, sol.dforce_dlength[i], want)
    assert worst > 0.0
