"""Safety net (issue 11, item 6): the two equilibrium problems checked at their solutions from outside
the assembly.

* **Jacobians** of both problems against central differences at converged states of both isometric tasks
  and of the passive path and laxity tests at several angles, at isometric states with a patellar facet
  (or both) lifted off, each with two step sizes. Measured (worst over all rows, |J - FD| / max |FD row|):
  isometric 2.7e-7 (h = 1e-6, maximum flexion at 0 deg, a complementarity row with lambda = 1.2 N:
  truncation) and 7e-8 (h = 1e-7; the inner solvers' tolerances are the floor), tolerance 1e-6;
  passive 1.5e-7 (h = 1e-6) and 1.7e-9 (h = 1e-7, 1e-8), tolerance 1e-6 at h = 1e-6 and 1e-8 below.
* **Force and moment balance** of tibia and patella rebuilt here from the element forces: contact forces at
  their points, every path (ligaments, muscles, patellar stabilizers) by its tension along the straight
  segments where it passes from one body (or a body's wrap surface) to another, gravity at the centre of
  mass, the pad, the patellar ligament and the rig's loads. The sums balance to the solvers' tolerances
  (forces 1e-6 N, moments about the joint axes 1e-7 N m); the passive problem's flexion moment, held by the
  rig, equals the reported ``flexion_moment_Nm``, and the isometric torque is the gravity-corrected pad moment.
  Measured: isometric forces 2e-7 N, moments 2.2e-9 N m; passive 9.9e-7 N, 3.9e-8 N m (the solvers stop
  once within tolerance). The rebuilt generalized forces equal the solver's residual to 1e-10 (measured
  7e-12 isometric, 2.5e-12 passive).
* **Enforced constraints recomputed from the geometry**: |x_tuberosity - x_apex| = the patellar ligament's
  length (1e-9 m; measured 5e-13 m), and each facet's gap by a dense search of the groove (the
  fourth-order polynomial rebuilt here from the file) for its least height over the facet's quadratic
  graph: >= 0 everywhere and ~0 (1e-9 m; measured 7e-11 m) where the facet carries force, equal to the
  solver's gap to 1e-10 m (measured 1.3e-12 m) at the solver's contact point (1e-8 m; measured 4e-10 m).
"""

import math
import tomllib

import numpy as np
import pytest
from scipy.optimize import minimize

from knee3d.equilibrium import FREE, SEATED_GRAVITY, PassiveKnee
from knee3d.experiments.isometric import isometric_sweep
from knee3d.experiments.passive import PassiveConditions, laxity, passive_path
from knee3d.isometric import IsometricKnee, IsometricTask
from knee3d.muscle_parameters import load_muscle_set
from knee3d.parameters import default_parameter_path, load_parameters
from knee3d.patellofemoral import default_patellofemoral_path, load_patellofemoral

ANGLES = (0.0, 30.0, 60.0, 90.0)
FORCE_TOL, MOMENT_TOL, LENGTH_TOL = 1e-6, 1e-7, 1e-9  # the solvers' tolerances (N, N m, m)
G = 9.80665
RAW_KNEE = tomllib.loads(default_parameter_path().read_text())
RAW_PF = tomllib.loads(default_patellofemoral_path().read_text())


# ------------------------------------------------------------------------------------------------
# solved states (each sweep solved once)

@pytest.fixture(scope="module")
def iso_knee():
    return IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())


@pytest.fixture(scope="module")
def iso_results(iso_knee):
    out = {}
    for task in ("extension", "flexion"):
        sw = isometric_sweep(iso_knee, IsometricTask(task), ANGLES)
        for a, r in zip(ANGLES, sw.results):
            assert r.converged and not r.patella_unloaded, (task, a, r.message)
            out[(task, a)] = r
    return out


@pytest.fixture(scope="module")
def passive_knee():
    return PassiveKnee(load_parameters())


# (test, load, gravity): the passive path and laxity tests, some with the shank's weight (seated)
PASSIVE_CASES = [("path", None, False), ("anterior", 100.0, False), ("posterior", 100.0, True),
                 ("varus", 10.0, True), ("internal", 5.0, True), ("external", 5.0, False)]


