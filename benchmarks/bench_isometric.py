"""Timing of the isometric equilibrium (maximum extension), beside an FD-Jacobian scipy baseline.

    python benchmarks/bench_isometric.py [--quick]

Figures: one warm-started isometric equilibrium (Newton with the exact Jacobian from the solution
1 deg away), the same solve with scipy.optimize.root (hybr, finite-difference Jacobian, same start,
same scaled residual), one residual + Jacobian evaluation, and a 91-angle extension sweep (0-90 deg).
"""

import argparse
import statistics
import time

import numpy as np
from scipy.optimize import root

from knee3d import load_parameters
from knee3d.experiments.isometric import isometric_sweep, solve_first_angle
from knee3d.isometric import IsometricKnee, IsometricTask, solve_isometric
from knee3d.muscle_parameters import load_muscle_set
from knee3d.patellofemoral import load_patellofemoral


def median_time(fn, n):
    ts = []
    out = None
    for _ in range(n):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    rep = 3 if args.quick else 10
    knee = IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())
    task = IsometricTask("extension")
    base = solve_first_angle(knee, task, np.radians(44.0))
    act = base.state.activation
    phi = np.radians(45.0)
    t_eval, _ = median_time(lambda: knee.evaluate(base.z, phi, act), rep * 5)
    t_new, r = median_time(lambda: solve_isometric(knee, task, phi, base.z, activation=act), rep)
    nfev = {"n": 0}

    def f(z):
        nfev["n"] += 1
        return knee.scale * knee.evaluate(z, phi, act, derivatives=False)[0]

    def scipy_solve():
        nfev["n"] = 0
        return root(f, base.z, method="hybr", options={"xtol": 1e-12})

    t_sci, s = median_time(scipy_solve, rep)
    print("knee3d isometric benchmarks (maximum extension, median of repeats)")
    print(f"  residual + exact Jacobian: {t_eval * 1e3:.2f} ms")
    print(f"  warm-started equilibrium at 45 deg: {t_new * 1e3:.1f} ms ({r.iterations} it, converged={r.converged})")
    print(f"  scipy hybr FD-Jacobian, same start: {t_sci * 1e3:.1f} ms ({nfev['n']} fev, success={s.success}, "
          f"max |dz| vs Newton {np.abs(s.x - r.z).max():.1e})")
    t_sw, sw = median_time(lambda: isometric_sweep(knee, task, np.arange(0, 91, 1.0)), 1)
    ok = sum(x.converged for x in sw.results)
    print(f"  91-angle extension sweep: {t_sw:.2f} s ({ok}/91 converged)")


if __name__ == "__main__":
    main()
