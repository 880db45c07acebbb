"""Shank + foot mass, centre of mass and rotational inertia in frame T from lenhart2015.osim (dev tool).

Usage (from the repository root)::

    python docs/scripts/shank_inertia.py [DATA] [--no-opensim]

``DATA`` is the reference-data folder (default ``../shared/data`` relative to the repository root);
the model is ``DATA/opensim/lenhart2015.osim``. Prints, in frame T = ``tibia_proximal_r`` (x anterior,
y proximal, z lateral), the mass (kg), centre of mass (m) and inertia tensor about that centre of mass
(kg m^2, in OpenSim's order Ixx Iyy Izz Ixy Ixz Iyz, the products being the tensor's off-diagonal
elements, e.g. Ixy = I[0, 1] = -sum m x y) of the bodies that move with knee3d's shank + foot body.
The knee3d package never reads the .osim file and never imports OpenSim; this script prints the
numbers to copy into the ``[shank]`` table.

Bodies: every body below ``tibia_proximal_r`` in the model's joint tree, found from the XML (parent
and child frames of each joint): ``tibia_r`` (WeldJoint ``tibia_tibia_proximal_r``), ``talus_r``
(``ankle_r``), ``calcn_r`` (``subtalar_r``), ``toes_r`` (``mtp_r``). The patella ``patella_r`` is a
child of ``femur_distal_r`` (CustomJoint ``pf_r``), not of the tibia, and is massless in knee3d; it is
left out. ``tibia_proximal_r`` itself is a split-off body of the source with a placeholder mass
(8.2 g, isotropic 8.2e-4 kg m^2, as ``femur_distal_r``), not anatomy; knee3d's packaged ``mass_kg`` /
``com_m`` (``docs/scripts/assemble_base_parameters.py``) leave it out, so the headline numbers do too,
and the script prints its effect separately.

Pose: ankle_flex_r = subt_angle_r = mtp_angle_r = 0 (knee3d's shank is rigid, foot at ankle neutral;
its seated posture only orients T relative to gravity, which does not change mass properties in T).
Each body's pose in T is composed from the XML: for a joint, X_parent_child = X_parent_offset *
X_FM(q = 0) * X_child_offset^-1, with each PhysicalOffsetFrame's translation and body-fixed X-Y-Z
orientation and the CustomJoint SpatialTransform evaluated at its coordinates' zero (rotations about
rotation1..3 in turn, translations along translation1..3 in the parent frame; LinearFunction,
Constant and MultiplierFunction supported). In this model every offset orientation and every joint
rotation at q = 0 is identity, so the body frames are parallel to T.

Combination (parallel-axis theorem): c = sum m_i c_i / m,
I_c = sum [R_i I_i R_i^T + m_i (|d_i|^2 E - d_i d_i^T)], d_i = c_i - c, with I_i the body's <inertia>
about its own mass centre in its own frame (OpenSim convention).

Scaling: knee3d's ``mass_kg`` is the source's mass scaled to a 68 kg subject (68 / total mass of all
bodies in the .osim, geometry unchanged), so the inertia is scaled by the same factor (I = m k^2 with
the radii of gyration k unchanged). Both the source (unscaled) and the scaled numbers are printed.

Cross-check (skipped with ``--no-opensim`` or without the ``opensim`` package): OpenSim 4.x loads the
model (its JAM-only ``Smith2018ArticularContactForce`` / ``Smith2018ContactMesh`` elements removed in a
temporary copy; they carry no mass), every coordinate is set to 0 in the default state, and
(1) the bodies' transforms relative to T from ``getTransformInGround`` must equal the composition above,
(2) OpenSim's ``getMass`` / ``getMassCenter`` / ``getInertia`` must equal the XML values, and
(3) in a second copy where every other body's mass and inertia are 0, Simbody's own
``getTotalMass`` / ``calcMassCenterPosition`` / ``getInertiaAboutMassCenter`` (in ground, re-expressed in
T) must equal the combination; the script stops if any differs by more than 1e-12 (relative).
"""

from __future__ import annotations

import argparse
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

SUBJECT_MASS_KG = 68.0  # as docs/scripts/assemble_base_parameters.py (Kim's subjects)
FRAME_T = "tibia_proximal_r"
SHANK_BODIES = ("tibia_r", "talus_r", "calcn_r", "toes_r")
JAM_ONLY = ("Smith2018ArticularContactForce", "Smith2018ContactMesh")
TOL = 1e-12


def vec(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split()])


