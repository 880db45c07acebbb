"""The compiled assembly (knee3d.chain, ``KneeModel.assemble_compiled``): the same sums as the
elements' methods, in one call, for every element; where a kernel cannot finish, the elements'
methods evaluate instead; Newton on compiled evaluations finds what it finds on the elements' ones."""

import numpy as np
import pytest

from knee3d import chain
from knee3d.elements import Gravity
from knee3d.equilibrium import SEATED_GRAVITY, PassiveKnee, TibialLoad
from knee3d.isometric import IsometricKnee, IsometricTask, solve_isometric
from knee3d.model import KneeModel
from knee3d.muscle_parameters import load_muscle_set
from knee3d.parameters import load_parameters
from knee3d.patellofemoral import load_patellofemoral
from knee3d.problems import EquilibriumProblem, SolverOptions, newton

FIELDS = ("tau", "dtau_dq", "unit_force", "constraint", "dconstraint_dq", "dconstraint_dmultiplier")


@pytest.fixture(scope="module")
def iknee():
    return IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())


@pytest.fixture(scope="module")
def solved(iknee):
    from knee3d.experiments.isometric import isometric_sweep
    return isometric_sweep(iknee, IsometricTask("extension"), [45.0]).results[0]


def _same(a, b, rtol=1e-12):
    """Every accumulator array equal to ``rtol`` of its largest entry, and at least of 1 (N, N m, N/m:
    at an equilibrium the generalized forces sum to ~0 from terms of hundreds of newtons). The kernels
    add in the same order; the only differences are the inner solvers' last bits."""
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        if y.size == 0:
            continue
        scale = max(np.abs(y).max(), 1.0)
        assert np.abs(x - y).max() <= rtol * scale, f


def _warm_pair(knee, problem, z):
    """Two data with the same warm starts (those of an evaluation at z)."""
    d1 = knee.create_data()
    problem.evaluate(d1, z, compiled=False)
    d2 = knee.create_data()
    d2.restore(d1.snapshot())
    return d1, d2


@pytest.mark.parametrize("derivatives", [True, False])
@pytest.mark.parametrize("shift", [0.0, 1e-3])
def test_isometric_assembly_equals_the_elements(iknee, solved, derivatives, shift):
    p = iknee.problem(solved.flexion_rad, solved.state.activation)
    z = solved.z + shift * np.linspace(-1, 1, 15) * np.r_[np.ones(11) * 1e-2, np.ones(4) * 10]
    d1, d2 = _warm_pair(iknee, p, solved.z)
    q, lam = p.q(z), p.multipliers(z)
    _, acc_c, status = iknee.model.assemble_compiled(d1, q, lam, p.inputs, derivatives)
    assert status == 0
    _, acc_p = iknee.model.assemble(d2, q, lam, p.inputs, derivatives)
    _same(acc_c, acc_p)
    # the warm starts the two leave behind agree as well
    s1, s2 = d1.snapshot(), d2.snapshot()
    for name in s1:
        if s1[name] is not None:
            for a, b in zip(s1[name], s2[name]):
                assert np.allclose(a, b, rtol=1e-10, atol=1e-12), name


@pytest.mark.parametrize("gravity", [None, SEATED_GRAVITY])
def test_passive_assembly_equals_the_elements(gravity):
    knee = PassiveKnee(load_parameters())
    m = knee.model
    q = np.zeros(m.nq)
    q[m.coordinate("tibia_flexion")] = np.radians(30.0)
    q[m.coordinate("tibia_proximal")] = -1e-3
    q[m.coordinate("tibia_anterior")] = 2e-3
    inputs = {"load": TibialLoad(anterior_force_N=40.0, compression_N=20.0, varus_moment_Nm=2.0,
                                 internal_moment_Nm=-1.5), "gravity": gravity}
    d1 = m.create_data()
    m.assemble(d1, q, None, inputs)
    d2 = m.create_data()
    d2.restore(d1.snapshot())
    lam = np.zeros(len(m.multiplier_names))
    for derivatives in (True, False):
        _, acc_c, status = m.assemble_compiled(d1, q, lam, inputs, derivatives)
        assert status == 0
        _, acc_p = m.assemble(d2, q, lam, inputs, derivatives)
        _same(acc_c, acc_p)


