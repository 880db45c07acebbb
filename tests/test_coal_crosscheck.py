"""coal cross-check of the analytic tibiofemoral contact on the shipped tessellated surfaces.

For each solved state the tibia's plateau mesh is moved away from the femur along the plateau normal
by s = delta + 2 mm (so the meshes separate; delta < 0 is a lift-off, as the lateral compartment at
120 deg of passive flexion), and coal's mesh-mesh distance query locates the closest
points of the condyle and plateau meshes. Then s - d is the mesh's penetration depth and the condyle's
closest point is the mesh's deepest point, to compare with the analytic contact (x, delta).

Resolution bounds (h = the longest edge of the condyle mesh, R1 <= R2 the principal radii at x): the
mesh's vertices lie on the convex surface, so the mesh is inside it and, with the vertex of the face
over x within h of x, delta - h^2 / (2 R1) <= s - d <= delta; the deepest mesh point then lies within
h sqrt(R2 / R1) of x. A float32 allowance (the STL files) of 1e-7 m is added.
"""

import coal
import numpy as np
import pytest

from knee3d.experiments.isometric import isometric_sweep
from knee3d.experiments.passive import passive_path
from knee3d.isometric import IsometricKnee, IsometricTask
from knee3d.muscle_parameters import load_muscle_set
from knee3d.outputs.meshes import ARTICULAR, mesh_directory, read_mesh
from knee3d.parameters import load_parameters
from knee3d.patellofemoral import load_patellofemoral

SEPARATION_M = 0.002
FLOAT32_M = 1e-7


def _bvh(mesh):
    b = coal.BVHModelOBBRSS()
    b.beginModel(len(mesh.faces), len(mesh.vertices))
    b.addVertices(np.asarray(mesh.vertices, float))
    b.addTriangles(np.asarray(mesh.faces, dtype=np.int64))
    b.endModel()
    return b


@pytest.fixture(scope="module")
def shipped():
    return {n: read_mesh(mesh_directory() / f, n, body, "articular") for n, (f, body) in ARTICULAR.items()}


@pytest.fixture(scope="module")
def states():
    """Contact states over the maximum isometric extension sweep (0-90 deg) and the passive path
    (0-120 deg): (label, tibia BodyState, ContactState)."""
    knee = IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())
    out = []
    sweep = isometric_sweep(knee, IsometricTask("extension"), np.arange(0, 91, 15))
    for a, r in zip(sweep.flexion_deg, sweep.results):
        assert r.converged, r.message
        out.append((f"extension {a:g} deg", r.state.kinematics.tibia, r.state.contact))
    passive = passive_path(knee.passive, np.arange(0, 121, 20))
    for a, r in zip(passive.flexion_deg, passive.results):
        assert r.converged, r.message
        tib = knee.kinematics.compute(r.q, derivatives=False).tibia
        out.append((f"passive {a:g} deg", tib, knee.passive.contact.evaluate(tib, derivatives=False)))
    return out


def _query(shipped, side, tib, contact, i):
    n = contact.normals[i]
    s = contact.depth[i] + SEPARATION_M
    moved = coal.Transform3s(tib.rotation, tib.translation - s * n)  # tibia moved away from the femur
    res = coal.DistanceResult()
    d = coal.distance(_bvh(shipped[f"condyle_{side}"]), coal.Transform3s(), _bvh(shipped[f"plateau_{side}"]), moved,
                      coal.DistanceRequest(), res)
    return s - d, res.getNearestPoint1(), res.getNearestPoint2() + s * n


def test_coal_closest_points_agree_with_analytic_contact(shipped, states):
    worst_point, worst_depth = 0.0, 0.0
    for label, tib, c in states:
        for i, side in enumerate(("medial", "lateral")):
            h = shipped[f"condyle_{side}"].edge_lengths().max()
            R1, R2 = sorted(c.radii[i])
            depth, p_femur, p_plateau = _query(shipped, side, tib, c, i)
            lower = c.depth[i] - h * h / (2 * R1) - FLOAT32_M
            assert lower <= depth <= c.depth[i] + FLOAT32_M, (label, side, depth, c.depth[i])
            err = np.linalg.norm(p_femur - c.femur_points[i])
            assert err <= h * np.sqrt(R2 / R1) + FLOAT32_M, (label, side, err, h)
            # the plateau's closest point is the femoral point's projection on the plane: the tibial point
            assert np.linalg.norm(p_plateau - c.tibia_points[i]) <= h * np.sqrt(R2 / R1) + FLOAT32_M
            worst_point, worst_depth = max(worst_point, err), max(worst_depth, c.depth[i] - depth)
    # the comparison is not vacuous: the mesh is finer than the bound by construction, and coal found
    # the contact region (not some other closest pair) everywhere
    assert worst_point < 1.5e-3 and worst_depth < 0.05e-3


def test_coal_sees_the_separation_it_is_given(shipped, states):
    """Control: moving the plateau a further 1 mm away increases coal's distance by 1 mm (the query
    measures along the contact normal, it does not return a fixed answer)."""
    label, tib, c = states[2]
    n = c.normals[0]
    ds = []
    for extra in (0.0, 0.001):
        s = c.depth[0] + SEPARATION_M + extra
        res = coal.DistanceResult()
        ds.append(coal.distance(_bvh(shipped["condyle_medial"]), coal.Transform3s(), _bvh(shipped["plateau_medial"]),
                                coal.Transform3s(tib.rotation, tib.translation - s * n), coal.DistanceRequest(), res))
    assert ds[1] - ds[0] == pytest.approx(0.001, abs=1e-6)
