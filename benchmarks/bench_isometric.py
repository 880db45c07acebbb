"""Timing of the isometric equilibrium, beside an FD-Jacobian scipy baseline measured in the same run.

    python benchmarks/bench_isometric.py [--quick | --smoke] [--task extension|flexion|both]

Figures (median of repeats, one core, compiled kernels already cached):
* per component at one pose (45 deg, maximum extension): kinematics, ligaments, tibiofemoral
  contact, patellar stabilizers, muscle paths (with and without second derivatives), Hill solve,
  patellofemoral contact, and the whole residual + exact Jacobian by the elements' methods
  (with their outputs) and by the model's compiled assembly (``knee3d.chain``: what Newton iterates on);
* one warm-started isometric equilibrium (Newton with the exact Jacobian from the solution 1 deg
  away; its Newton steps compiled together with the assembly), the same with Newton's loop in
  Python on the compiled assembly and with every evaluation by the elements' methods, and the same
  solve with scipy.optimize.root (hybr, finite-difference Jacobian, same start, same scaled residual);
* a 91-angle sweep (0-90 deg, continuation, ``isometric_sweep``) and the same 91 angles solved by
  scipy hybr, each from the previous angle's scipy solution (secant predictor as the sweep),
  with the activation of the Newton sweep at that angle.
The load average is printed: on a busy machine the figures are not comparable. BLAS/LAPACK run
single-threaded (``OPENBLAS_NUM_THREADS=1`` unless set): the benchmark is for one core, and on
2 shared cores OpenBLAS's threads make the small dense solves many times slower.
``--smoke`` runs the same code at tiny sizes (one repeat, both tasks, 3-angle sweeps 44-46 deg):
it checks that the benchmark runs, its figures mean nothing.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import root  # noqa: E402

from knee3d import load_parameters  # noqa: E402
from knee3d.experiments.isometric import isometric_sweep, solve_first_angle  # noqa: E402
from knee3d.isometric import IsometricKnee, IsometricTask, solve_isometric  # noqa: E402
from knee3d.muscle_parameters import load_muscle_set  # noqa: E402
from knee3d.patellofemoral import load_patellofemoral  # noqa: E402
from knee3d.equilibrium import SolverOptions  # noqa: E402
from knee3d.problems import EquilibriumProblem  # noqa: E402


@contextlib.contextmanager
def _variant(name):
    """The solver without its compiled Newton ("loop": Newton's own loop on the compiled assembly) or
    without any compiled assembly ("elements"), for timing beside the default in the same run."""
    saved = EquilibriumProblem.compiled_newton, EquilibriumProblem.solver_evaluate
    EquilibriumProblem.compiled_newton = lambda self, data, z, options: None
    if name == "elements":
        EquilibriumProblem.solver_evaluate = lambda self, data, z: self.evaluate(data, z, compiled=False)
    try:
        yield
    finally:
        EquilibriumProblem.compiled_newton, EquilibriumProblem.solver_evaluate = saved


def median_time(fn, n):
    ts = []
    out = None
    for _ in range(n):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


def components(knee, z, phi, act, rep):
    """Each element's own evaluation (warm: its workspace of one KneeData), then the whole residual
    and Jacobian of the problem (every element added into the accumulator)."""
    data = knee.create_data()
    ws = data.workspaces
    q = knee.q_from_z(z, phi)
    kin = knee.kinematics.compute(q, True, data=data.pin)
    tib = kin.tibia
    paths = knee.paths.evaluate(kin, workspace=ws["muscles"])
    problem = knee.problem(phi, act)
    rows = [
        ("kinematics (pinocchio + dJ/dq)", lambda: knee.kinematics.compute(q, True, data=data.pin)),
        (f"{len(knee.passive.ligaments.names)} ligaments (paths, wrapped where the source wraps)",
         lambda: knee.passive.ligaments.evaluate(kin, True, workspace=ws["ligaments"])),
        ("tibiofemoral contact", lambda: knee.passive.contact.evaluate(tib, True, False,
                                                                       workspace=ws["tibiofemoral_contact"])),
        ("2 patellar stabilizers", lambda: knee.stabilizers.evaluate(kin, True, workspace=ws["patellar_stabilizers"])),
        ("muscle paths, 2nd order", lambda: knee.paths.evaluate(kin, second_order=True, workspace=ws["muscles"])),
        ("muscle paths, 1st order", lambda: knee.paths.evaluate(kin, second_order=False, workspace=ws["muscles"])),
        ("Hill solve (13 muscles)", lambda: knee.hill.solve(paths.length, act)),
        ("patellofemoral contact", lambda: knee.pf.evaluate(kin, True, workspace=ws["patellofemoral_contact"])),
        ("evaluate: residual + exact Jacobian", lambda: problem.evaluate(data, z)),
        ("evaluate: residual only", lambda: problem.evaluate(data, z, derivatives=False)),
        ("  the same, compiled assembly (no outputs)", lambda: problem.evaluate(data, z, outputs=False)),
        ("  residual only, compiled assembly", lambda: problem.evaluate(data, z, derivatives=False, outputs=False)),
    ]
    print("  components at 45 deg (median):")
    for name, fn in rows:
        fn()
        t, _ = median_time(fn, rep)
        print(f"    {name:38s} {t * 1e3:8.3f} ms")


def scipy_sweep(knee, task, sweep):
    """The sweep's angles by scipy hybr (FD Jacobian), outward from 45 deg as the sweep, each start
    a secant prediction through the two previous scipy solutions; activation as the Newton sweep."""
    opts = SolverOptions()
    order = np.argsort(sweep.flexion_deg)
    start = float(np.radians(45.0))
    seed = next(r for r in sweep.results if abs(r.flexion_rad - start) < 1e-9 and r.converged)
    n_ok, n_fev = 0, 0
    for side in ([i for i in order if sweep.flexion_deg[i] >= 45.0],
                 [i for i in order[::-1] if sweep.flexion_deg[i] < 45.0]):
        hist = [(seed.flexion_rad, seed.z.copy())]
        for i in side:
            res = sweep.results[i]
            if res.state is None:
                continue
            phi, act = res.flexion_rad, res.state.activation
            (a1, z1) = hist[-1]
            z0 = z1 if len(hist) < 2 or abs(a1 - hist[-2][0]) < 1e-12 else \
                z1 + (z1 - hist[-2][1]) * (phi - a1) / (a1 - hist[-2][0])

            data = knee.create_data()

            def f(z):
                try:
                    return knee.scale * knee.evaluate(z, phi, act, derivatives=False, data=data)[0]
                except Exception:  # noqa: BLE001 - a failed evaluation is a large residual for hybr
                    return np.full(15, 1e6)

            s = root(f, z0, method="hybr", options={"xtol": 1e-12})
            n_fev += s.nfev
            r = f(s.x) / knee.scale
            if s.success and knee.converged(r, opts):
                n_ok += 1
                hist.append((phi, s.x.copy()))
    return n_ok, n_fev


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repeats; extension only")
    ap.add_argument("--smoke", action="store_true",
                    help="one repeat, 3-angle sweeps: that it runs, not how fast")
    ap.add_argument("--task", choices=("extension", "flexion", "both"), default="both")
    args = ap.parse_args()
    rep = 1 if args.smoke else 3 if args.quick else 10
    tasks = ("extension",) if args.quick and args.task == "both" else \
        (("extension", "flexion") if args.task == "both" else (args.task,))
    t0 = time.perf_counter()
    knee = IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())
    print(f"knee3d isometric benchmarks (median of repeats; load average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cores; OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}; building the knee "
          f"took {time.perf_counter() - t0:.2f} s)")
    for name in tasks:
        task = IsometricTask(name)
        base = solve_first_angle(knee, task, np.radians(44.0))
        act = base.state.activation
        phi = np.radians(45.0)
        print(f" maximum {name}")
        if name == "extension":
            components(knee, base.z, phi, act, 2 if args.smoke else rep * 20)
        data = knee.create_data()
        t_new, r = median_time(lambda: solve_isometric(knee, task, phi, base.z, activation=act, data=data), rep)
        nfev = {"n": 0}

        def f(z):
            nfev["n"] += 1
            return knee.scale * knee.evaluate(z, phi, act, derivatives=False, data=data)[0]

        def scipy_solve():
            nfev["n"] = 0
            return root(f, base.z, method="hybr", options={"xtol": 1e-12})

        t_sci, s = median_time(scipy_solve, rep)
        print(f"  warm-started equilibrium at 45 deg: {t_new * 1e3:7.2f} ms ({r.iterations} it, "
              f"converged={r.converged})")
        for label, variant in (("Newton's loop in Python, compiled assembly", "loop"),
                               ("every evaluation by the elements' methods", "elements")):
            with _variant(variant):
                t_v, r_v = median_time(lambda: solve_isometric(knee, task, phi, base.z, activation=act, data=data),
                                       rep)
            print(f"    the same, {label}: {t_v * 1e3:7.2f} ms (max |dz| {np.abs(r_v.z - r.z).max():.1e})")
        print(f"  scipy hybr FD-Jacobian, same start: {t_sci * 1e3:7.2f} ms ({nfev['n']} fev, success={s.success}, "
              f"max |dz| vs Newton {np.abs(s.x - r.z).max():.1e})")
        # the sweep starts at 45 deg (isometric_sweep's default, the scipy sweep's seed) and goes both ways
        angles = np.arange(44, 47, 1.0) if args.smoke else np.arange(0, 91, 1.0)
        n, span = len(angles), f"{angles[0]:g}-{angles[-1]:g} deg"
        # one untimed sweep first: the first in a process loads the cached kernels of the paths it is the
        # first to take (restarts, the unloaded patella), a one-time cost of a few tenths of a second
        isometric_sweep(knee, task, angles)
        t_sw, sw = median_time(lambda: isometric_sweep(knee, task, angles), 1 if args.smoke or args.quick else 3)
        ok = sum(x.converged for x in sw.results)
        its = sum(x.iterations for x in sw.results)
        print(f"  {n}-angle {name} sweep ({span}): {t_sw:6.3f} s ({ok}/{n} converged, {its} Newton iterations, "
              f"{t_sw / n * 1e3:.2f} ms per angle)")
        with _variant("elements"):
            t_se, _ = median_time(lambda: isometric_sweep(knee, task, angles), 1 if args.smoke or args.quick else 3)
        print(f"    the same, every evaluation by the elements' methods: {t_se:6.3f} s")
        t_ss, (n_ok, n_fev) = median_time(lambda: scipy_sweep(knee, task, sw), 1)
        print(f"  same {n} angles with scipy hybr FD-Jacobian: {t_ss:6.3f} s ({n_ok}/{n} succeeded, {n_fev} fev)")


if __name__ == "__main__":
    main()
