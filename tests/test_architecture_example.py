"""The worked example of docs/architecture.md, run as written: a toy element (a linear spring from
the femur to the tibia) and two toy problems on it, built without touching any knee3d module.
Its physics is tested as physics: tau = -dU/dq, the exact derivative against finite differences,
and the solved equilibria against their closed forms."""

import numpy as np
import pytest

from knee3d.elements import Gravity
from knee3d.kinematics import KneeKinematics, wrench_generalized_force
from knee3d.model import ForceElement, KneeModel
from knee3d.problems import Block, EquilibriumProblem, Evaluation, Problem, SolverOptions, Status, newton

from conftest import central_difference


# --- the element (docs/architecture.md, "Adding an element") ---------------------------------
class LinearSpring(ForceElement):
    """A linear spring from a femoral point to a tibial point: T = k (L - L0),
    U = k (L - L0)^2 / 2; on the tibia the force -T u at its attachment, u = (x - p)/L."""

    def __init__(self, name, femur_point_m, tibia_point_m, stiffness_N_per_m, rest_length_m):
        self.name = name
        self.p = np.asarray(femur_point_m, float)
        self.b = np.asarray(tibia_point_m, float)
        self.k = float(stiffness_N_per_m)
        self.L0 = float(rest_length_m)

    def add(self, kin, inputs, workspace, acc, derivatives):
        tib = kin.tibia
        x = tib.rotation @ self.b + tib.translation
        d = x - self.p
        L = float(np.linalg.norm(d))
        u = d / L
        T = self.k * (L - self.L0)
        f = -T * u
        df = None
        if derivatives:
            dx = tib.jacobian[:3] + np.cross(tib.jacobian[3:].T, x).T  # (3, nq): v + w x x
            du = (np.eye(3) - np.outer(u, u)) @ dx / L
            df = -(self.k * np.outer(u, u @ dx) + T * du)
        tau, dtau = wrench_generalized_force(tib, x[None], f[None], None if df is None else df[None])
        acc.tau += tau
        if derivatives:
            acc.dtau_dq += dtau
        return {"length_m": L, "tension_N": T, "energy_J": 0.5 * self.k * (L - self.L0) ** 2}

    def columns(self, ev):
        return {f"{self.name}_N": ev["tension_N"]}


# --- a model with it ---------------------------------------------------------------------------
MASS, COM = 3.0, (0.0, -0.2, 0.0)
P, B, K, L0 = (0.0, 0.1, 0.0), (0.0, 0.0, 0.0), 2000.0, 0.1  # the spring hangs the tibia from above
GRAVITY = np.array([0.0, -9.81, 0.0])


@pytest.fixture(scope="module")
def model():
    kin = KneeKinematics(MASS, COM)
    return KneeModel(kin, [LinearSpring("spring", P, B, K, L0), Gravity("gravity", kin, "tibia", GRAVITY)])


def test_spring_force_is_minus_energy_gradient_and_derivative_exact(model, rng):
    data = model.create_data()
    spring = model.element("spring")
    for _ in range(5):
        q = np.zeros(12)
        q[:3] = rng.normal(size=3) * 0.01
        q[3:6] = rng.normal(size=3) * 0.3
        _, acc = model.assemble(data, q, inputs={"gravity": None})

        def energy(y):
            _, a = model.assemble(data, y, inputs={"gravity": None}, derivatives=False)
            return a.evaluations["spring"]["energy_J"]

        def tau(y):
            return model.assemble(data, y, inputs={"gravity": None}, derivatives=False)[1].tau

        np.testing.assert_allclose(acc.tau, -central_difference(energy, q, 1e-7), atol=1e-6)
        np.testing.assert_allclose(acc.dtau_dq, central_difference(tau, q, 1e-7), atol=1e-5)
        assert acc.evaluations["spring"]["tension_N"] == pytest.approx(
            spring.k * (acc.evaluations["spring"]["length_m"] - spring.L0))


# --- problem 1: an EquilibriumProblem on the new model --------------------------------------------
def test_hanging_shank_equilibrium_matches_closed_form(model):
    """Tibia free to translate (rotations held at 0), hung from the spring under gravity: the
    spring stretches by m g / k along gravity."""
    problem = EquilibriumProblem(model, free=("tibia_anterior", "tibia_proximal", "tibia_lateral"))
    sol = newton(problem, model.create_data(), np.zeros(3))
    assert sol.status == Status.CONVERGED
    np.testing.assert_allclose(sol.z, GRAVITY * MASS / K, atol=1e-9)
    assert sol.outputs()["spring_N"] == pytest.approx(MASS * 9.81, rel=1e-9)
    assert np.abs(sol.residuals()["tibia_force"]).max() <= 1e-6


# --- problem 2: a problem of its own (docs/architecture.md, "Adding a problem") -------------------
class SpringTensionProblem(Problem):
    """Find the proximal translation of the tibia (everything else at 0, no gravity) at which the
    spring carries ``target_N``: one unknown (m), one equation T - target = 0 (N)."""

    def __init__(self, model, target_N):
        self.model = model
        self.target_N = float(target_N)
        self.name = "spring tension"
        self.unknown_blocks = (Block("tibia_proximal", 0, 1, "m", "translation"),)
        self.equation_blocks = (Block("spring_tension", 0, 1, "N", "constraint", tolerance=1e-9),)
        self.index = model.coordinate("tibia_proximal")

    def q(self, z):
        q = np.zeros(self.model.nq)
        q[self.index] = z[0]
        return q

    def evaluate(self, data, z, derivatives=True):
        q = self.q(z)
        kin, acc = self.model.assemble(data, q, inputs={"gravity": None}, derivatives=derivatives)
        ev = acc.evaluations["spring"]
        r = np.array([ev["tension_N"] - self.target_N])
        # T = k (L - L0) and tau = -T dL/dq, so dT/dq = -k tau / T along the unknown (T != 0)
        J = np.array([[-self.model.element("spring").k * acc.tau[self.index] / ev["tension_N"]]]) if derivatives else None
        return Evaluation(z, q, None, kin, acc, r, J)


def test_own_problem_solved_by_the_same_newton(model):
    sol = newton(SpringTensionProblem(model, 50.0), model.create_data(), np.array([-0.01]), SolverOptions())
    assert sol.converged
    assert sol.z[0] == pytest.approx(-50.0 / K, rel=1e-9)  # L = L0 + 50/k: the tibia 25 mm down
    assert sol.unknowns()["tibia_proximal"][0] == pytest.approx(-50.0 / K, rel=1e-9)
