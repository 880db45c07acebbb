"""Deformable tibiofemoral contact (medial and lateral compartments).

Each compartment is a femoral surface S_a (implicit, fixed in F) against a tibial plateau plane
(moving with the tibia, world normal n pointing out of the tibia toward the femur).

**Contact conditions** (Kim 1998, eqs. 1-2): at the contact point the tangents t_a of the femoral
surface are perpendicular to the tibial normal, t_a . n_b = 0, and to the vector between the two
surface points, t_a . R_ab = 0. With a plane as body B the second condition holds once the
tibial point is the projection of the femoral point, so the conditions reduce to
``n + mu grad f(x) = 0, f(x) = 0`` (the femoral outward normal is -n): four equations in x and
the multiplier mu, solved by Newton with projection onto the surface as a safeguard. The
penetration depth is delta = n . (p - x) (p a point of the plane).

**Force** (thin elastic layer of total thickness h on a rigid foundation; An et al. 1990,
Blankevoort et al. 1991): p = (K/h) d over the elliptic area where d = delta - x^2/(2R1) -
y^2/(2R2) > 0, K = (1-nu)E/((1+nu)(1-2nu)); integrated in closed form,

    F = pi K delta^2 sqrt(R1 R2) / h = pi K delta^2 / (h sqrt(K_G))

along n through the contact point (R1, R2 the relative principal radii; against a plane they are
the femoral radii, K_G the femoral Gaussian curvature). F = 0 when delta <= 0 (lift-off). The
stored energy U = pi K sqrt(R1 R2) delta^3 / (3h) gives dU/ddelta = F; for a surface of constant
curvature the generalized force is exactly -dU/dq.

The derivative of the force with respect to the tibial coordinates is exact: the motion of the
contact point follows from the implicit function theorem on the contact conditions, and that of
K_G from its closed-form gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ContactError
from .kinematics import BodyState, cross, point_jacobians
from .parameters import COMPARTMENTS, KneeParameters
from .surfaces import Plane, Quadric, QuadricStack

_PERIPHERY = {"medial": -1.0, "lateral": +1.0}
_MAX_STEP_M = 0.005
_TOL_NORMAL = 1e-12
_TOL_GAP_M = 1e-14


def paraboloid_contact_force(delta, aggregate_modulus, layer_thickness, R1, R2):
    """F = pi K delta^2 sqrt(R1 R2) / h for delta > 0, else 0 (closed form of the
    paraboloidal pressure p = (K/h)(delta - x^2/2R1 - y^2/2R2) over its ellipse)."""
    delta = np.asarray(delta, float)
    return np.where(delta > 0, np.pi * aggregate_modulus * delta**2 * np.sqrt(R1 * R2) / layer_thickness, 0.0)


def paraboloid_contact_energy(delta, aggregate_modulus, layer_thickness, R1, R2):
    """U = pi K sqrt(R1 R2) delta^3 / (3 h) for delta > 0 (J)."""
    delta = np.asarray(delta, float)
    return np.where(delta > 0, np.pi * aggregate_modulus * delta**3 * np.sqrt(R1 * R2) / (3 * layer_thickness), 0.0)


@dataclass
class ContactState:
    """Per-compartment arrays, ordered as ``TibiofemoralContact.names``."""

    femur_points: np.ndarray  # (2, 3) contact point on the femoral surface, world
    tibia_points: np.ndarray  # (2, 3) its projection on the plateau, world
    normals: np.ndarray  # (2, 3) plateau normal (world), from tibia toward femur
    depth: np.ndarray  # (2,) m (negative = separated)
    depth_ratio: np.ndarray  # (2,) delta / h
    radii: np.ndarray  # (2, 2) principal radii R1 <= R2 (m)
    principal_directions: np.ndarray  # (2, 2, 3)
    force: np.ndarray  # (2,) N
    semi_axes: np.ndarray  # (2, 2) contact-ellipse semi-axes a_i = sqrt(2 R_i delta) (m)
    area: np.ndarray  # (2,) m^2
    peak_pressure: np.ndarray  # (2,) Pa
    energy: float
    forces_on_tibia: np.ndarray  # (2, 3)
    dforces_dq: np.ndarray | None  # (2, 3, nq)
    dpoints_dq: np.ndarray | None  # (2, 3, nq) motion of the femoral contact point


class TibiofemoralContact:
    """Medial and lateral elastic-layer contacts, built once from the knee parameters."""

    names = COMPARTMENTS

    def __init__(self, params: KneeParameters):
        self.femoral_surfaces = [Quadric.ellipsoid(params.condyles[c].center_m, params.condyles[c].semi_axes_m)
                                 for c in COMPARTMENTS]
        self.plateaus = [Plane.sloped(params.plateaus[c].centroid_m, params.plateaus[c].posterior_slope,
                                      params.plateaus[c].frontal_slope, _PERIPHERY[c]) for c in COMPARTMENTS]
        self.plane_points_body = np.array([p.point for p in self.plateaus])
        self.plane_normals_body = np.array([p.normal for p in self.plateaus])
        self.aggregate_modulus = np.array([params.contact[c].aggregate_modulus for c in COMPARTMENTS])
        self.layer_thickness = np.array([params.contact[c].layer_thickness for c in COMPARTMENTS])
        self.coefficient = np.pi * self.aggregate_modulus / self.layer_thickness
        # cold-start samples: surface points with their outward normals
        self._samples = []
        for s in self.femoral_surfaces:
            v, _ = s.tessellate(40, 80)
            g = s.gradient(v)
            self._samples.append((v, g / np.linalg.norm(g, axis=1, keepdims=True)))
        self._warm = [None, None]
        self._stack = QuadricStack(self.femoral_surfaces)  # both compartments at once

    # ------------------------------------------------------------------------------------------
    def find_contact_points(self, normals: np.ndarray, max_iter: int = 50):
        """Solve the contact conditions n + mu grad f(x) = 0, f(x) = 0 for both compartments.

        Newton on (x, mu) from the last solution (warm start), each iterate projected back onto
        the surface; a compartment that fails is retried from the surface sample whose normal
        is closest to -n. Returns (x (2, 3), mu (2,), iterations). Raises ContactError.
        """
        x0 = np.array([w if w is not None else self._cold_start(i, normals[i]) for i, w in enumerate(self._warm)])
        x, mu, it, ok, res = self._newton(normals, x0, max_iter)
        if not ok.all():
            x1 = x0.copy()
            for i in np.flatnonzero(~ok):
                x1[i] = self._cold_start(i, normals[i])
            x2, mu2, it2, ok2, res2 = self._newton(normals, x1, max_iter)
            x[~ok], mu[~ok], res[~ok] = x2[~ok], mu2[~ok], res2[~ok]
            ok = ok | ok2
            it += it2
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            raise ContactError(f"{self.names[i]} tibiofemoral contact point not found: Newton stopped after "
                               f"{it} iterations at x = {x[i]} m with residual {res[i]:.3e}")
        self._warm = [x[0].copy(), x[1].copy()]
        return x, mu, it

    def _cold_start(self, i, normal):
        pts, nrm = self._samples[i]
        return pts[np.argmax(nrm @ (-normal))]

    def _project(self, x, sweeps=3):
        for _ in range(sweeps):
            g = self._stack.gradient(x)
            x = x - (self._stack.value(x) / np.einsum("ci,ci->c", g, g))[:, None] * g
        return x

    def _newton(self, n, x, max_iter):
        x = self._project(x)
        H = self._stack.hessian()
        ok = np.zeros(2, bool)
        res = np.full(2, np.inf)
        mu = np.zeros(2)
        for it in range(max_iter + 1):
            g = self._stack.gradient(x)
            gg = np.einsum("ci,ci->c", g, g)
            mu = -np.einsum("ci,ci->c", n, g) / gg
            r_n = n + mu[:, None] * g
            val = self._stack.value(x)
            res = np.sqrt(np.einsum("ci,ci->c", r_n, r_n))
            ok = (mu > 0) & (res < _TOL_NORMAL) & (np.abs(val) / np.sqrt(gg) < _TOL_GAP_M)
            if ok.all() or it == max_iter or (mu <= 0).any():
                break
            M = np.zeros((2, 4, 4))
            M[:, :3, :3] = mu[:, None, None] * H
            M[:, :3, 3] = g
            M[:, 3, :3] = g
            rhs = -np.concatenate([r_n, val[:, None]], axis=1)
            step = np.linalg.solve(M, rhs[:, :, None])[:, :, 0]
            dx = step[:, :3]
            norm = np.sqrt(np.einsum("ci,ci->c", dx, dx))
            dx *= np.minimum(1.0, _MAX_STEP_M / np.maximum(norm, 1e-300))[:, None]
            dx[ok] = 0.0
            x = self._project(x + dx)
        return x, mu, it, ok, res

    # ------------------------------------------------------------------------------------------
    def evaluate(self, tibia: BodyState, derivatives: bool = True, details: bool = True) -> ContactState:
        """Contact state at the tibial pose; ``details`` adds principal radii and contact ellipses
        (not needed by the residual)."""
        R, J = tibia.rotation, tibia.jacobian
        normals = self.plane_normals_body @ R.T
        planes = tibia.points_to_world(self.plane_points_body)
        nq = J.shape[1]
        xs, mus, _ = self.find_contact_points(normals)
        depth = np.einsum("ij,ij->i", normals, planes - xs)
        g = self._stack.gradient(xs)
        KG = self._stack.gaussian_curvature(xs)
        active = depth > 0
        dpos = np.where(active, depth, 0.0)
        sq = np.sqrt(KG)
        F = self.coefficient * dpos**2 / sq
        U = float((self.coefficient * dpos**3 / (3 * sq)).sum())
        f = -F[:, None] * normals
        df = dx = None
        if derivatives:
            Jw = J[3:]
            dp = point_jacobians(planes, J)  # (2, 3, nq)
            dn = cross(Jw.T[None, :, :], normals[:, None, :]).transpose(0, 2, 1)  # (2, 3, nq)
            M = np.zeros((2, 4, 4))
            M[:, :3, :3] = mus[:, None, None] * self._stack.hessian()
            M[:, :3, 3] = g
            M[:, 3, :3] = g
            rhs = -np.concatenate([dn, np.zeros((2, 1, nq))], axis=1)
            dx = np.linalg.solve(M, rhs)[:, :3]  # implicit function theorem on the contact conditions
            ddelta = (np.einsum("ci,cik->ck", planes - xs, dn) + np.einsum("ci,cik->ck", normals, dp)
                      - np.einsum("ci,cik->ck", normals, dx))
            dKG = np.einsum("ci,cik->ck", self._stack.gaussian_curvature_gradient(xs), dx)
            c = self.coefficient
            dF = (2 * c * dpos / sq)[:, None] * ddelta - (0.5 * c * dpos**2 * KG**-1.5)[:, None] * dKG
            df = -(normals[:, :, None] * dF[:, None, :] + F[:, None, None] * dn)
        radii = np.full((2, 2), np.nan)
        dirs = np.full((2, 2, 3), np.nan)
        if details:
            for i in range(2):
                k, d1, d2 = self._stack.principal_curvatures(xs[i], i)
                radii[i], dirs[i] = 1.0 / k, (d1, d2)
        semi = np.sqrt(2 * radii * dpos[:, None])
        return ContactState(xs, xs + depth[:, None] * normals, normals, depth, depth / self.layer_thickness,
                            radii, dirs, F, semi, np.pi * semi[:, 0] * semi[:, 1],
                            self.aggregate_modulus * dpos / self.layer_thickness, U, f, df, dx)