def test_a_kernel_that_cannot_finish_hands_over_to_the_elements(iknee, solved):
    """A new data has no warm start for the ellipsoid wraps: the paths' compiled solver leaves them to
    the restarts, so the kernel reports its element (counted from 1) and commits nothing; the
    problem's compiled evaluation then equals the elements' evaluation from the same cold start."""
    p = iknee.problem(solved.flexion_rad, solved.state.activation)
    q, lam = p.q(solved.z), p.multipliers(solved.z)
    cold = iknee.create_data()
    _, _, status = iknee.model.assemble_compiled(cold, q, lam, p.inputs, True)
    names = [el.name for el in iknee.model.elements]
    assert status >= 1 and names[status - 1] in ("muscles", "ligaments")
    ev_c = p.evaluate(iknee.create_data(), solved.z, outputs=False)
    ev_p = p.evaluate(iknee.create_data(), solved.z, compiled=False)
    assert not ev_p.compiled
    assert np.allclose(ev_c.r, ev_p.r, rtol=1e-12, atol=1e-12 * np.abs(ev_p.r).max())
    assert np.allclose(ev_c.J, ev_p.J, rtol=1e-12, atol=1e-12 * np.abs(ev_p.J).max())


def test_newton_on_compiled_evaluations_finds_the_same_solution(iknee, solved, monkeypatch):
    task = IsometricTask("extension")
    z0 = solved.z + np.r_[np.full(5, 2e-4), np.zeros(6), np.zeros(4)]
    a = solve_isometric(iknee, task, solved.flexion_rad, z0, data=iknee.create_data())
    monkeypatch.setattr(EquilibriumProblem, "solver_evaluate",
                        lambda self, data, z: self.evaluate(data, z, compiled=False))
    b = solve_isometric(iknee, task, solved.flexion_rad, z0, data=iknee.create_data())
    assert a.converged and b.converged
    assert a.iterations == b.iterations
    assert np.allclose(a.z, b.z, rtol=1e-9, atol=1e-12)
    assert a.torque_Nm == pytest.approx(b.torque_Nm, rel=1e-9)
    assert a.state is not None and a.state.muscle_forces.shape == (13,)  # outputs of the last point


def test_a_model_with_an_element_without_kernel_is_assembled_by_the_elements():
    knee = PassiveKnee(load_parameters())

    class Plain(Gravity):
        kernel = None

    m = KneeModel(knee.kinematics, [*(el for el in knee.model.elements if el.name != "gravity"),
                                    Plain("gravity", knee.kinematics, "tibia", SEATED_GRAVITY)])
    assert m.compiled is None
    p = EquilibriumProblem(m, [n for n in m.coordinate_names if n.startswith("tibia") and n != "tibia_flexion"],
                           {"tibia_flexion": np.radians(20.0)})
    sol = newton(p, m.create_data(), np.zeros(p.n_unknowns), SolverOptions())
    assert sol.converged and not sol.evaluation.compiled


def test_generated_assembly_is_named_by_its_kernels():
    a = chain.source([("knee3d.elements", "pad_kernel")], [(0, 0)])
    b = chain.source([("knee3d.elements", "pad_kernel"), ("knee3d.elements", "gravity_kernel")], [(0, 0), (1, 0)])
    assert "k0(p0, x0" in a and "k1(p1, x1, q, bodies, lam, acc, 1, 0" in b
    assert "return 2" in b and "return 2" not in a


def test_another_model_evaluated_with_this_data_uses_its_own_parameters(iknee, solved):
    """A perturbed copy (stronger muscles) may evaluate with the data of the knee it was copied from
    (its warm starts): the compiled assembly then reads the copy's constants, not the data's model's."""
    import dataclasses
    ms = iknee.muscle_set
    strong = iknee.with_muscles(dataclasses.replace(ms, muscles=tuple(
        dataclasses.replace(m, max_isometric_force=1.3 * m.max_isometric_force) for m in ms.muscles)))
    act = solved.state.activation
    p, p_strong = iknee.problem(solved.flexion_rad, act), strong.problem(solved.flexion_rad, act)
    data = iknee.create_data()
    p.evaluate(data, solved.z, outputs=False)  # binds the kernels to this knee
    ev_c = p_strong.evaluate(data, solved.z, outputs=False)
    assert ev_c.compiled
    ev_p = p_strong.evaluate(data, solved.z, compiled=False)
    assert np.abs(ev_c.r - ev_p.r).max() <= 1e-9 * np.abs(ev_p.r).max()
    assert np.abs(ev_c.r - p.evaluate(data, solved.z, compiled=False).r).max() > 1.0  # (1.3 x the muscle forces: not the same knee)