def axis_rotation(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def body_xyz_rotation(angles) -> np.ndarray:
    """OpenSim PhysicalOffsetFrame orientation: body-fixed X, then Y, then Z."""
    return (axis_rotation((1, 0, 0), angles[0]) @ axis_rotation((0, 1, 0), angles[1])
            @ axis_rotation((0, 0, 1), angles[2]))


def transform(R=None, p=None) -> np.ndarray:
    X = np.eye(4)
    if R is not None:
        X[:3, :3] = R
    if p is not None:
        X[:3, 3] = p
    return X


def inertia_matrix(six) -> np.ndarray:
    """OpenSim <inertia> Ixx Iyy Izz Ixy Ixz Iyz -> symmetric 3x3 tensor."""
    xx, yy, zz, xy, xz, yz = six
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])


def inertia_six(I) -> np.ndarray:
    return np.array([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])


def eval_function(f: ET.Element, x: float) -> float:
    tag = f.tag
    if tag == "LinearFunction":
        a, b = vec(f.findtext("coefficients"))
        return a * x + b
    if tag == "Constant":
        return float(f.findtext("value"))
    if tag == "MultiplierFunction":
        inner = next(iter(f.find("function")))
        return float(f.findtext("scale")) * eval_function(inner, x)
    raise SystemExit(f"unsupported function {tag} in a SpatialTransform")


class Osim:
    def __init__(self, path: Path):
        self.root = ET.parse(path).getroot()
        self.bodies = {b.get("name"): b for b in self.root.find(".//BodySet/objects") if b.tag == "Body"}
        self.joints = {j.get("name"): j for j in self.root.find(".//JointSet/objects")}
        # child body -> (joint name, parent body, joint element)
        self.parent = {}
        for name, j in self.joints.items():
            pb, _ = self.frame(j, j.findtext("socket_parent_frame"))
            cb, _ = self.frame(j, j.findtext("socket_child_frame"))
            self.parent[cb] = (name, pb, j)

    def joint_pose(self, j: ET.Element) -> np.ndarray:
        """X_parentbody_childbody of joint j at q = 0."""
        _, X_po = self.frame(j, j.findtext("socket_parent_frame"))
        _, X_co = self.frame(j, j.findtext("socket_child_frame"))
        return X_po @ self.joint_transform(j) @ np.linalg.inv(X_co)

    def frame(self, joint: ET.Element, ref: str):
        """(body, X_body_frame) of a joint socket: a body path or one of the joint's offset frames."""
        ref = ref.strip()
        if ref.startswith("/bodyset/"):
            return ref.split("/")[-1], np.eye(4)
        if ref == "/ground":
            return "ground", np.eye(4)
        for f in joint.iter("PhysicalOffsetFrame"):
            if f.get("name") == ref:
                base, X = self.frame(joint, f.findtext("socket_parent"))
                R = body_xyz_rotation(vec(f.findtext("orientation")))
                return base, X @ transform(R, vec(f.findtext("translation")))
        raise SystemExit(f"joint {joint.get('name')}: frame {ref} not found")

    @staticmethod
    def joint_transform(j: ET.Element) -> np.ndarray:
        """X_FM of the joint with all its coordinates at 0."""
        if j.tag == "WeldJoint":
            return np.eye(4)
        if j.tag != "CustomJoint":
            raise SystemExit(f"joint {j.get('name')}: unsupported type {j.tag}")
        values = {}
        for name in ("rotation1", "rotation2", "rotation3", "translation1", "translation2", "translation3"):
            ax = next(a for a in j.iter("TransformAxis") if a.get("name") == name)
            coords = (ax.findtext("coordinates") or "").split()
            if len(coords) > 1:
                raise SystemExit(f"joint {j.get('name')}: {name} has several coordinates")
            fn = next((c for c in ax if c.tag.endswith("Function") or c.tag == "Constant"), None)
            if fn is None:
                raise SystemExit(f"joint {j.get('name')}: {name} has no function")
            values[name] = (vec(ax.findtext("axis")), eval_function(fn, 0.0))
        R = np.eye(3)
        for name in ("rotation1", "rotation2", "rotation3"):
            axis, angle = values[name]
            R = R @ axis_rotation(axis, angle)
        p = sum(values[n][0] / np.linalg.norm(values[n][0]) * values[n][1]
                for n in ("translation1", "translation2", "translation3"))
        return transform(R, p)

    def descendants(self, body: str) -> list[str]:
        out, frontier = [], [body]
        while frontier:
            b = frontier.pop(0)
            kids = sorted(c for c, (_, pb, _) in self.parent.items() if pb == b)
            out += kids
            frontier += kids
        return out

    def pose_in(self, body: str, base: str) -> np.ndarray:
        """X_base_body at q = 0 (body must be below base)."""
        X = np.eye(4)
        while body != base:
            _, pb, j = self.parent[body]
            X = self.joint_pose(j) @ X
            body = pb
        return X

    def mass_props(self, name: str):
        b = self.bodies[name]
        return float(b.findtext("mass")), vec(b.findtext("mass_center")), inertia_matrix(vec(b.findtext("inertia")))

    def total_mass(self) -> float:
        return sum(self.mass_props(n)[0] for n in self.bodies)