@pytest.fixture(scope="module")
def passive_results(passive_knee):
    """{(case, angle): (result, gravity)}: the passive path (20 N preload) and laxity tests, some with gravity."""
    out = {}
    for name, load, gravity in PASSIVE_CASES:
        cond = PassiveConditions(gravity=gravity)
        if name == "path":
            res = passive_path(passive_knee, ANGLES, cond).results
            angles = ANGLES
        else:
            angles = (30.0, 60.0)
            res = laxity(passive_knee, name, load, angles, cond).loaded
        for a, r in zip(angles, res):
            assert r.converged, (name, a, r.message)
            out[(name, a)] = (r, cond.gravity_vector)
    return out


ISO_KEYS = [(t, a) for t in ("extension", "flexion") for a in ANGLES]
PASSIVE_KEYS = [("path", a) for a in ANGLES] + [(n, a) for n, *_ in PASSIVE_CASES[1:] for a in (30.0, 60.0)]


def _ids(keys):
    return [f"{k[0]}-{k[1]:g}" for k in keys]


# ------------------------------------------------------------------------------------------------
# Jacobians against central differences

def _data(knee):
    """One scratch/warm-start object for a run of evaluations where the knee has one (the model/data
    split of issue 11: without it every call would build a fresh one and cold-start each inner solver,
    ~100x slower); nothing before the split, where the knee kept its own warm starts."""
    return {"data": knee.create_data()} if hasattr(knee, "create_data") else {}


def _fd_error(fun, z, J, h):
    """max over rows of |J - FD| / max |FD row| (central differences, step h)."""
    cols = []
    for j in range(z.size):
        e = np.zeros_like(z)
        e[j] = h
        cols.append((fun(z + e) - fun(z - e)) / (2 * h))
    fd = np.stack(cols, axis=1)
    return float((np.abs(J - fd) / np.maximum(np.abs(fd).max(axis=1, keepdims=True), 1e-300)).max())


def _lifted(iso_knee, r, which):
    """The solved state with the patella moved 1 mm away from the groove and the facet forces zeroed:
    ``both`` along minus the mean facet normal (both facets open), ``medial``/``lateral`` along minus
    that facet's normal made perpendicular to the other's (that facet opens, the other keeps its gap
    and its force)."""
    z = r.z.copy()
    n = r.state.patellofemoral.normals
    if which == "both":
        d = n.sum(axis=0)
        z[11:13] = 0.0
    else:
        i = 0 if which == "medial" else 1
        d = n[i] - (n[i] @ n[1 - i]) * n[1 - i]
        z[11 + i] = 0.0
    z[5:8] -= 1e-3 * d / np.linalg.norm(d)
    if which != "both":  # the kept facet back on the groove (its gap moved at second order): gap -> 0
        keep = 1 - i
        kw = _data(iso_knee)
        for _ in range(4):
            pf = iso_knee.evaluate(z, r.flexion_rad, r.state.activation, derivatives=False, details=True, **kw)[2]
            gap = pf.patellofemoral.gap[keep]
            z[5:8] += gap * pf.patellofemoral.normals[keep]  # the gap falls by n . (patella's displacement)
        assert abs(gap) < 1e-12
    return z


@pytest.mark.parametrize("lift", [None, "both", "medial", "lateral"])
@pytest.mark.parametrize("key", ISO_KEYS, ids=_ids(ISO_KEYS))
def test_isometric_jacobian_matches_central_differences(iso_knee, iso_results, key, lift):
    r = iso_results[key]
    phi, act = r.flexion_rad, r.state.activation
    z = r.z if lift is None else _lifted(iso_knee, r, lift)
    kw = _data(iso_knee)
    _, J, st = iso_knee.evaluate(z, phi, act, details=True, **kw)
    if lift is not None:  # the lifted facets are open (the lift-off branch of the complementarity rows)
        gaps = st.patellofemoral.gap
        opened = [0, 1] if lift == "both" else [("medial", "lateral").index(lift)]
        assert np.all(gaps[opened] > 2e-4), gaps
    fun = lambda y: iso_knee.evaluate(y, phi, act, derivatives=False, **kw)[0]  # noqa: E731
    for h in (1e-6, 1e-7):
        err = _fd_error(fun, z, J, h)
        assert err <= 1e-6, (key, lift, h, err)


