"""Regenerate the meshes of ``meshes/`` (packaged as ``knee3d/data/meshes``) (dev only).

* Anatomical meshes: the Lenhart et al. 2015 right-knee meshes (OpenSim JAM,
  opensim-jam-org/jam-resources and clnsmith/opensim-jam, Apache-2.0; keep the attribution) from the
  project's shared data folder, decimated with trimesh's quadric decimation (needs
  ``pip install fast-simplification``) to the face counts of ``TARGET_FACES``. They stay in their body
  frames (femur_distal_r = F, tibia_proximal_r = T, patella_r = P; metres).
* Articular surfaces of the knee: tessellated from the parameter files by
  ``knee3d.outputs.meshes.articular_meshes`` (the viewer calls the same function for the knee it shows),
  outlined by the decimated cartilage meshes written first.
* ``meshes/README.md``: what each file is, its frame, face count and source.

Usage:  python docs/scripts/make_meshes.py [--data DIR] [--params FILE] [--patellofemoral FILE] [--out DIR]
DIR defaults to the project's shared data folder (../shared/data/meshes beside the checkout); the
parameter files default to the packaged ones.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

from knee3d.outputs.meshes import ANATOMY, ARTICULAR, TriMesh, articular_meshes, write_mesh
from knee3d.parameters import load_parameters
from knee3d.patellofemoral import load_patellofemoral

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "meshes"
DEFAULT_OUT = ROOT / "meshes"

# faces after decimation: enough to recognise the anatomy (about 1-2 mm edges on the articular
# regions), small enough for a light static page (a few hundred kB in all)
TARGET_FACES = {"femur_bone": 6000, "tibia_bone": 3000, "fibula_bone": 1500, "patella_bone": 2500,
                "tibia_cartilage": 3000, "patella_cartilage": 2000}

ATTRIBUTION = ("Lenhart RL, Kaiser J, Smith CR, Thelen DG (2015) Prediction and validation of load-dependent "
               "behavior of the tibiofemoral and patellofemoral joints during movement. Ann Biomed Eng "
               "43:2675-2685. Meshes from OpenSim JAM (opensim-jam-org/jam-resources, clnsmith/opensim-jam), "
               "Apache License 2.0.")


def decimate(path: Path, faces: int) -> trimesh.Trimesh:
    m = trimesh.load_mesh(str(path))
    if len(m.faces) > faces:
        m = m.simplify_quadric_decimation(face_count=faces)
    m.merge_vertices()
    m.remove_unreferenced_vertices()
    return m


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder of the lenhart2015-R-*.stl meshes")
    ap.add_argument("--params", default=None, help="knee parameter TOML (default: packaged)")
    ap.add_argument("--patellofemoral", default=None, help="patellofemoral TOML (default: packaged)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    decimated = {}
    for name, (fname, body, kind) in ANATOMY.items():
        src = args.data / fname
        original = trimesh.load_mesh(str(src))
        m = decimate(src, TARGET_FACES[name])
        mesh = TriMesh(name, body, kind, np.asarray(m.vertices), np.asarray(m.faces))
        write_mesh(mesh, args.out / fname)
        decimated[name] = mesh
        edges = mesh.edge_lengths()
        rows.append((fname, body, f"{kind} (Lenhart 2015), decimated from {len(original.faces)} faces",
                     len(mesh.faces), float(np.median(edges))))
    params = load_parameters(args.params)
    pf = load_patellofemoral(args.patellofemoral)
    for mesh in articular_meshes(params, pf, decimated["tibia_cartilage"].vertices,
                                 decimated["patella_cartilage"].vertices):
        fname, body = ARTICULAR[mesh.name]
        write_mesh(mesh, args.out / fname)
        rows.append((fname, body, f"knee3d articular surface `{mesh.name}` (default knee)", len(mesh.faces),
                     float(np.median(mesh.edge_lengths()))))
    frames = {"femur": "F = femur_distal_r", "tibia": "T = tibia_proximal_r", "patella": "P = patella_r"}
    lines = [
        "# knee3d meshes",
        "",
        "WRITTEN BY `docs/scripts/make_meshes.py`; do not edit by hand. Packaged as `knee3d/data/meshes`",
        "(a link to this folder). Binary STL, metres, in the model's body frames (right knee, x anterior,",
        "y proximal, z lateral): F = Lenhart 2015 `femur_distal_r`, T = `tibia_proximal_r`, P = `patella_r`",
        "(see `docs/model.md`). The viewer (`knee3d view`, `docs/viewer.md`) draws them; the coal cross-check",
        "(`tests/test_coal_crosscheck.py`) queries the articular ones.",
        "",
        "* `lenhart2015-R-*`: anatomical meshes for context, decimated with trimesh (quadric decimation).",
        f"  Source and licence: {ATTRIBUTION}",
        "* `knee3d-*`: the model's own articular surfaces for the packaged default knee, tessellated from",
        "  `knee3d/data/default.toml` (condyle ellipsoids, plateau planes) and `knee3d/data/patellofemoral.toml`",
        "  (groove quartics, facet planes) by `knee3d.outputs.meshes.articular_meshes`; every vertex lies on",
        "  the model surface. Plateau and facet outlines: convex hull of the (decimated) cartilage mesh of",
        "  that compartment projected on the plane. The viewer tessellates the knee it shows with the same",
        "  function, so a knee loaded with `--params` is drawn with its own surfaces.",
        "",
        "| file | frame | what | faces | median edge (mm) |",
        "|---|---|---|---|---|",
    ]
    for fname, body, what, nf, edge in rows:
        lines.append(f"| `{fname}` | {frames[body]} | {what} | {nf} | {1e3 * edge:.2f} |")
    (args.out / "README.md").write_text("\n".join(lines) + "\n")
    for fname, *_ in rows:
        print(f"wrote {args.out / fname}")
    print(f"wrote {args.out / 'README.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