def combine(parts):
    """parts: [(mass, com in T, inertia about own com in T)] -> (m, c, I about c)."""
    m = sum(p[0] for p in parts)
    c = sum(p[0] * p[1] for p in parts) / m
    I = np.zeros((3, 3))
    for mi, ci, Ii in parts:
        d = ci - c
        I += Ii + mi * (d @ d * np.eye(3) - np.outer(d, d))
    return m, c, I


def parts_in_T(model: Osim, names):
    out = []
    for n in names:
        m, c, I = model.mass_props(n)
        X = model.pose_in(n, FRAME_T)
        R, p = X[:3, :3], X[:3, 3]
        out.append((m, R @ c + p, R @ I @ R.T))
    return out


# ---------------------------------------------------------------------------------------------
# OpenSim cross-check

def _core_model(osim_path: Path, massless_except=None):
    import opensim
    opensim.Logger.setLevelString("error")
    tree = ET.parse(osim_path)
    for parent in tree.getroot().iter():
        for child in list(parent):
            if child.tag in JAM_ONLY:
                parent.remove(child)
    if massless_except is not None:
        for b in tree.getroot().find(".//BodySet/objects"):
            if b.tag == "Body" and b.get("name") not in massless_except:
                b.find("mass").text = "0"
                b.find("inertia").text = "0 0 0 0 0 0"
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "lenhart2015-core.osim"
        tree.write(path)
        model = opensim.Model(str(path))
    state = model.initSystem()
    cs = model.getCoordinateSet()
    for i in range(cs.getSize()):
        c = cs.get(i)
        c.setLocked(state, False)
        c.setValue(state, 0.0, False)
        if c.getValue(state) != 0.0:
            raise SystemExit(f"OpenSim did not take {c.getName()} = 0")
    model.realizePosition(state)
    return model, state


def _np_transform(X) -> np.ndarray:
    R = np.array([[X.R().get(i, j) for j in range(3)] for i in range(3)])
    return transform(R, np.array([X.p().get(i) for i in range(3)]))


def _vec3(v) -> np.ndarray:
    return np.array([v.get(i) for i in range(3)])


def check_opensim(osim_path: Path, model: Osim, names, m, c, I) -> None:
    model_os, state = _core_model(osim_path)
    bodies = model_os.getBodySet()
    X_GT = _np_transform(bodies.get(FRAME_T).getTransformInGround(state))
    err_pose = 0.0
    for n in names:
        X_GB = _np_transform(bodies.get(n).getTransformInGround(state))
        got = np.linalg.inv(X_GT) @ X_GB
        want = model.pose_in(n, FRAME_T)
        err_pose = max(err_pose, float(np.abs(got - want).max()))
        print(f"  {n:8s} origin in T: OpenSim {np.array2string(got[:3, 3], precision=6)}  "
              f"composed {np.array2string(want[:3, 3], precision=6)}  rotation = identity: "
              f"{np.allclose(got[:3, :3], np.eye(3), atol=1e-15, rtol=0)}")
    err_props = 0.0
    for n in names:
        b = bodies.get(n)
        mi, ci, Ii = model.mass_props(n)
        In = b.getInertia()
        got = np.concatenate([[b.getMass()], _vec3(b.getMassCenter()),
                              _vec3(In.getMoments()), _vec3(In.getProducts())])
        want = np.concatenate([[mi], ci, inertia_six(Ii)])
        err_props = max(err_props, float(np.abs(got - want).max()))
    print(f"  max |transform difference| {err_pose:.1e}; max |body mass property difference| {err_props:.1e}")

    sub, sstate = _core_model(osim_path, massless_except=set(names))
    X_GT = _np_transform(sub.getBodySet().get(FRAME_T).getTransformInGround(sstate))
    R, p = X_GT[:3, :3], X_GT[:3, 3]
    m_os = sub.getTotalMass(sstate)
    c_os = R.T @ (_vec3(sub.calcMassCenterPosition(sstate)) - p)
    In = sub.getInertiaAboutMassCenter(sstate)
    I_os = R.T @ inertia_matrix(np.concatenate([_vec3(In.getMoments()), _vec3(In.getProducts())])) @ R
    err_m, err_c, err_I = abs(m_os - m), float(np.abs(c_os - c).max()), float(np.abs(I_os - I).max())
    print(f"  Simbody on the model with only {'+'.join(names)} massive: mass {m_os:.10f} kg, "
          f"com {np.array2string(c_os, precision=8)} m")
    print(f"    inertia about com in T {np.array2string(inertia_six(I_os), precision=8)} kg m^2")
    print(f"    differences: mass {err_m:.1e} kg, com {err_c:.1e} m, inertia {err_I:.1e} kg m^2")
    if err_pose > TOL or err_props > TOL * max(1.0, m) or err_m > TOL * m or err_c > TOL or err_I > TOL * np.abs(I).max():
        raise SystemExit("OpenSim cross-check FAILED")
    print("  cross-check passed")