@pytest.mark.parametrize("key", PASSIVE_KEYS, ids=_ids(PASSIVE_KEYS))
def test_passive_jacobian_matches_central_differences(passive_knee, passive_results, key):
    r, gravity = passive_results[key]
    x, phi = r.q[FREE], r.flexion_rad
    kw = _data(passive_knee)
    _, J, _ = passive_knee.residual(x, phi, r.load, gravity, **kw)
    fun = lambda y: passive_knee.residual(y, phi, r.load, gravity, derivatives=False, **kw)[0]  # noqa: E731
    for h, tol in ((1e-6, 1e-6), (1e-7, 1e-8), (1e-8, 1e-8)):
        err = _fd_error(fun, x, J, h)
        assert err <= tol, (key, h, err)


# ------------------------------------------------------------------------------------------------
# force and moment balance rebuilt from the element forces

class Wrenches:
    """World force and moment about F's origin per body."""

    def __init__(self):
        self.f = {b: np.zeros(3) for b in ("femur", "tibia", "patella")}
        self.m = {b: np.zeros(3) for b in ("femur", "tibia", "patella")}

    def force(self, body, x, f):
        self.f[body] = self.f[body] + f
        self.m[body] = self.m[body] + np.cross(x, f)

    def couple(self, body, m):
        self.m[body] = self.m[body] + m


def _path_bodies(points, wraps, wrap_body, n_world):
    """Body of every world point of a path: its fixed points, and wrap points (between segment s's ends)
    on the wrap object's body. At most one wrap per path in the packaged data."""
    bodies = [p.body for p in points]
    extra = n_world - len(bodies)
    if extra == 0:
        return bodies
    assert len(wraps) == 1, "a path with several wraps (extend this helper)"
    s = wraps[0].segment
    return bodies[:s + 1] + [wrap_body[wraps[0].object]] * extra + bodies[s + 1:]


def add_path(W, tension, world, bodies, kin):
    """A path's tension on the bodies: along each straight segment between two different bodies (a
    body's wrap surface belongs to that body: the arc over it is internal), T toward the other end."""
    assert len(world) == len(bodies)
    for k in range(len(world) - 1):
        a, b = bodies[k], bodies[k + 1]
        if a == b:
            continue
        u = (world[k + 1] - world[k]) / np.linalg.norm(world[k + 1] - world[k])
        W.force(a, world[k], tension * u)
        W.force(b, world[k + 1], -tension * u)


def _check_fixed_points(points, world, bodies, kin):
    """The path's own fixed points sit, in order and on their bodies, where the body transforms put them
    (so the points the wrench is built from are the model's)."""
    k = 0
    for p in points:
        while bodies[k] != p.body or not np.allclose(world[k], _to_world(kin, p.body, p.location), rtol=0, atol=1e-12):
            k += 1
            assert k < len(world), f"fixed point {p.name} not on its path"
        k += 1


def _to_world(kin, body, x):
    if body == "femur":
        return np.asarray(x, float)
    b = getattr(kin, body)
    return b.rotation @ np.asarray(x, float) + b.translation


def _ligament_paths(params):
    """(PathPoint-like records, wraps) per bundle, from the knee parameters (femur -> tibia)."""
    from knee3d.path_parameters import PathPoint, WrapAssignment
    out = []
    for lig in params.ligaments:
        pts = (PathPoint(f"{lig.name}-femur", "femur", tuple(lig.femur_point_m)),
               PathPoint(f"{lig.name}-tibia", "tibia", tuple(lig.tibia_point_m)))
        out.append((pts, (WrapAssignment(lig.wrap, 0),) if lig.wrap else ()))
    return out


def add_ligaments(W, params, lig_state, kin):
    wrap_body = {w.name: w.body for w in params.wrap_objects}
    for i, (pts, wraps) in enumerate(_ligament_paths(params)):
        world = np.asarray(lig_state.path.points[i])
        assert (len(world) > 2) == bool(lig_state.path.wrap_active[i])
        bodies = _path_bodies(pts, wraps, wrap_body, len(world))
        _check_fixed_points(pts, world, bodies, kin)
        add_path(W, lig_state.tensions[i], world, bodies, kin)


