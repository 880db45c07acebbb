"""OpenSim 4.6 lengths of the Lenhart 2015 ligament strands at knee3d's own solved poses (dev tool).

Usage (from the repository root; needs the ``opensim`` Python package, 4.x)::

    python docs/scripts/make_opensim_ligament_fixture.py [DATA] \
        [--out tests/fixtures/opensim-lenhart2015-ligament-lengths.csv] [--poses CSV]

``DATA`` is the reference-data folder (default ``../shared/data`` relative to the repository root);
the model is ``DATA/opensim/lenhart2015.osim``.

Model: the .osim with its ``Smith2018ArticularContactForce`` and ``Smith2018ContactMesh`` elements
removed from the XML (written to a temporary file; core OpenSim cannot load those JAM plugin
classes, and they do not touch the ligament paths), and the 12 ``knee_r`` / ``pf_r`` coordinates
unclamped and unlocked so that any knee3d pose can be set. Every other coordinate keeps its
default value (hip, pelvis, ankle: 0; the strands are all on femur_distal_r, tibia_proximal_r and
patella_r and do not cross the hip).

Pose map: knee3d q (12,) -> (knee_tx_r, knee_ty_r, knee_tz_r, knee_flex_r, knee_add_r, knee_rot_r,
pf_tx_r, pf_ty_r, pf_tz_r, pf_flex_r, pf_rot_r, pf_tilt_r), the identity
(``knee3d.kinematics.lenhart_pose_to_q``). The script first checks it: at 20 random q the
transforms of tibia_proximal_r and patella_r in femur_distal_r from OpenSim equal knee3d's
``KneeKinematics.compute(q)`` rotation and translation to 1e-12 (else it stops).

Poses: with ``--poses CSV`` the poses (``pose``, ``source``, ``q0`` .. ``q11``) of an earlier output
of this script, in its order (to add columns without moving the poses: the lengths OpenSim gives now
must then equal that file's ``<strand>_m`` to 1e-15 m, else nothing is written); without it, solved
by knee3d with the *packaged* model at the time of running (unconverged solutions are left out,
and said so on stdout):

* ``passive``: ``passive_path`` at 0:120:5 deg, ``PassiveConditions()`` (20 N preload, no gravity);
  the passive knee does not solve the patella, its q[6:12] are 0;
* ``laxity-<test>``: the loaded poses of ``laxity(...)`` for the six tests (anterior/posterior 100 N,
  varus/valgus 10 N m, internal/external 5 N m) at 0:90:15 deg (patella q = 0 as above);
* ``extension`` / ``flexion``: ``isometric_sweep`` (no cocontraction) at 0:90:10 deg with the
  ``IsometricKnee`` of ``knee3d sweep`` (packaged knee, muscles, patellofemoral files, pad at 0.35 m):
  tibia and patella poses;
* ``zero``: q = 0;
* ``random``: 20 seeded poses near the passive path: a passive pose (random angle) with the tibial
  translations perturbed by U(-3, 3) mm and its three rotations by U(-5, 5) deg; the patella is the
  extension-sweep patella pose at the nearest sweep angle, perturbed the same way (so the
  patellofemoral strands see realistic, off-track patella poses too).

Output CSV, one row per pose: ``pose`` (a name: ``<source>_<angle>deg``, ``zero``, ``random_NN``),
``source`` (passive, laxity-anterior, ..., laxity-external, extension, flexion, zero, random),
``q0`` .. ``q11`` (knee3d q, m and rad), then ``<strand>_m`` for every strand of
``knee3d/data/ligament-strands-lenhart2015.toml`` in its order: OpenSim's
``Blankevoort1991Ligament.getLength(state)`` (path length, wrapping included), m; then
``<strand>_face`` for every strand wrapped over an ellipsoid (MCLd*, MCLs*, MCLp* on ``Med_Lig_r`` /
``Med_LigP_r``, PT* on ``PatTen_r``): which face of the ellipsoid OpenSim's path goes round, the
sign (+1 / -1) of the mean local z (in the ellipsoid's own frame, ``WrapObject.getTransform``) of
the path's two ``PathWrapPoint`` s (its tangent points), 0 where the path does not touch the
ellipsoid (no PathWrapPoint in the current path). The ellipsoids' z axes point laterally, so -1 is
the medial face of the two tibial ellipsoids. All numbers ``%.17g``. OpenSim's wrap results can
depend on the previous wrap (PathWrap keeps it), so lengths and faces are computed twice, in
forward and reverse pose order: lengths must agree to 1e-12 m and faces exactly.
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
STRANDS = ROOT / "knee3d/data/ligament-strands-lenhart2015.toml"
JAM_ONLY = ("Smith2018ArticularContactForce", "Smith2018ContactMesh")
COORDINATES = ("knee_tx_r", "knee_ty_r", "knee_tz_r", "knee_flex_r", "knee_add_r", "knee_rot_r",
               "pf_tx_r", "pf_ty_r", "pf_tz_r", "pf_flex_r", "pf_rot_r", "pf_tilt_r")
PASSIVE_DEG = np.arange(0.0, 120.0 + 1e-9, 5.0)
LAXITY_DEG = np.arange(0.0, 90.0 + 1e-9, 15.0)
SWEEP_DEG = np.arange(0.0, 90.0 + 1e-9, 10.0)
LAXITY_LOADS = {"anterior": 100.0, "posterior": 100.0, "varus": 10.0, "valgus": 10.0,
                "internal": 5.0, "external": 5.0}  # N, N m
N_RANDOM = 20
SEED = 2015
MAP_TOL = 1e-12
ORDER_TOL = 1e-12
POSES_TOL = 1e-15  # m: --poses: the lengths must be those of the given file


# ---------------------------------------------------------------------------------------------
# knee3d poses

def knee3d_poses(rng) -> list[tuple[str, str, np.ndarray]]:
    from knee3d.equilibrium import PassiveKnee
    from knee3d.experiments.isometric import isometric_sweep
    from knee3d.experiments.passive import PassiveConditions, laxity, passive_path
    from knee3d.isometric import IsometricKnee, IsometricTask
    from knee3d.muscle_parameters import load_muscle_set
    from knee3d.parameters import load_parameters
    from knee3d.patellofemoral import load_patellofemoral

    poses, dropped = [], []

    def add(source, angle, res):
        if res.converged:
            poses.append((f"{source}_{angle:g}deg", source, np.array(res.q, float)))
        else:
            dropped.append(f"{source} {angle:g} deg ({res.status})")

    params = load_parameters()
    knee = PassiveKnee(params)
    conditions = PassiveConditions()
    passive = passive_path(knee, PASSIVE_DEG, conditions)
    for a, r in zip(PASSIVE_DEG, passive.results):
        add("passive", a, r)
    unloaded = passive_path(knee, LAXITY_DEG, conditions)
    for test, load in LAXITY_LOADS.items():
        res = laxity(knee, test, load, LAXITY_DEG, conditions, unloaded=unloaded)
        for a, r, u in zip(LAXITY_DEG, res.loaded, res.unloaded):
            if u.converged:  # (else ``loaded`` repeats the failed unloaded solve)
                add(f"laxity-{test}", a, r)
            else:
                dropped.append(f"laxity-{test} {a:g} deg (unloaded pose {u.status})")
    # the knee of ``knee3d sweep`` with its defaults (knee3d/cli_common.py isometric_knee)
    iso = IsometricKnee(params, load_muscle_set(None), load_patellofemoral(None), pad_distance_m=0.35)
    sweeps = {}
    for task in ("extension", "flexion"):
        sweeps[task] = isometric_sweep(iso, IsometricTask(task, 0.0), SWEEP_DEG)
        for a, r in zip(SWEEP_DEG, sweeps[task].results):
            add(task, a, r)
    poses.append(("zero", "zero", np.zeros(12)))

    base = [(a, r.q) for a, r in zip(PASSIVE_DEG, passive.results) if r.converged]
    track = [(a, r.q) for a, r in zip(SWEEP_DEG, sweeps["extension"].results) if r.converged]
    for i in range(N_RANDOM):
        a, q0 = base[rng.integers(len(base))]
        q = np.array(q0, float)
        q[0:3] += rng.uniform(-3e-3, 3e-3, 3)
        q[3:6] += np.radians(rng.uniform(-5.0, 5.0, 3))
        qp = min(track, key=lambda t: abs(t[0] - a))[1]
        q[6:9] = qp[6:9] + rng.uniform(-3e-3, 3e-3, 3)
        q[9:12] = qp[9:12] + np.radians(rng.uniform(-5.0, 5.0, 3))
        poses.append((f"random_{i:02d}", "random", q))
    if dropped:
        print("left out (not converged): " + "; ".join(dropped))
    return poses


# ---------------------------------------------------------------------------------------------
# OpenSim

def load_opensim(osim_path: Path):
    """The model without its JAM-only elements, knee/pf coordinates unclamped; (model, state)."""
    import opensim
    opensim.Logger.setLevelString("error")
    tree = ET.parse(osim_path)
    removed = 0
    for parent in tree.getroot().iter():
        for child in list(parent):
            if child.tag in JAM_ONLY:
                parent.remove(child)
                removed += 1
    if removed != 5:  # tf_contact, pf_contact and the three cartilage meshes
        raise SystemExit(f"expected to remove 5 JAM elements, removed {removed}")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "lenhart2015-core.osim"
        tree.write(path)
        model = opensim.Model(str(path))
    cs = model.getCoordinateSet()
    for name in COORDINATES:
        cs.get(name).set_clamped(False)
        cs.get(name).set_locked(False)
    state = model.initSystem()
    return model, state


def set_pose(model, state, q):
    cs = model.getCoordinateSet()
    for name, v in zip(COORDINATES, q):
        cs.get(name).setValue(state, float(v), False)
    model.realizePosition(state)
    got = np.array([cs.get(name).getValue(state) for name in COORDINATES])
    if not np.array_equal(got, np.asarray(q, float)):
        raise SystemExit(f"OpenSim did not take q = {q} (got {got})")


def _transform(frame, base, state):
    X = frame.findTransformBetween(state, base)  # frame -> base: x_base = R x_frame + p
    R = np.array([[X.R().get(i, j) for j in range(3)] for i in range(3)])
    p = np.array([X.p().get(i) for i in range(3)])
    return R, p


def check_pose_map(model, state, rng, n=20) -> float:
    """max |R_osim - R_knee3d|, |p_osim - p_knee3d| over n random q, tibia and patella."""
    from knee3d.kinematics import KneeKinematics
    kin = KneeKinematics(1.0, (0.0, 0.0, 0.0))
    bodies = model.getBodySet()
    F, T, P = (bodies.get(b) for b in ("femur_distal_r", "tibia_proximal_r", "patella_r"))
    err = 0.0
    for _ in range(n):
        q = np.concatenate([rng.uniform(-0.03, 0.03, 3), rng.uniform([-0.5, -0.5, -0.8], [2.2, 0.5, 0.8]),
                            rng.uniform([-0.03, -0.05, -0.03], [0.08, 0.03, 0.03]),
                            rng.uniform([-0.5, -0.5, -0.8], [2.0, 0.5, 0.8])])
        set_pose(model, state, q)
        ks = kin.compute(q, derivatives=False)
        for body, bs in ((T, ks.tibia), (P, ks.patella)):
            R, p = _transform(body, F, state)
            err = max(err, np.abs(R - bs.rotation).max(), np.abs(p - bs.translation).max())
    return err


def strand_lengths(model, state, names, qs, face_names=()):
    """Lengths (n, m) of the strands ``names`` at the poses ``qs`` and the faces (n, len(face_names))
    of the ellipsoid-wrapped strands ``face_names`` (see :func:`wrap_face`)."""
    import opensim
    forces = model.getForceSet()
    ligs = [opensim.Blankevoort1991Ligament.safeDownCast(forces.get(n)) for n in names]
    if any(lig is None for lig in ligs):
        raise SystemExit("a strand is not a Blankevoort1991Ligament of the model")
    paths = [opensim.GeometryPath.safeDownCast(ligs[names.index(n)].getPath()) for n in face_names]
    out = np.empty((len(qs), len(names)))
    faces = np.zeros((len(qs), len(face_names)), int)
    zmin = np.inf
    for i, q in enumerate(qs):
        set_pose(model, state, q)
        out[i] = [lig.getLength(state) for lig in ligs]
        for j, path in enumerate(paths):
            faces[i, j], z = wrap_face(path, state)
            if faces[i, j]:
                zmin = min(zmin, abs(z))
    return out, faces, zmin


def wrap_face(path, state) -> tuple[int, float]:
    """(sign of the mean local z of the path's two PathWrapPoints in their WrapEllipsoid's frame, that
    mean in m); (0, nan) if the current path has no wrap point (the straight line misses the
    ellipsoid). The PathWrapPoint locations are in the frame the wrap object is attached to
    (GeometryPath::applyWrapObjects sets them from WrapObject::wrapPathSegment's r1, r2, which it
    converts from the wrap object's frame to that body's); ``getTransform`` is the object's pose in
    that frame (x_body = R x_local + p)."""
    import opensim
    cp = path.getCurrentPath(state)
    z, obj = [], None
    for i in range(cp.getSize()):
        w = opensim.PathWrapPoint.safeDownCast(cp.get(i))
        if w is None:
            continue
        wo = w.getWrapObject()
        if wo.getConcreteClassName() != "WrapEllipsoid" or w.getParentFrame().getName() != wo.getFrame().getName():
            raise SystemExit(f"{path.getOwner().getName()}: unexpected wrap point on {wo.getName()}")
        if obj is not None and wo.getName() != obj:
            raise SystemExit(f"{path.getOwner().getName()}: wraps over two objects")
        obj = wo.getName()
        X = wo.getTransform()
        R = np.array([[X.R().get(a, b) for b in range(3)] for a in range(3)])
        p = np.array([X.p().get(a) for a in range(3)])
        loc = w.getLocation(state)
        local = R.T @ (np.array([loc.get(a) for a in range(3)]) - p)
        z.append(local[2])
    if not z:
        return 0, float("nan")
    if len(z) != 2:
        raise SystemExit(f"{path.getOwner().getName()}: {len(z)} wrap points")
    zm = float(np.mean(z))
    return (1 if zm > 0 else -1), zm


def read_poses(path: Path) -> tuple[list[tuple[str, str, np.ndarray]], list[str], np.ndarray]:
    """Poses, length-column strand names and lengths (n, m) of an earlier output of this script."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    names = [c[:-2] for c in rows[0] if c.endswith("_m")]
    poses = [(r["pose"], r["source"], np.array([float(r[f"q{k}"]) for k in range(12)])) for r in rows]
    L = np.array([[float(r[f"{n}_m"]) for n in names] for r in rows])
    return poses, names, L


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default=str(ROOT / "../shared/data"),
                    help="reference-data folder (default ../shared/data)")
    ap.add_argument("--out", default=str(ROOT / "tests/fixtures/opensim-lenhart2015-ligament-lengths.csv"))
    ap.add_argument("--poses", metavar="CSV", default=None,
                    help="take the poses of this earlier output (its lengths must be reproduced to 1e-15 m) "
                         "instead of solving them with knee3d")
    args = ap.parse_args(argv)
    table = tomllib.loads(STRANDS.read_text())
    names = list(table["strands"])
    ellipsoids = {n for n, t in table.get("wrap_objects", {}).items() if t["kind"] == "ellipsoid"}
    face_names = [n for n, t in table["strands"].items() if any(w["object"] in ellipsoids for w in t.get("wraps", []))]
    rng = np.random.default_rng(SEED)

    model, state = load_opensim(Path(args.data) / "opensim" / "lenhart2015.osim")
    err = check_pose_map(model, state, rng)
    print(f"pose map check: max |OpenSim - knee3d| of the tibia and patella transforms = {err:.3g}")
    if not err < MAP_TOL:
        raise SystemExit("the knee3d q -> knee_r/pf_r map does not hold")

    if args.poses:
        poses, old_names, L_old = read_poses(Path(args.poses))
        if old_names != names:
            raise SystemExit(f"{args.poses}: its strands are not those of {STRANDS.name}")
    else:
        poses = knee3d_poses(rng)
    qs = [q for _, _, q in poses]
    L, face, zmin = strand_lengths(model, state, names, qs, face_names)
    L_rev, face_rev, _ = strand_lengths(model, state, names, qs[::-1], face_names)
    d = np.abs(L - L_rev[::-1]).max()
    print(f"forward vs reverse pose order: max |dL| = {d:.3g} m, faces differ at {int((face != face_rev[::-1]).sum())}")
    if not d < ORDER_TOL or np.any(face != face_rev[::-1]):
        raise SystemExit("OpenSim's paths depend on the pose order")
    print(f"faces: smallest |mean local z| of the two tangent points where wrapped = {zmin * 1e3:.3g} mm")
    if args.poses:
        d = np.abs(L - L_old).max()
        print(f"lengths vs {args.poses}: max |dL| = {d:.3g} m")
        if not d <= POSES_TOL:
            raise SystemExit(f"the lengths differ from those of {args.poses} by more than {POSES_TOL:g} m")

    with open(args.out, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["pose", "source"] + [f"q{i}" for i in range(12)] + [f"{n}_m" for n in names]
                   + [f"{n}_face" for n in face_names])
        for (pose, source, q), row, f in zip(poses, L, face):
            w.writerow([pose, source] + ["%.17g" % v for v in q] + ["%.17g" % v for v in row] + [str(v) for v in f])
    counts = {}
    for _, s, _ in poses:
        counts[s] = counts.get(s, 0) + 1
    print(f"wrote {args.out}: {len(poses)} poses x {len(names)} strands ({counts})", file=sys.stdout)
    for j, n in enumerate(face_names):
        print(f"  {n:6s} face +1: {int((face[:, j] == 1).sum()):3d}  -1: {int((face[:, j] == -1).sum()):3d}  "
              f"0: {int((face[:, j] == 0).sum()):3d}" + (
                  "  (+1 at " + ", ".join(p for (p, _, _), f in zip(poses, face[:, j]) if f == 1) + ")"
                  if n[:3] == "MCL" and np.any(face[:, j] == 1) else ""))


if __name__ == "__main__":
    main()
