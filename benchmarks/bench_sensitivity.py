"""Speed of sensitivity studies, each figure beside a finite-difference baseline measured in the same run.

    python benchmarks/bench_sensitivity.py [--quick | --smoke] [--angle 30] [--samples 2]

1. Local sensitivities of every sweep column to all parameters of the packaged spaces
   (ligaments-contact + muscles: 33 parameters) at one angle of maximum extension: the implicit
   function theorem (no re-solve) against central finite differences of equilibria re-solved by
   Newton from the nominal solution (the same step), with the largest difference between the two.
2. Throughput of a Morris study (ligaments-contact, r trajectories, 0-90 deg in 10 deg steps): equilibria solved
   per second with 1 and 2 dask workers (local cluster, one thread per worker), against the same
   samples solved with scipy.optimize.root (hybr, finite-difference Jacobian, same start, same scaled
   residual; see bench_isometric.py) on the same workers, with the Newton study's overhead per task
   from dask's task stream (bench_distributed.py: the same study on worker processes beside a serial
   run, per-task compute, overhead and dispatch gap, batch sizes).

The machine has 2 cores: with 2 workers nothing else should run (the load average is printed).
``--smoke`` runs the same code at tiny sizes: the first 2 parameters of each space, one build
timed, and the throughput on 1 dask worker for r = 2 (6 samples) x 2 angles (0, 10 deg), both
solvers: it checks that the benchmark runs, its figures mean nothing.
"""

import argparse
import os
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from knee3d.experiments.sensitivity.local import fd_sensitivities, local_sensitivities
from knee3d.experiments.sensitivity.model import ModelParameters
from knee3d.experiments.sensitivity.runner import StudySpec, local_cluster, run_study
from knee3d.experiments.sensitivity.solve import nominal_solution
from knee3d.experiments.sensitivity.space import ParameterSpace, resolve_space_path, space_from_dict


def packaged_space(model, name, first=None):
    """A packaged space (only its ``first`` parameters, after expanding its patterns, if given)."""
    import tomllib
    space = space_from_dict({"parameters": tomllib.loads(resolve_space_path(name).read_text())["parameters"]}, model)
    return space if first is None else replace(space, parameters=space.parameters[:first])


def combined_space(model, first=None):
    names = ("ligaments-contact", "muscles")
    if first is not None:
        return ParameterSpace(sum((packaged_space(model, name, first).parameters for name in names), ()))
    import tomllib
    entries = []
    for name in names:
        entries += tomllib.loads(resolve_space_path(name).read_text())["parameters"]
    return space_from_dict({"parameters": entries}, model)


def bench_local(model, angle, first=None, builds=10):
    space = combined_space(model, first)
    nominal = nominal_solution(model, "extension", (angle,))
    ift = local_sensitivities(model, space, nominal)
    fd = fd_sensitivities(model, space, nominal)
    a, b = ift.derivative[:, 0], fd.derivative[:, 0]
    scale = np.nanmax(np.abs(b), axis=0)
    ok = scale > 1e-6
    diff = np.nanmax(np.abs(a - b)[:, ok] / scale[ok])
    n = space.dimension
    print(f"local sensitivities, {n} parameters x {len(ift.columns)} columns at {angle:g} deg (extension):")
    print(f"  implicit function theorem: {ift.seconds:.2f} s ({ift.seconds / n * 1e3:.0f} ms per parameter, "
          f"{ift.evaluations} residual evaluations, no solve)")
    print(f"  FD of re-solved equilibria: {fd.seconds:.2f} s ({fd.seconds / n * 1e3:.0f} ms per parameter, "
          f"{2 * n} Newton solves, {fd.notes['newton_iterations']} iterations)  -> IFT {fd.seconds / ift.seconds:.1f}x")
    print(f"  largest |IFT - FD| / column scale: {diff:.1e}")
    t = time.perf_counter()
    for _ in range(builds):
        model.build()
    build = (time.perf_counter() - t) / builds
    print(f"  both build 2 perturbed knees per parameter: {2 * n} x {build * 1e3:.1f} ms = {2 * n * build:.2f} s of "
          "each figure")


def bench_throughput(model, samples, workers_list, first=None, angles=tuple(float(a) for a in range(0, 91, 10))):
    """``angles``: by default the extension sweep of the judged study."""
    from bench_distributed import task_stream_figures
    from dask.distributed import Client, get_task_stream
    space = packaged_space(model, "ligaments-contact", first)
    nominal = nominal_solution(model, "extension", angles)
    root = Path(tempfile.mkdtemp(prefix="knee3d-bench-"))
    print(f"throughput, Morris on ligaments-contact ({space.dimension} parameters, r = {samples}: "
          f"{samples * (space.dimension + 1)} samples x {len(angles)} angles):")
    try:
        for w in workers_list:
            cluster = local_cluster(w)
            client = Client(cluster)
            client.run(lambda: __import__("knee3d.experiments.sensitivity.solve"))  # imports done
            try:
                line = []
                for solver in ("newton", "hybr"):
                    spec = StudySpec("morris", "extension", angles, samples=samples, solver=solver)
                    with get_task_stream(client=client) as ts:
                        run = run_study(model, space, spec, root / f"{solver}-{w}", client=client, nominal=nominal,
                                        progress=False)
                    n = run.computed * len(angles)
                    ok = sum(r["converged"] is True for rows in run.rows.values() for r in rows)
                    figures = task_stream_figures(ts.data, run.seconds, w)
                    line.append((solver, n / run.seconds, run.seconds, ok, n, figures))
                (_, r1, t1, ok1, n1, f1), (_, r2, t2, ok2, n2, _) = line
                print(f"  {w} worker(s): Newton, exact Jacobian {r1:.1f} solves/s ({t1:.1f} s, {ok1}/{n1} converged)"
                      f" | scipy hybr FD-Jacobian {r2:.1f} solves/s ({t2:.1f} s, {ok2}/{n2} converged)"
                      f"  -> {r1 / r2:.1f}x")
                print(f"    (Newton: {f1[0]} tasks of one sample, {f1[1] * 1e3:.1f} ms compute and {f1[2] * 1e3:.1f} ms "
                      f"overhead per task (wall x workers - compute), bench_distributed.py)")
            finally:
                client.close()
                cluster.close()
    finally:
        shutil.rmtree(root, ignore_errors=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="one worker count only")
    ap.add_argument("--smoke", action="store_true",
                    help="2 parameters per space, 1 worker, 2 trajectories x 2 angles: that it runs, not how fast")
    ap.add_argument("--angle", type=float, default=30.0, help="angle of the local benchmark, deg")
    ap.add_argument("--samples", type=int, default=2, help="Morris trajectories of the throughput benchmark")
    args = ap.parse_args()
    model = ModelParameters.load()
    print(f"load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    t = time.perf_counter()
    if args.smoke:
        bench_local(model, args.angle, first=2, builds=1)
        bench_throughput(model, 2, (1,), first=2, angles=(0.0, 10.0))
    else:
        bench_local(model, args.angle)
        bench_throughput(model, args.samples, (1,) if args.quick else (1, 2))
    print(f"load average at end: {os.getloadavg()[0]:.2f}; total {time.perf_counter() - t:.0f} s")


if __name__ == "__main__":
    main()
