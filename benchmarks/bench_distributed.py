"""A sensitivity study on a ``dask.distributed`` cluster of worker processes: throughput and the
scheduler's overhead per task, beside the same study solved serially in this process.

    python benchmarks/bench_distributed.py [--quick | --smoke] [--samples 2] [--workers 1 2] [--batch-size 1 4]

The study is the Morris study of bench_sensitivity.py (ligaments-contact, r trajectories, the
extension sweep 0-90 deg in 10 deg steps), run by ``run_study`` as the CLI runs it with
``--workers N``: a ``LocalCluster`` of N worker processes (``processes=True``, one thread each; the
study's context reaches each worker once, through a worker plugin; a task is one batch of samples).
Per run: solves per second, and from dask's task stream (``get_task_stream``: when each task
computed on its worker):

* compute: the mean (and median) time a task spent in ``run_batch`` on its worker (a worker's
  first task also loads the compiled kernels from numba's cache);
* overhead per task: (wall time x workers - sum of the tasks' compute) / tasks, i.e. the worker time
  per task not spent solving (dispatch, (de)serialization, result transfer, the client's writes,
  the workers' start-up and idle tail of the run);
* gap: the mean time between one task's end and the next one's start on the same worker (the
  scheduler's dispatch latency seen by a busy worker).

The machine has 2 cores: with 2 workers nothing else should run (the load average is printed).
``--smoke`` runs the same code at tiny sizes: the first 2 parameters of the space, r = 2 (6
samples) x 2 angles (0, 10 deg), serially and on 1 worker process in batches of 2 (3 tasks): it
checks that the benchmark runs, its figures mean nothing.
"""

import argparse
import os
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from knee3d.experiments.sensitivity.model import ModelParameters
from knee3d.experiments.sensitivity.runner import StudySpec, local_cluster, run_study
from knee3d.experiments.sensitivity.solve import nominal_solution
from knee3d.experiments.sensitivity.space import resolve_space_path, space_from_dict

ANGLES = tuple(float(a) for a in range(0, 91, 10))


def morris_space(model, first=None):
    """The ligaments-contact space (only its ``first`` parameters, after expanding its patterns, if given)."""
    import tomllib
    space = space_from_dict({"parameters": tomllib.loads(resolve_space_path("ligaments-contact").read_text())
                             ["parameters"]}, model)
    return space if first is None else replace(space, parameters=space.parameters[:first])


def task_stream_figures(records, wall_s, workers, first=False):
    """(tasks, mean compute s, overhead per task s, mean gap s) from dask task-stream records; with
    ``first`` also (median compute s, the compute of each worker's first task s, mean)."""
    spans = {}
    compute = []
    for rec in records:
        for ss in rec.get("startstops", ()):
            if ss["action"] == "compute":
                compute.append(ss["stop"] - ss["start"])
                spans.setdefault(rec.get("worker"), []).append((ss["start"], ss["stop"]))
    n = len(compute)
    if n == 0:
        return (0, float("nan"), float("nan"), float("nan")) + ((float("nan"), float("nan")) if first else ())
    gaps = []
    for s in spans.values():
        s.sort()
        gaps += [b[0] - a[1] for a, b in zip(s, s[1:])]
    overhead = (wall_s * workers - sum(compute)) / n
    out = (n, float(np.mean(compute)), overhead, float(np.mean(gaps)) if gaps else float("nan"))
    if first:
        out += (float(np.median(compute)), float(np.mean([min(s)[1] - min(s)[0] for s in spans.values()])))
    return out


def run_on_cluster(model, space, spec, nominal, folder, workers, batch_size=1):
    """One study on a fresh local cluster: (run, tasks, compute, overhead, gap)."""
    from dask.distributed import Client, get_task_stream
    cluster = local_cluster(workers)
    client = Client(cluster)
    try:
        client.run(lambda: __import__("knee3d.experiments.sensitivity.solve"))  # imports done before timing
        with get_task_stream(client=client) as ts:
            run = run_study(model, space, spec, folder, client=client, nominal=nominal, progress=False,
                            batch_size=batch_size)
        return (run, *task_stream_figures(ts.data, run.seconds, workers, first=True))
    finally:
        client.close()
        cluster.close()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="two trajectories, 2 workers, batches of 1 only")
    ap.add_argument("--smoke", action="store_true",
                    help="2 parameters, 2 trajectories x 2 angles, 1 worker, batches of 2: that it runs, not how fast")
    ap.add_argument("--samples", type=int, default=2, help="Morris trajectories")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--batch-size", type=int, nargs="+", default=[1, 4])
    args = ap.parse_args()
    samples, workers_list, batches = args.samples, args.workers, args.batch_size
    first, angles = None, ANGLES
    if args.quick:
        samples, workers_list, batches = 2, [2], [1]
    if args.smoke:
        samples, workers_list, batches, first, angles = 2, [1], [2], 2, (0.0, 10.0)
    print(f"load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    t_all = time.perf_counter()
    model = ModelParameters.load()
    space = morris_space(model, first)
    nominal = nominal_solution(model, "extension", angles)
    spec = StudySpec("morris", "extension", angles, samples=samples)
    n_samples = samples * (space.dimension + 1)
    print(f"Morris on ligaments-contact ({space.dimension} parameters, r = {samples}: {n_samples} samples x "
          f"{len(angles)} angles = {n_samples * len(angles)} equilibria)")
    root = Path(tempfile.mkdtemp(prefix="knee3d-bench-dist-"))
    try:
        serial = run_study(model, space, spec, root / "serial", nominal=nominal, progress=False)
        n = serial.computed * len(angles)
        print(f"  serial, this process: {n / serial.seconds:.1f} solves/s ({serial.seconds:.2f} s, "
              f"{serial.seconds / serial.computed * 1e3:.1f} ms per sample)")
        for w in workers_list:
            for b in batches:
                run, tasks, compute, overhead, gap, median, first = run_on_cluster(model, space, spec, nominal,
                                                                                   root / f"w{w}-b{b}", w, b)
                n = run.computed * len(angles)
                ok = sum(r["converged"] is True for rows in run.rows.values() for r in rows)
                print(f"  {w} worker process(es), batches of {b}: {n / run.seconds:.1f} solves/s "
                      f"({run.seconds:.2f} s, {ok}/{n} converged); {tasks} tasks, compute {compute * 1e3:.1f} ms "
                      f"per task (median {median * 1e3:.1f} ms; a worker's first {first * 1e3:.0f} ms: it loads "
                      f"the compiled kernels), overhead {overhead * 1e3:.1f} ms per task "
                      f"({overhead / (compute + overhead) * 100:.0f} % of a worker's time), "
                      f"gap between tasks {gap * 1e3:.2f} ms")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"load average at end: {os.getloadavg()[0]:.2f}; total {time.perf_counter() - t_all:.0f} s")


if __name__ == "__main__":
    main()
