"""Timing of PathSet.evaluate: the 13 musculotendon paths (MusclePaths) and the 12 ligament paths of
the packaged knee (wraps, exact dL/dq and d2L/dq2), and the isometric Hill solve.

    python benchmarks/bench_muscles.py                        # all figures
    python benchmarks/bench_muscles.py --quick                # fewer repetitions
    python benchmarks/bench_muscles.py --smoke                # 45 deg only, 2 calls per median
    python benchmarks/bench_muscles.py --baseline OLD.py      # also an older knee3d/paths.py, same run

Prints, at a few knee flexion angles (Lenhart pose, patellar flexion 30 deg), the median wall time
of one ``evaluate`` with and without second derivatives, in three regimes:
* ``warm``: repeated at the same pose (each ellipsoid problem starts from its previous solution:
  one Newton step, as at the late iterates of an equilibrium solve);
* ``sweep``: consecutive poses 0.5 deg apart, back and forth over 5 deg (continuation, as in an
  isometric sweep);
* ``cold``: a fresh PathSet each call (no warm start: damped solver from the great-circle start);
and the number of ellipsoid problems solved per evaluation; for the muscles also the isometric
Hill solve of the 13 muscles at those path lengths (full activation and passive).
Each PathSet evaluates with one workspace (``PathSet.workspace()``: its warm starts), as in the
solvers. ``--baseline``: the same figures (warm at the same state object, first order, warm with a
new state object each call, so that nothing cached on the state (its body stack) is reused, and
sweep, new state objects) for a copy of an older ``knee3d/paths.py`` (e.g. ``git show
HEAD:knee3d/paths.py > /tmp/paths_old.py``), built from the same paths and timed call by call
alternately with the current module, so that both see the same machine load; the two are also
compared (max |L_new - L_old|, relative max |dL/dq| and |d2L/dq2| differences). ``--repeat``:
calls per median (default 300). ``--smoke``: the same code at 45 deg only, 2 calls per median
(1 cold call): it checks that the benchmark runs, its figures mean nothing.
The kinematics (``KneeKinematics.compute``) are evaluated outside the timed region. BLAS/LAPACK
run single-threaded (``OPENBLAS_NUM_THREADS=1`` unless set).
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from types import SimpleNamespace  # noqa: E402

import numpy as np  # noqa: E402

from knee3d import load_parameters  # noqa: E402
from knee3d.errors import WrapError  # noqa: E402
from knee3d.kinematics import KinematicState, KneeKinematics  # noqa: E402
from knee3d.ligaments import LigamentSet  # noqa: E402
from knee3d.muscle_parameters import load_muscle_set  # noqa: E402
from knee3d.muscles import HillModel, MusclePaths, MuscleSolveError, lenhart_pose_to_q  # noqa: E402
from knee3d.path_parameters import PathPoint, WrapAssignment  # noqa: E402
from knee3d.paths import PathSet, _segment_hits_ellipsoid  # noqa: E402

BODY = {0: "femur", 1: "tibia", 2: "patella"}


def fresh(state):
    """The same configuration as a new KinematicState (nothing cached on it, e.g. its body stack)."""
    return KinematicState(state.q, state.tibia, state.patella)


def median_time(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def alternate(fa, fb, repeat):
    """Median times of fa and fb called alternately (the same load for both)."""
    ta, tb = [], []
    for _ in range(repeat):
        t = time.perf_counter()
        fa()
        ta.append(time.perf_counter() - t)
        t = time.perf_counter()
        fb()
        tb.append(time.perf_counter() - t)
    return statistics.median(ta), statistics.median(tb)


def constructor_arguments(ps):
    """(names, paths, wrap_objects, chords) that rebuild the PathSet ps (with any paths module)."""
    by_path = {}
    objects = {}
    for w in ps._wraps:  # (path, ia, ib, wrap object, body, R0, c0, segment)
        by_path.setdefault(w[0], []).append(WrapAssignment(w[3].name, w[7]))
        objects[w[3].name] = w[3]
    paths = []
    for i, ids in enumerate(ps._point_index):
        pts = tuple(PathPoint(f"{i}-{k}", BODY[int(ps._body[j])], tuple(float(c) for c in ps._local[j]))
                    for k, j in enumerate(ids))
        paths.append(SimpleNamespace(points=pts, wraps=tuple(by_path.get(i, ()))))
    return ps.names, paths, tuple(objects.values()), ps.ellipsoid_chords


def load_baseline(path):
    # a module of the knee3d package (its relative imports resolve there), named after the file: numba's
    # cache of its kernels (next to the file) records that name
    spec = importlib.util.spec_from_file_location(f"knee3d._{Path(path).stem}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def ellipsoid_problems(ps, state):
    """Ellipsoid segments crossed (solved) at ``state``."""
    ws = ps.workspace()
    ps.evaluate(state, workspace=ws)
    return sum(bool(_segment_hits_ellipsoid(ws.u[j, 0], ws.u[j, 1], ps._wdims[j])) for j in ps._ell_wraps)


def bench_paths(label, make, kin, rep, baseline, hill=None, angles=(10.0, 45.0, 90.0), cold_rep=None):
    print(f" {label}")
    for deg in angles:
        st = kin.compute(lenhart_pose_to_q(math.radians(deg), math.radians(30.0)))
        paths = make()
        ws = paths.workspace()  # the warm starts (one per KneeData in the solvers)
        n_ell = ellipsoid_problems(paths, st)
        paths.evaluate(st, workspace=ws)
        t2 = median_time(lambda: paths.evaluate(st, second_order=True, workspace=ws), rep)
        t1 = median_time(lambda: paths.evaluate(st, second_order=False, workspace=ws), rep)
        offsets = [min(i % 20, 20 - i % 20) * 0.5 for i in range(rep)]
        sweep = [kin.compute(lenhart_pose_to_q(math.radians(deg + o), math.radians(30.0))) for o in offsets]
        it = iter(sweep)
        ts = median_time(lambda: paths.evaluate(next(it), second_order=True, workspace=ws), rep)
        try:
            tc = median_time(lambda: make().evaluate(st, second_order=True), cold_rep or max(5, rep // 10))
            cold = f"{tc * 1e3:7.3f} ms"
        except (WrapError, MuscleSolveError):
            cold = "  fails"  # near a straight/wrapped transition (docs/muscles.md)
        line = (f"  knee {deg:5.1f} deg ({n_ell} ellipsoid)  warm: 2nd order {t2 * 1e3:7.3f} ms, 1st order "
                f"{t1 * 1e3:7.3f} ms | sweep 2nd order {ts * 1e3:7.3f} ms | cold 2nd order {cold}")
        if hill is not None:
            L = paths.evaluate(st, second_order=False, workspace=ws).length
            th1 = median_time(lambda: hill.solve(L, np.ones(len(L))), rep)
            th0 = median_time(lambda: hill.solve(L, np.zeros(len(L))), rep)
            line += f" | Hill solve a=1 {th1 * 1e3:6.3f} ms, a=0 {th0 * 1e3:6.3f} ms"
        print(line)
        if baseline is not None:
            old = baseline.PathSet(*constructor_arguments(paths))
            new = make()
            wn, wo = new.workspace(), old.workspace()
            a, b = new.evaluate(st, workspace=wn), old.evaluate(st, workspace=wo)
            tn, to = alternate(lambda: new.evaluate(st, workspace=wn), lambda: old.evaluate(st, workspace=wo), rep)
            t1n, t1o = alternate(lambda: new.evaluate(st, False, workspace=wn),
                                 lambda: old.evaluate(st, False, workspace=wo), rep)
            # a new state object each call: the current module builds its body stack in the call
            tfn, tfo = alternate(lambda: new.evaluate(fresh(st), workspace=wn),
                                 lambda: old.evaluate(fresh(st), workspace=wo), rep)
            it_n, it_o = iter(sweep), iter(sweep)
            sn, so = alternate(lambda: new.evaluate(fresh(next(it_n)), workspace=wn),
                               lambda: old.evaluate(fresh(next(it_o)), workspace=wo), rep)
            a, b = new.evaluate(st, workspace=wn), old.evaluate(st, workspace=wo)
            dJ = np.abs(a.jacobian - b.jacobian).max() / max(np.abs(b.jacobian).max(), 1e-300)
            dH = np.abs(a.hessian - b.hessian).max() / max(np.abs(b.hessian).max(), 1e-300)
            print(f"      vs baseline (current vs old, old/current): warm 2nd order {tn * 1e3:7.3f} vs "
                  f"{to * 1e3:7.3f} ms (x{to / tn:4.2f}), 1st order {t1n * 1e3:7.3f} vs {t1o * 1e3:7.3f} ms "
                  f"(x{t1o / t1n:4.2f}), new state each call {tfn * 1e3:7.3f} vs {tfo * 1e3:7.3f} ms "
                  f"(x{tfo / tfn:4.2f}) | sweep {sn * 1e3:7.3f} vs {so * 1e3:7.3f} ms (x{so / sn:4.2f}) | "
                  f"max |dL| {np.abs(a.length - b.length).max():.1e} m, |d(dL/dq)| {dJ:.1e}, "
                  f"|d(d2L/dq2)| {dH:.1e} rel.")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--smoke", action="store_true", help="45 deg only, 2 calls per median: that it runs")
    ap.add_argument("--baseline", help="an older knee3d/paths.py to time beside the current one")
    ap.add_argument("--repeat", type=int, help="calls per median (default 300; --quick: 20; --smoke: 2)")
    args = ap.parse_args()
    rep = args.repeat or (2 if args.smoke else 20 if args.quick else 300)
    angles = (45.0,) if args.smoke else (10.0, 45.0, 90.0)
    cold = 1 if args.smoke else None  # fresh PathSets per median (default max(5, repeat // 10))
    baseline = load_baseline(args.baseline) if args.baseline else None
    params = load_parameters()
    ms = load_muscle_set()
    kin = KneeKinematics(params.shank.mass_kg, params.shank.com_m)
    print(f"knee3d path benchmarks: median time of PathSet.evaluate (load average {os.getloadavg()[0]:.2f})")
    bench_paths("13 muscles (MusclePaths)", lambda: MusclePaths(ms), kin, rep, baseline, HillModel(ms), angles, cold)
    ligaments = LigamentSet(params)
    bench_paths(f"{len(ligaments.names)} ligaments (LigamentSet.paths)",
                lambda: PathSet(*constructor_arguments(ligaments.paths)), kin, rep, baseline, angles=angles, cold_rep=cold)


if __name__ == "__main__":
    main()