def _same_columns(a, b, rtol=1e-10):
    assert a.keys() == b.keys()
    for k in a:
        x, y = float(a[k]), float(b[k])
        if np.isnan(y):
            assert np.isnan(x), k
        else:
            assert abs(x - y) <= rtol * max(abs(y), 1.0), (k, x, y)


@pytest.mark.parametrize("derivatives", [True, False])
def test_outputs_from_the_kernels_equal_the_elements_outputs(iknee, solved, derivatives):
    """Every element's evaluation built from its kernel's outputs gives the model's columns (the CSV's
    values) and the named isometric state the elements' methods give, at the same warm starts."""
    p = iknee.problem(solved.flexion_rad, solved.state.activation)
    d1, d2 = _warm_pair(iknee, p, solved.z)
    ev_c = p.evaluate(d1, solved.z, derivatives, compiled=True)
    ev_p = p.evaluate(d2, solved.z, derivatives, compiled=False)
    assert not ev_c.compiled and iknee.model.compiled_outputs
    _same_columns(iknee.model.columns(ev_c.evaluations), iknee.model.columns(ev_p.evaluations))
    sc, sp = iknee.state(ev_c), iknee.state(ev_p)
    assert iknee.torque_of(sc, IsometricTask("extension")) == pytest.approx(
        iknee.torque_of(sp, IsometricTask("extension")), rel=1e-12)
    assert np.allclose(sc.generalized_force, sp.generalized_force, rtol=1e-12, atol=1e-9)
    for a, b in zip(sc.ligaments.path.points, sp.ligaments.path.points):  # (the viewer's polylines)
        assert np.allclose(a, b, rtol=1e-12, atol=1e-15)
    if derivatives:
        assert np.allclose(sc.patellofemoral.d2gap_dq2, sp.patellofemoral.d2gap_dq2, rtol=1e-10, atol=1e-9)


def test_passive_outputs_from_the_kernels_equal_the_elements_outputs():
    knee = PassiveKnee(load_parameters())
    m = knee.model
    load = TibialLoad(anterior_force_N=30.0, compression_N=20.0, internal_moment_Nm=1.0)
    p = knee.problem(np.radians(30.0), load, SEATED_GRAVITY)
    x = knee.seated_guess(np.radians(30.0))
    d1 = m.create_data()
    p.evaluate(d1, x, compiled=False)
    d2 = m.create_data()
    d2.restore(d1.snapshot())
    ev_c, ev_p = p.evaluate(d1, x, compiled=True), p.evaluate(d2, x, compiled=False)
    _same_columns(m.columns(ev_c.evaluations), m.columns(ev_p.evaluations))
    for name in ("gravity", "rig_load"):
        a, b = ev_c.evaluations[name], ev_p.evaluations[name]
        assert np.allclose(a.generalized_force, b.generalized_force, rtol=1e-12, atol=1e-12)
        assert np.allclose(a.point, b.point) and np.allclose(a.force, b.force)


def test_newton_takes_the_outputs_of_its_last_evaluation(iknee, solved, monkeypatch):
    """A warm solve is one compiled Newton call; the outputs come from the kernels' buffers of its last
    evaluation: nothing is evaluated after convergence (neither the elements' methods nor the compiled
    assembly are called at all)."""
    from knee3d.model import KneeModel
    data = iknee.create_data()
    task = IsometricTask("extension")
    solve_isometric(iknee, task, solved.flexion_rad, solved.z, data=data)
    calls = {"newton": 0}
    real = EquilibriumProblem.compiled_newton

    def counting(self, *a, **k):
        calls["newton"] += 1
        return real(self, *a, **k)

    def forbidden(self, *a, **k):
        raise AssertionError("evaluated outside the compiled Newton")

    monkeypatch.setattr(EquilibriumProblem, "compiled_newton", counting)
    monkeypatch.setattr(KneeModel, "assemble_compiled", forbidden)
    monkeypatch.setattr(KneeModel, "assemble", forbidden)
    z0 = solved.z + np.r_[np.full(5, 1e-4), np.zeros(10)]
    res = solve_isometric(iknee, task, solved.flexion_rad, z0, data=data, activation=solved.state.activation)
    assert res.converged and res.state is not None and res.iterations >= 2
    assert calls["newton"] == 1
    ref = iknee.problem(solved.flexion_rad, solved.state.activation)
    monkeypatch.undo()
    ev = ref.evaluate(data, res.z, compiled=False)  # (the warm starts are those of the solution)
    _same_columns(iknee.model.columns(res.state.evaluations), iknee.model.columns(ev.evaluations), rtol=1e-9)


