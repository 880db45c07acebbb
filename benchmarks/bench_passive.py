"""Timing of the passive knee, printed beside an FD-Jacobian scipy baseline measured in the same run.

    python benchmarks/bench_passive.py            # all figures
    python benchmarks/bench_passive.py --quick    # fewer repetitions
    python benchmarks/bench_passive.py --smoke    # every figure once at tiny sizes (a test that it runs)

Figures: one warm-started passive equilibrium (Newton with the exact Jacobian, started from the
solution at a neighbouring angle 1 deg away), the same solve with scipy.optimize.root (MINPACK
hybr, finite-difference Jacobian, same start and same scaled residual), one residual+Jacobian
evaluation, and a 0-90 deg passive sweep at 1 deg steps (91 angles, continuation). BLAS/LAPACK run
single-threaded (``OPENBLAS_NUM_THREADS=1`` unless set): the figures are for one core.
``--smoke`` runs the same code once at tiny sizes (30 deg only, one repeat, a 3-angle sweep): it
checks that the benchmark runs, its figures mean nothing.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import root  # noqa: E402

from knee3d import PassiveKnee, TibialLoad, load_parameters, passive_path, solve_equilibrium  # noqa: E402
from knee3d.equilibrium import FREE  # noqa: E402

PRELOAD = TibialLoad(compression_N=20.0)
SCALE = np.array([1, 1, 1, 20, 20])


def timeit(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, one repeat: that it runs, not how fast")
    args = ap.parse_args()
    rep = 1 if args.smoke else 5 if args.quick else 30
    knee = PassiveKnee(load_parameters())
    data = knee.create_data()  # the warm starts of every solve and residual below (one chain, as a solver's)
    print(f"knee3d passive-knee benchmarks (median of repeats; load average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cores; OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']})")
    for deg in (30.0,) if args.smoke else (30.0, 60.0):
        phi = np.radians(deg)
        start = solve_equilibrium(knee, np.radians(deg - 1.0), PRELOAD).q[FREE]
        t_res, _ = timeit(lambda: knee.residual(start, phi, PRELOAD, data=data), rep * 10)
        t_new, r = timeit(lambda: solve_equilibrium(knee, phi, PRELOAD, x0=start, data=data), rep)
        nfev = {"n": 0}

        def f(y):
            nfev["n"] += 1
            return SCALE * knee.residual(y, phi, PRELOAD, derivatives=False, data=data)[0]

        def scipy_solve():
            nfev["n"] = 0
            return root(f, start, method="hybr", options={"xtol": 1e-12})

        t_sci, s = timeit(scipy_solve, rep)
        agree = np.abs(s.x - r.q[FREE]).max()
        print(f"  flexion {deg:4.0f} deg  residual+Jacobian {t_res * 1e3:6.3f} ms | "
              f"warm Newton {t_new * 1e3:6.2f} ms ({r.iterations} it, converged={r.converged}) | "
              f"scipy hybr FD-Jacobian {t_sci * 1e3:6.2f} ms ({nfev['n']} fev, success={s.success}) | "
              f"max |x_newton - x_scipy| {agree:.1e}")
    angles = np.arange(0, 3 if args.smoke else 91, 1.0)
    t_sweep, sw = timeit(lambda: passive_path(knee, angles), 1 if args.quick or args.smoke else 3)
    ok = sum(r.converged for r in sw.results)
    print(f"  {angles[0]:g}-{angles[-1]:g} deg passive sweep, {len(angles)} angles: {t_sweep:.3f} s ({ok}/{len(angles)} converged, "
          f"{t_sweep / len(angles) * 1e3:.2f} ms per angle)")

    def scipy_sweep():
        x = solve_equilibrium(knee, 0.0, PRELOAD).q[FREE]
        n_ok = 0
        for a in angles:
            phi = np.radians(a)
            s = root(lambda y: SCALE * knee.residual(y, phi, PRELOAD, derivatives=False, data=data)[0], x, method="hybr",
                     options={"xtol": 1e-12})
            if s.success:
                x, n_ok = s.x, n_ok + 1
        return n_ok

    t_ss, n_ok = timeit(scipy_sweep, 1)
    print(f"  same sweep with scipy hybr FD-Jacobian: {t_ss:.3f} s ({n_ok}/{len(angles)} succeeded)")


if __name__ == "__main__":
    main()