# ---------------------------------------------------------------------------------------------

def fmt(x, digits=6) -> str:
    return "[" + ", ".join(f"{v:.{digits}g}" for v in x) + "]"


def report(label: str, m: float, c: np.ndarray, I: np.ndarray) -> None:
    print(f"{label}:")
    print(f"  mass_kg = {m:.6f}")
    print(f"  com_m   = {fmt(c, 7)}  (frame T)")
    print(f"  inertia about com, frame T, [Ixx, Iyy, Izz, Ixy, Ixz, Iyz] = {fmt(inertia_six(I), 6)} kg m^2")
    w, v = np.linalg.eigh(I)
    print(f"  principal moments {fmt(w, 5)} kg m^2; axes (columns, in T):")
    for row in v:
        print("    " + "  ".join(f"{x:+.4f}" for x in row))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default=str(Path(__file__).resolve().parents[2] / ".." / "shared" / "data"))
    ap.add_argument("--no-opensim", action="store_true", help="skip the OpenSim cross-check")
    args = ap.parse_args()
    osim_path = Path(args.data) / "opensim" / "lenhart2015.osim"
    model = Osim(osim_path)

    below = model.descendants(FRAME_T)
    print(f"model: {osim_path.resolve()}")
    print(f"bodies below {FRAME_T} in the joint tree: "
          + ", ".join(f"{b} ({model.parent[b][0]})" for b in below))
    pj, pp, _ = model.parent["patella_r"]
    print(f"patella_r hangs from {pp} (joint {pj}): not part of the shank; massless in knee3d")
    if tuple(below) != SHANK_BODIES:
        raise SystemExit(f"expected the bodies {SHANK_BODIES} below {FRAME_T}")
    print("pose: all coordinates 0 (ankle_flex_r = subt_angle_r = mtp_angle_r = 0)")
    print()
    print("body     mass (kg)   origin in T (m)                   com in T (m)")
    for n in (FRAME_T, *SHANK_BODIES):
        mi, ci, _ = model.mass_props(n)
        X = model.pose_in(n, FRAME_T)
        print(f"{n:16s} {mi:9.6f}  {fmt(X[:3, 3], 6):32s}  {fmt(X[:3, :3] @ ci + X[:3, 3], 6)}")
    print()

    total = model.total_mass()
    scale = SUBJECT_MASS_KG / total
    m, c, I = combine(parts_in_T(model, SHANK_BODIES))
    report(f"{'+'.join(SHANK_BODIES)}, source masses", m, c, I)
    print()
    report(f"same, scaled to {SUBJECT_MASS_KG:g} kg (x {SUBJECT_MASS_KG:g}/{total:.6g} = {scale:.6f}; "
           f"knee3d's mass_kg convention)", m * scale, c, I * scale)
    print()
    m2, c2, I2 = combine(parts_in_T(model, (FRAME_T, *SHANK_BODIES)))
    print(f"with the placeholder body {FRAME_T} as well (not used; scaled): mass {m2 * scale:.6f} kg, "
          f"com {fmt(c2, 6)} m, inertia {fmt(inertia_six(I2 * scale), 5)} kg m^2")
    print()

    print("OpenSim cross-check:")
    if args.no_opensim:
        print("  skipped (--no-opensim)")
    else:
        try:
            import opensim  # noqa: F401
        except ImportError:
            print("  skipped (no opensim package)")
        else:
            check_opensim(osim_path, model, SHANK_BODIES, m, c, I)
    print()

    print("TOML ([shank] table):")
    six = inertia_six(I * scale)
    print(f"inertia_kg_m2 = {fmt(six, 5)}  # about the com, frame T (Ixx Iyy Izz Ixy Ixz Iyz); lenhart2015.osim "
          f"{'+'.join(SHANK_BODIES)} at ankle/subtalar/mtp 0, scaled by mass {SUBJECT_MASS_KG:g}/{total:.4g} kg "
          f"(docs/scripts/shank_inertia.py)")


if __name__ == "__main__":
    main()