# ----------------------------------------------------------------------------------------------
# Newton compiled together with the assembly

def test_compiled_kinematics_equal_pinocchio():
    from knee3d.kinematics import BODIES, body_columns_table, clinical_bodies_into
    kin = PassiveKnee(load_parameters()).kinematics
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.normal(size=12) * np.r_[0.02, 0.02, 0.02, 1.0, 0.3, 0.5, 0.02, 0.05, 0.02, 1.0, 0.3, 0.3]
        st = kin.compute(q, True, True).stacked()
        nb = len(BODIES)
        R, t, J, dJ = np.empty((nb, 3, 3)), np.empty((nb, 3)), np.empty((nb, 6, 12)), np.empty((nb, 6, 12, 12))
        clinical_bodies_into(q, R, t, J, dJ, body_columns_table(), True)
        for a, b in ((R, st.rotation), (t, st.translation), (J, st.jacobian), (dJ, st.jacobian_derivative)):
            assert np.abs(a - b).max() <= 1e-14


def _without_compiled_newton(monkeypatch):
    monkeypatch.setattr(EquilibriumProblem, "compiled_newton", lambda self, data, z, options: None)


@pytest.mark.parametrize("offset", [1e-4, 1e-3])
def test_compiled_newton_takes_the_steps_of_newton(iknee, solved, monkeypatch, offset):
    """The same iterations, step lengths and solution as :func:`newton`'s own loop on the compiled
    assembly, from a near and from a far start (same warm starts)."""
    p = iknee.problem(solved.flexion_rad, solved.state.activation)
    z0 = solved.z + np.r_[np.full(5, offset), np.zeros(6), np.zeros(4)]
    d1, d2 = _warm_pair(iknee, p, solved.z)
    a = newton(p, d1, z0)
    _without_compiled_newton(monkeypatch)
    b = newton(p, d2, z0)
    assert a.status == b.status == "converged"
    assert [(x.iteration, x.step_length, x.step_kind) for x in a.log] == \
        [(x.iteration, x.step_length, x.step_kind) for x in b.log]
    assert np.allclose([x.residual_norm for x in a.log], [x.residual_norm for x in b.log], rtol=1e-6, atol=1e-9)
    assert np.abs(a.z - b.z).max() <= 1e-9 * np.abs(b.z).max()
    assert a.condition == pytest.approx(b.condition, rel=1e-6)
    _same_columns(a.outputs(), b.outputs(), rtol=1e-8)


def test_compiled_newton_hands_a_cold_start_to_newton(iknee, solved, monkeypatch):
    """From new data the first compiled evaluation cannot finish (no wrap warm starts): Newton then
    runs on its own from the start, exactly as without a compiled Newton."""
    p = iknee.problem(solved.flexion_rad, solved.state.activation)
    assert p.compiled_newton(iknee.create_data(), solved.z, SolverOptions()) == (-1,)
    a = newton(p, iknee.create_data(), solved.z)
    _without_compiled_newton(monkeypatch)
    b = newton(p, iknee.create_data(), solved.z)
    assert a.converged and b.converged and a.iterations == b.iterations
    assert np.array_equal(a.z, b.z)


def test_compiled_newton_out_of_iterations_is_newton_out_of_iterations(iknee, solved, monkeypatch):
    p = iknee.problem(solved.flexion_rad, solved.state.activation)
    z0 = solved.z + np.r_[np.full(5, 2e-3), np.zeros(10)]
    d1, d2 = _warm_pair(iknee, p, solved.z)
    opts = SolverOptions(max_iterations=1)
    a = newton(p, d1, z0, opts)
    _without_compiled_newton(monkeypatch)
    b = newton(p, d2, z0, opts)
    assert a.status == b.status == "max_iterations" and a.iterations == b.iterations == 1
    assert np.abs(a.z - b.z).max() <= 1e-9 * np.abs(b.z).max()


