"""Timing of MusclePaths.evaluate (13 musculotendon paths, wraps, exact dL/dq and d2L/dq2).

    python benchmarks/bench_muscles.py            # all figures
    python benchmarks/bench_muscles.py --quick    # fewer repetitions

Prints, at a few knee flexion angles (Lenhart pose, pf flexion 30 deg), the median wall time of
one ``evaluate`` with and without second derivatives, in two regimes:
* ``warm``: repeated at the same pose (the ellipsoid solve starts from its previous solution, as
  in the Newton iterations of an equilibrium solve);
* ``sweep``: consecutive poses 0.5 deg apart, back and forth over 5 deg (continuation, as in an
  isometric sweep);
and ``cold``: a fresh MusclePaths each call (no warm start available); and the isometric Hill solve
of the 13 muscles at those path lengths (full activation and passive).
The kinematics (``KneeKinematics.compute``) are evaluated once outside the timed region. BLAS/LAPACK
run single-threaded (``OPENBLAS_NUM_THREADS=1`` unless set).
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from knee3d.kinematics import KneeKinematics  # noqa: E402
from knee3d.muscle_parameters import load_muscle_set  # noqa: E402
from knee3d.muscles import HillModel, MusclePaths, MuscleSolveError, lenhart_pose_to_q  # noqa: E402


def median_time(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    rep = 20 if args.quick else 200
    ms = load_muscle_set()
    kin = KneeKinematics(ms.shank.mass_kg, ms.shank.center_of_mass)
    paths = MusclePaths(ms)
    hill = HillModel(ms)
    print(f"knee3d muscle-path benchmarks: median time of MusclePaths.evaluate (13 muscles; load average "
          f"{os.getloadavg()[0]:.2f})")
    for deg in (10.0, 45.0, 90.0):
        st = kin.compute(lenhart_pose_to_q(math.radians(deg), math.radians(30.0)))
        paths.evaluate(st)  # warm start
        wraps = [n for n, a in zip(paths.names, paths.evaluate(st).wrap_active) if a]
        t2 = median_time(lambda: paths.evaluate(st, second_order=True), rep)
        t1 = median_time(lambda: paths.evaluate(st, second_order=False), rep)
        # consecutive poses 0.5 deg apart, back and forth over deg .. deg + 5 (a sweep stays near deg)
        offsets = [min(i % 20, 20 - i % 20) * 0.5 for i in range(rep)]
        sweep = [kin.compute(lenhart_pose_to_q(math.radians(deg + o), math.radians(30.0))) for o in offsets]
        it = iter(sweep)
        ts = median_time(lambda: paths.evaluate(next(it), second_order=True), rep)
        try:
            tc = median_time(lambda: MusclePaths(ms).evaluate(st, second_order=True), max(5, rep // 10))
            cold = f"{tc * 1e3:7.3f} ms"
        except MuscleSolveError:
            cold = "  fails"  # near the GRA straight/wrapped transition (docs/muscles.md)
        L = paths.evaluate(st, second_order=False).length
        th1 = median_time(lambda: hill.solve(L, np.ones(13)), rep)
        th0 = median_time(lambda: hill.solve(L, np.zeros(13)), rep)
        print(f"  knee {deg:5.1f} deg  warm: 2nd order {t2 * 1e3:7.3f} ms, 1st order {t1 * 1e3:7.3f} ms"
              f" | sweep 2nd order {ts * 1e3:7.3f} ms | cold 2nd order {cold}"
              f" | Hill solve a=1 {th1 * 1e3:6.3f} ms, a=0 {th0 * 1e3:6.3f} ms"
              f" | active wraps: {', '.join(wraps) or '-'}")


if __name__ == "__main__":
    main()