def _joint_axes(body_state, angle):
    """The Grood-Suntay axes of a 6-DOF clinical joint (docs/model.md): flexion -z_F, the floating axis
    Rz(-angle) x_F, the body's long axis y."""
    return np.array([[0.0, 0.0, -1.0], [math.cos(angle), -math.sin(angle), 0.0], body_state.rotation[:, 1]])


def _shank(kin):
    mass = RAW_KNEE["shank"]["mass_kg"]
    com = kin.tibia.rotation @ np.array(RAW_KNEE["shank"]["com_m"]) + kin.tibia.translation
    return com, mass * np.array([-G, 0.0, 0.0])  # seated: gravity along -x_F


def _balance(W, body, body_state, angle):
    """(world force, moments about the body origin along its joint axes)."""
    F = W.f[body]
    M_origin = W.m[body] - np.cross(body_state.translation, F)
    return F, _joint_axes(body_state, angle) @ M_origin


@pytest.mark.parametrize("key", PASSIVE_KEYS, ids=_ids(PASSIVE_KEYS))
def test_passive_tibia_balances_except_the_rigs_flexion_moment(passive_knee, passive_results, key):
    r, gravity = passive_results[key]
    st = r.state
    kin = passive_knee.kinematics.compute(r.q)
    tib = kin.tibia
    W = Wrenches()
    con = st.contact
    for i in range(2):
        W.force("tibia", con.tibia_points[i], con.forces_on_tibia[i])
    add_ligaments(W, passive_knee.params, st.ligaments, kin)
    # the rig's load at the tibial origin (model.md section 5)
    phi = r.flexion_rad
    e_float, y_t = np.array([math.cos(phi), -math.sin(phi), 0.0]), tib.rotation[:, 1]
    load = r.load
    W.force("tibia", tib.translation, load.anterior_force_N * e_float + load.compression_N * y_t)
    W.couple("tibia", load.varus_moment_Nm * e_float + load.internal_moment_Nm * y_t)
    if gravity is not None:
        np.testing.assert_array_equal(gravity, SEATED_GRAVITY)
        W.force("tibia", *_shank(kin))
    F, M = _balance(W, "tibia", tib, phi)
    assert np.all(np.abs(F) <= FORCE_TOL), F
    assert np.all(np.abs(M[1:]) <= MOMENT_TOL), M
    # the flexion moment is the rig's: the reported reaction, and a load the knee really carries
    assert M[0] == pytest.approx(r.flexion_moment_Nm, rel=1e-9, abs=1e-10)
    # rebuilt generalized forces = the solver's residual (and its flexion entry)
    tau = tib.jacobian[:, :6].T @ np.concatenate([W.f["tibia"], W.m["tibia"]])
    np.testing.assert_allclose(tau[FREE], r.residual, rtol=0, atol=1e-10)
    assert con.force.sum() > 15.0  # the preload passes through the contacts