def test_compiled_newton_on_the_passive_knee(monkeypatch):
    knee = PassiveKnee(load_parameters())
    load = TibialLoad(anterior_force_N=50.0, compression_N=20.0)
    p = knee.problem(np.radians(30.0), load, SEATED_GRAVITY)
    x0 = knee.seated_guess(np.radians(30.0))
    d1 = knee.model.create_data()
    p.evaluate(d1, x0, compiled=False)
    d2 = knee.model.create_data()
    d2.restore(d1.snapshot())
    a = newton(p, d1, x0)
    _without_compiled_newton(monkeypatch)
    b = newton(p, d2, x0)
    assert a.converged and b.converged and a.iterations == b.iterations
    assert np.abs(a.z - b.z).max() <= 1e-12


# ----------------------------------------------------------------------------------------------
# derivatives with respect to an input

def test_dtau_dactivation_equals_finite_differences(iknee, solved):
    """The muscles' d tau/d a (each muscle's force moves with its own activation, dF/da from the Hill
    equilibrium) against central differences of the assembled tau at fixed q; and the problem's
    dr/da and dz/da = -J^-1 dr/da against re-solved equilibria."""
    p = iknee.problem(solved.flexion_rad, solved.state.activation)
    data = iknee.create_data()
    ev = p.evaluate(data, solved.z, compiled=False)
    dtau = ev.acc.dtau_dinputs["activation"]
    a0 = np.asarray(solved.state.activation, float)
    h = 1e-6
    q, lam = p.q(solved.z), p.multipliers(solved.z)
    for m in (0, 4, 8, 12):
        ap, am = a0.copy(), a0.copy()
        ap[m] += h
        am[m] -= h
        tp = iknee.model.assemble(data, q, lam, {**p.inputs, "activation": ap}, False)[1].tau
        tm = iknee.model.assemble(data, q, lam, {**p.inputs, "activation": am}, False)[1].tau
        fd = (tp - tm) / (2 * h)
        assert np.allclose(dtau[:, m], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max() + 1e-9), m
    dr = p.dresidual_dinput(ev, "activation")
    assert dr.shape == (15, 13) and not dr[12:].any()
    # dz/da of the flexors' (passive) activation: the equilibrium moves as the implicit function says
    m = 8
    dz = -np.linalg.solve(ev.J, dr[:, m])
    zs = []
    for s in (1.0, -1.0):
        a = a0.copy()
        a[m] += s * 1e-4
        zs.append(solve_isometric(iknee, IsometricTask("extension"), solved.flexion_rad, solved.z, activation=a,
                                  data=iknee.create_data()).z)
    fd = (zs[0] - zs[1]) / 2e-4
    assert np.allclose(dz, fd, rtol=1e-4, atol=1e-4 * np.abs(fd).max())
    with pytest.raises(Exception, match="activation"):
        p.dresidual_dinput(p.evaluate(data, solved.z, outputs=False), "activation")


def test_generated_modules_are_keyed_to_this_checkout(monkeypatch, tmp_path):
    """The generated modules live beside numba's cache of the package (cleared with it), and their names
    change with the package's location and with any module's content or modification time: a checkout
    never loads machine code that embeds another checkout's (or an older compile's) kernels."""
    import os
    from pathlib import Path
    monkeypatch.delenv("KNEE3D_CACHE_DIR", raising=False)
    assert chain._cache_dir() == Path(chain.__file__).resolve().parent / "__pycache__" / "knee3d-chains"
    monkeypatch.setenv("KNEE3D_CACHE_DIR", str(tmp_path / "cache"))
    assert chain._cache_dir() == tmp_path / "cache" / "chains"
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "a.py").write_text("x = 1\n")
    monkeypatch.setattr(chain, "_PACKAGE", pkg)
    d0 = chain._source_digest()
    st = (pkg / "a.py").stat()
    os.utime(pkg / "a.py", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    d1 = chain._source_digest()
    other = tmp_path / "other"
    other.mkdir()
    (other / "a.py").write_text("x = 1\n")
    os.utime(other / "a.py", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    monkeypatch.setattr(chain, "_PACKAGE", other)
    d2 = chain._source_digest()
    assert len({d0, d1, d2}) == 3
