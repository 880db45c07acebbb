"""Command line: ``knee3d view`` — a 3-D view of solved isometric states (docs/viewer.md).

    knee3d view --task extension --flexion 60                 # opens the scene in the browser
    knee3d view --task extension --flexion 30 --html v.html   # writes a self-contained static page
    knee3d view --task flexion --flexion 0:90:5 --html s.html # several angles: an animation over them
    knee3d view --task extension --flexion 60 --serve         # live meshcat server (until Ctrl-C)

One angle prints the numbers of its state; several print one table row per angle. Exit status as the
other commands: 0 success, 1 input refused, 2 a command line that does not parse, 3 some angle did not
converge (an animation still shows the converged ones).
"""

from __future__ import annotations

import sys
import tempfile
import time
import webbrowser
from pathlib import Path

import numpy as np

from .cli_common import (COCONTRACTION, EXIT_NOT_CONVERGED, EXIT_OK, ISOMETRIC_KERNELS, add_flexion,
                         add_isometric_options, add_run_options, add_task, check_out_file, describe_angles,
                         isometric_inputs, isometric_knee, isometric_range)
from .errors import Knee3dError

DEFAULT_FLEXION_DEG = 60.0


def register(sub) -> None:
    """Add the ``view`` sub-command to the knee3d argument parser's sub-parsers ``sub``."""
    from .outputs.viewer import CAMERAS
    sp = sub.add_parser("view", help="3-D view of solved isometric states (meshcat: browser or static HTML)",
                        description="Solve the isometric task and show the knee: bones, articular surfaces, "
                                    "ligaments coloured by tension, muscle paths, contact points, forces and "
                                    "contact patches, the pad force (docs/viewer.md). One angle shows its state; "
                                    "several angles an animation over them.")
    add_task(sp)
    # --sweep was the animation's option: an old spelling of --flexion with several angles
    add_flexion(sp, f"{DEFAULT_FLEXION_DEG:g}", "isometric", "flexion angle(s), deg, one for a still view, several "
                "for an animation", aliases=("--angles", "--sweep"))
    sp.add_argument("--html", default=None, metavar="FILE",
                    help="write the scene as a self-contained static HTML file (default: a page in the temp "
                         "folder, opened in the browser)")
    sp.add_argument("--no-browser", action="store_true", help="do not open a browser")
    sp.add_argument("--serve", action="store_true",
                    help="show the scene in a live meshcat server (runs until Ctrl-C) instead of a static page")
    sp.add_argument("--camera", default="joint", choices=list(CAMERAS), help="initial view (default %(default)s)")
    COCONTRACTION.add(sp)
    add_isometric_options(sp)
    add_run_options(sp)
    sp.set_defaults(func=cmd_view)


def _angles(args) -> np.ndarray:
    angles = isometric_range(args)
    if args.flexion_option == "--sweep" and len(angles) < 2:
        raise Knee3dError(f"--sweep {args.flexion!r}: an animation needs at least two angles")
    return angles


def cmd_view(args) -> int:
    from .experiments.isometric import isometric_sweep
    from .isometric import IsometricTask
    from .outputs.viewer import KneeScene, summarize
    rep = args.reporter
    angles = _angles(args)
    html = check_out_file("--html", args.html, force=args.force) if args.html else None
    inputs = isometric_inputs(args)
    rep.kernels(ISOMETRIC_KERNELS)
    knee = isometric_knee(args, inputs)
    with rep.phase(f"{args.task} states {describe_angles(angles)}", len(angles)) as cb:
        sweep = isometric_sweep(knee, IsometricTask(args.task, args.cocontraction), angles, progress=cb)
    good = [r for r in sweep.results if r.converged and r.state is not None]
    bad = [(a, r.message) for a, r in zip(angles, sweep.results) if not (r.converged and r.state is not None)]
    for a, message in bad:
        print(f"knee3d: not converged at {a:g} deg: {message}", file=sys.stderr)
    if not good:
        return EXIT_NOT_CONVERGED
    still = len(angles) == 1
    if not rep.quiet:
        if still:
            s = summarize(knee, good[0])
            print(s.title)
            for name, val in s.rows:
                print(f"  {name:14s} {val}")
        else:
            print(sweep_table(knee, args.task, good))

    def draw(scene):
        return scene.show(good[0]) if still else scene.animate(good)

    code = EXIT_NOT_CONVERGED if bad else EXIT_OK
    if args.serve:
        _serve(knee, draw, args)
        return code
    path = html if html is not None else _temp_page(args, angles)
    draw(KneeScene(knee, camera=args.camera)).save_html(path)
    print(f"wrote {path}")
    if not args.no_browser and not webbrowser.open(path.resolve().as_uri(), new=2):
        print(f"no browser found: open {path} in one", file=sys.stderr)
    return code


def sweep_table(knee, task: str, results, top: int = 3) -> str:
    """One row per solved state (flexion, torque, pad, contact and patellar ligament forces, N and N m,
    and the ``top`` most loaded ligaments): the text table of an animation."""
    names = list(knee.params.ligament_names) + [s.name for s in knee.pf_geometry.stabilizers]
    head = (f"{'flexion':>7s} {'torque':>7s} {'pad':>6s} {'TF med':>6s} {'TF lat':>6s} {'PF':>6s} {'pat.lig':>7s}"
            f"  ligaments (N)")
    units = f"{'deg':>7s} {'N m':>7s} {'N':>6s} {'N':>6s} {'N':>6s} {'N':>6s} {'N':>7s}"
    lines = [f"{task}: {len(results)} solved states", head, units]
    for r in results:
        st = r.state
        tensions = np.concatenate([st.ligaments.tensions, st.stabilizers.tensions])
        order = [i for i in np.argsort(-tensions) if tensions[i] > 0][:top]
        ligs = ", ".join(f"{names[i]} {tensions[i]:.0f}" for i in order) or "none taut"
        torque = r.torque_Nm if np.isfinite(r.torque_Nm) else float("nan")
        lines.append(f"{np.degrees(r.flexion_rad):7.0f} {torque:7.1f} {abs(st.pad_force_N):6.0f} "
                     f"{st.contact.force[0]:6.0f} {st.contact.force[1]:6.0f} {np.sum(st.pf_force):6.0f} "
                     f"{st.patellar_ligament_N:7.0f}  {ligs}")
    return "\n".join(lines)


def _temp_page(args, angles) -> Path:
    what = f"{angles[0]:g}" if len(angles) == 1 else f"{angles[0]:g}-{angles[-1]:g}"
    return Path(tempfile.gettempdir()) / f"knee3d-view-{args.task}-{what}.html"


def _serve(knee, draw, args):
    """Live meshcat server: draw, open, wait for Ctrl-C, stop the server."""
    import meshcat
    from .outputs.viewer import KneeScene
    vis = meshcat.Visualizer()
    try:
        draw(KneeScene(knee, vis, camera=args.camera))
        if args.html:
            Path(args.html).write_text(vis.static_html())
            print(f"wrote {args.html}")
        if not args.no_browser:
            webbrowser.open(vis.url(), new=2)
        print(f"meshcat scene at {vis.url()} (Ctrl-C to stop)")
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        proc = getattr(vis.window, "server_proc", None)
        if proc is not None:
            proc.kill()
            proc.wait()