@pytest.mark.parametrize("key", ISO_KEYS, ids=_ids(ISO_KEYS))
def test_isometric_tibia_and_patella_balance(iso_knee, iso_results, key):
    r = iso_results[key]
    st = r.state
    z = r.z
    kin = iso_knee.kinematics.compute(r.q)
    tib, pat = kin.tibia, kin.patella
    W = Wrenches()
    con = st.contact
    for i in range(2):
        W.force("tibia", con.femur_points[i], con.forces_on_tibia[i])
    add_ligaments(W, iso_knee.params, st.ligaments, kin)
    # patellar stabilizers: straight, femur -> patella
    for i, s in enumerate(RAW_PF["stabilizers"].values()):
        world = np.asarray(st.stabilizers.path.points[i])
        np.testing.assert_allclose(world[0], s["femur_point_m"], atol=1e-14)
        np.testing.assert_allclose(world[-1], _to_world(kin, "patella", s["patella_point_m"]), atol=1e-14)
        add_path(W, st.stabilizers.tensions[i], world, ["femur", "patella"], kin)
    # muscles along their (wrapped) paths, tension = the Hill tendon force
    ev = iso_knee.paths.evaluate(kin, second_order=False)
    np.testing.assert_allclose(ev.length, st.muscle_lengths, rtol=0, atol=1e-12)
    ms = iso_knee.muscle_set
    wrap_body = {w.name: w.body for w in ms.wrap_objects}
    for i, m in enumerate(ms.muscles):
        world = np.asarray(ev.points[i])
        bodies = _path_bodies(m.points, m.wraps, wrap_body, len(world))
        _check_fixed_points(m.points, world, bodies, kin)
        add_path(W, st.muscle_forces[i], world, bodies, kin)
    # patellar ligament: tension z[13] between the tuberosity (tibia) and the apex (patella)
    pl = RAW_PF["patellar_ligament"]
    xt, xa = _to_world(kin, "tibia", pl["tibia_point_m"]), _to_world(kin, "patella", pl["patella_point_m"])
    u = (xa - xt) / np.linalg.norm(xa - xt)
    W.force("tibia", xt, z[13] * u)
    W.force("patella", xa, -z[13] * u)
    # patellofemoral contacts: lambda_i on the patella along -n_i (n: patella -> femur) at the groove point
    pf = st.patellofemoral
    for i in range(2):
        W.force("patella", pf.groove_points[i], -z[11 + i] * pf.normals[i])
    # gravity and the pad: perpendicular to the shank in the sagittal plane, pad_distance below the origin
    com, f_grav = _shank(kin)
    W.force("tibia", com, f_grav)
    y_t = tib.rotation[:, 1]
    e_pad = np.cross(y_t, [0.0, 0.0, 1.0])
    e_pad /= np.linalg.norm(e_pad)
    x_pad = tib.rotation @ np.array([0.0, -iso_knee.pad_distance_m, 0.0]) + tib.translation
    W.force("tibia", x_pad, z[14] * e_pad)

    for body, bs, angle in (("tibia", tib, r.flexion_rad), ("patella", pat, r.q[9])):
        F, M = _balance(W, body, bs, angle)
        assert np.all(np.abs(F) <= FORCE_TOL), (body, F)
        assert np.all(np.abs(M) <= MOMENT_TOL), (body, M)
    # rebuilt generalized forces = the solver's residual rows of tibia and patella
    tau_t = tib.jacobian[:, :6].T @ np.concatenate([W.f["tibia"], W.m["tibia"]])
    tau_p = pat.jacobian[:, 6:].T @ np.concatenate([W.f["patella"], W.m["patella"]])
    np.testing.assert_allclose(tau_t, r.residual[0:6], rtol=0, atol=1e-10)  # tibia: all six, flexion (the pad) too
    np.testing.assert_allclose(tau_p, r.residual[6:12], rtol=0, atol=1e-10)
    # the dynamometer's torque: the pad's and the weight's moment about the flexion axis, in the task's sense
    sign = 1.0 if key[0] == "extension" else -1.0
    flex_axis = np.array([0.0, 0.0, -1.0])
    arm = lambda x, f: flex_axis @ np.cross(x - tib.translation, f)  # noqa: E731
    assert r.torque_Nm == pytest.approx(sign * (arm(x_pad, z[14] * e_pad) + arm(com, f_grav)), rel=1e-10)
    assert r.torque_Nm > 20.0
    # the loads are real: the balance is not between zeros
    assert st.muscle_forces.sum() > 1000.0 and z[13] > 10.0 and con.force.sum() > 500.0


# ------------------------------------------------------------------------------------------------
# the enforced constraints recomputed from the geometry

# P4 terms (i, j) of s^i w^j in file order: by total degree d = 0..4, then i = d..0 (patellofemoral.toml)
EXPONENTS = [(i, d - i) for d in range(5) for i in range(d, -1, -1)]


def groove_point(portion, theta, z):
    """x(theta, z) = (x_c + P4 cos theta, y_c - P4 sin theta, z) in F, P4 rebuilt from the file."""
    g = RAW_PF["groove"]
    t = g[portion]
    xc, yc = g["axis_point_m"]
    s = (np.asarray(theta) - t["theta_center_rad"]) / t["theta_scale_rad"]
    w = (np.asarray(z) - t["z_center_m"]) / t["z_scale_m"]
    P = sum(c * s ** i * w ** j for c, (i, j) in zip(t["coefficients_m"], EXPONENTS))
    return np.stack([xc + P * np.cos(theta), yc - P * np.sin(theta), np.broadcast_to(z, np.shape(P))], axis=-1)


