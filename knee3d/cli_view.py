"""Command line: ``knee3d view`` — a 3-D view of solved isometric states (docs/viewer.md).

    knee3d view --task extension --flexion 60                 # opens the scene in the browser
    knee3d view --task extension --flexion 30 --html v.html   # writes a self-contained static page
    knee3d view --task flexion --sweep 0:90:5 --html s.html   # an animation over the sweep
    knee3d view --task extension --flexion 60 --serve         # live meshcat server (until Ctrl-C)

Exit status as the other commands: 0 success, 1 a knee3d error, 3 some angle did not converge (a
sweep still shows the converged ones).
"""

from __future__ import annotations

import sys
import tempfile
import time
import webbrowser
from pathlib import Path

import numpy as np

from .cli_common import (COCONTRACTION, EXIT_NOT_CONVERGED, EXIT_OK, add_isometric_options, add_task, isometric_knee,
                         parse_angles, progress)
from .errors import Knee3dError

DEFAULT_FLEXION_DEG = 60.0


def register(sub) -> None:
    """Add the ``view`` sub-command to the knee3d argument parser's sub-parsers ``sub``."""
    from .outputs.viewer import CAMERAS
    sp = sub.add_parser("view", help="3-D view of solved isometric states (meshcat: browser or static HTML)",
                        description="Solve the isometric task and show the knee: bones, articular surfaces, "
                                    "ligaments coloured by tension, muscle paths, contact points, forces and "
                                    "contact patches, the pad force (docs/viewer.md).")
    add_task(sp)
    which = sp.add_mutually_exclusive_group()
    which.add_argument("--flexion", type=float, default=None,
                       help=f"flexion angle, deg (default {DEFAULT_FLEXION_DEG:g})")
    which.add_argument("--sweep", default=None, help="animate over angles start:stop:step, deg (e.g. 0:90:5)")
    sp.add_argument("--html", default=None, help="write the scene as a self-contained static HTML file")
    sp.add_argument("--no-browser", action="store_true", help="do not open a browser")
    sp.add_argument("--serve", action="store_true",
                    help="show the scene in a live meshcat server (runs until Ctrl-C) instead of a static page")
    sp.add_argument("--camera", default="joint", choices=list(CAMERAS), help="initial view (default joint)")
    COCONTRACTION.add(sp)
    add_isometric_options(sp)
    sp.set_defaults(func=cmd_view)


def _angles(args) -> np.ndarray:
    from .experiments.isometric import MAX_FLEXION_DEG
    from .experiments.passive import check_flexion_angles
    if args.sweep is not None:
        angles = parse_angles(args.sweep)
        if len(angles) < 2:
            raise Knee3dError(f"--sweep {args.sweep!r}: an animation needs at least two angles")
    else:
        angles = np.array([DEFAULT_FLEXION_DEG if args.flexion is None else args.flexion])
    angles = check_flexion_angles(angles)
    if angles.max() > MAX_FLEXION_DEG:
        raise Knee3dError(f"isometric states cover 0-{MAX_FLEXION_DEG:g} deg of flexion, got {angles.max():g} deg")
    return angles


def cmd_view(args) -> int:
    from .experiments.isometric import isometric_sweep
    from .isometric import IsometricTask
    from .outputs.viewer import KneeScene, summarize
    angles = _angles(args)
    if not 0.0 <= args.cocontraction <= 1.0:
        raise Knee3dError(f"--cocontraction must lie in [0, 1], got {args.cocontraction}")
    knee = isometric_knee(args)
    with progress(len(angles), f"{args.task} states") as cb:
        sweep = isometric_sweep(knee, IsometricTask(args.task, args.cocontraction), angles, progress=cb)
    good = [r for r in sweep.results if r.converged and r.state is not None]
    bad = [(a, r.message) for a, r in zip(angles, sweep.results) if not (r.converged and r.state is not None)]
    for a, message in bad:
        print(f"knee3d: not converged at {a:g} deg: {message}", file=sys.stderr)
    if not good:
        return EXIT_NOT_CONVERGED
    for r in good:
        s = summarize(knee, r)
        print(s.title)
        for name, val in s.rows:
            print(f"  {name:14s} {val}")

    def draw(scene):
        return scene.show(good[0]) if args.sweep is None else scene.animate(good)

    code = EXIT_NOT_CONVERGED if bad else EXIT_OK
    if args.serve:
        _serve(knee, draw, args)
        return code
    path = Path(args.html) if args.html else _temp_page(args, angles)
    draw(KneeScene(knee, camera=args.camera)).save_html(path)
    print(f"wrote {path}")
    if not args.no_browser and not webbrowser.open(path.resolve().as_uri(), new=2):
        print(f"no browser found: open {path} in one", file=sys.stderr)
    return code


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