def facet_height(facet, R, t, X):
    """Height of world points X over the facet's graph y(u, v) = p + u e_u + v e_v + h n0 (in P,
    h = -(k_uu u^2 + 2 k_uv u v + k_vv v^2)/2): positive outside the patella, toward the femur."""
    f = RAW_PF["facets"][facet]
    n0, eu = np.array(f["normal"]), np.array(f["u_axis"])
    ev = np.cross(n0, eu)
    d = (np.asarray(X) - t) @ R - np.array(f["point_m"])  # in P
    u, v = d @ eu, d @ ev
    kuu, kuv, kvv = f["curvatures_per_m"]
    return d @ n0 + 0.5 * (kuu * u * u + 2 * kuv * u * v + kvv * v * v)


def least_height(facet, R, t, n=(241, 121)):
    """Least height of the facet's groove portion over the facet: dense samples of the fitted domain
    (theta range, z within the support per theta bin), then Nelder-Mead from the lowest sample."""
    g = RAW_PF["groove"][facet]
    th = np.linspace(*g["theta_range_rad"], n[0])
    zz = np.linspace(*g["z_range_m"], n[1])
    T, Z = np.meshgrid(th, zz, indexing="ij")
    lo = np.interp(T, g["support_theta_rad"], g["support_z_min_m"])
    hi = np.interp(T, g["support_theta_rad"], g["support_z_max_m"])
    keep = (Z >= lo) & (Z <= hi)
    H = facet_height(facet, R, t, groove_point(facet, T[keep], Z[keep]))
    k = int(np.argmin(H))
    scale = 0.03  # m per rad of theta: both unknowns in metres
    fun = lambda p: float(facet_height(facet, R, t, groove_point(facet, p[0] / scale, p[1])))  # noqa: E731
    res = minimize(fun, [T[keep][k] * scale, Z[keep][k]], method="Nelder-Mead",
                   options={"xatol": 1e-10, "fatol": 1e-15, "maxiter": 4000})
    return res.fun, groove_point(facet, res.x[0] / scale, res.x[1]), float(H.min())


@pytest.mark.parametrize("key", ISO_KEYS, ids=_ids(ISO_KEYS))
def test_isometric_constraints_hold_in_the_geometry(iso_knee, iso_results, key):
    r = iso_results[key]
    kin = iso_knee.kinematics.compute(r.q)
    pl = RAW_PF["patellar_ligament"]
    # the ligament's length: the distance between the mean attachments at q = 0 with the patella at the
    # source model's default pf_r translation (0.053, 0.005, 0.004) m (patellofemoral.toml)
    L_zero = np.linalg.norm(np.subtract(pl["tibia_point_m"], np.add(pl["patella_point_m"], [0.053, 0.005, 0.004])))
    assert pl["length_zero_pose_m"] == pytest.approx(L_zero, abs=1e-12)
    assert iso_knee.pl_length == pytest.approx(L_zero, abs=1e-12)
    L = np.linalg.norm(_to_world(kin, "tibia", pl["tibia_point_m"]) - _to_world(kin, "patella", pl["patella_point_m"]))
    assert abs(L - L_zero) <= LENGTH_TOL, (L, L_zero)
    # facet gaps: no penetration anywhere, touching where the facet carries force
    pf = r.state.patellofemoral
    R, t = kin.patella.rotation, kin.patella.translation
    for i, facet in enumerate(("medial", "lateral")):
        h_min, x_min, h_sample = least_height(facet, R, t)
        assert h_min <= h_sample + 1e-15
        assert h_min >= -LENGTH_TOL, (facet, h_min)
        assert h_min == pytest.approx(pf.gap[i], abs=1e-10)  # the solver's own gap (measured 1.3e-12)
        if r.state.pf_force[i] > 0:
            assert abs(h_min) <= LENGTH_TOL, (facet, h_min)
            np.testing.assert_allclose(x_min, pf.groove_points[i], atol=1e-8)  # the contact point (measured 4e-10 m)
    assert np.all(r.state.pf_force > 0)
