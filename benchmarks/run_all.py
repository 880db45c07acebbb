"""All knee3d benchmarks in one command, one after the other (2 shared cores: never in parallel).

    python benchmarks/run_all.py            # full figures
    python benchmarks/run_all.py --quick    # fewer repeats (a few minutes less)
    python benchmarks/run_all.py --smoke    # every benchmark once at tiny sizes: that they run (~30 s)
    python benchmarks/run_all.py --cold-jit # also the one-time compile cost of the numba kernels

Measures the installed ``knee3d`` (``pip install -e .`` or a wheel): every benchmark runs in its own
process with the working directory in an empty temporary folder, so that no process imports a
source tree it happens to be started from; the package measured (its ``__file__`` and version, as
those processes import it) is printed first.

Runs, each in its own process (BLAS/LAPACK single-threaded, the figures are for one core):
* bench_passive.py: passive knee, warm-started equilibrium and a 91-angle sweep, each beside the
  scipy FD-Jacobian (hybr) baseline measured in the same run;
* bench_isometric.py: per-component times, the warm-started isometric equilibrium and 91-angle
  extension and flexion sweeps, each beside the scipy FD-Jacobian baseline;
* bench_muscles.py: muscle paths (warm, sweep, cold) and the Hill solve;
* bench_sensitivity.py: local sensitivities and Morris throughput beside their finite-difference /
  scipy baselines;
* bench_distributed.py: a Morris study on dask worker processes beside a serial run, with the
  scheduler's overhead per task;
then the first evaluation of an isometric knee in a fresh process (the cached numba kernels).
``--quick`` and ``--smoke`` are passed to every benchmark (``--smoke``: the same code paths at tiny
sizes, one repeat, 1 dask worker; its figures mean nothing). With ``--cold-jit`` the first
evaluation is also timed with an empty numba cache (what a fresh checkout pays once; later
processes load the cached kernels). Exits 1 if any of them fails.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
BENCHES = ("bench_passive.py", "bench_isometric.py", "bench_muscles.py", "bench_sensitivity.py",
           "bench_distributed.py")
PROBE = "import knee3d; print(knee3d.__file__); print(knee3d.__version__)"
COLD = """
import time
t0 = time.perf_counter()
import numpy as np
from knee3d import load_parameters
from knee3d.isometric import IsometricKnee
from knee3d.muscle_parameters import load_muscle_set
from knee3d.patellofemoral import load_patellofemoral
t1 = time.perf_counter()
knee = IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())
t2 = time.perf_counter()
z = np.zeros(15); z[5:11] = (0.045, -0.01, 0.004, 0.5, 0.0, 0.1); z[11:15] = (50.0, 50.0, 100.0, -10.0)
act = np.ones(13)
try:
    knee.evaluate(z, np.radians(45.0), act)
except Exception as exc:  # noqa: BLE001 - a pose that fails still compiled what it reached
    print("  (the probe pose failed:", type(exc).__name__, ")")
t3 = time.perf_counter()
print(f"  import {t1 - t0:.2f} s, build the knee {t2 - t1:.2f} s, first evaluate {t3 - t2:.2f} s")
"""


def env_one_core():
    env = dict(os.environ)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    return env


def run(cmd, env, cwd):
    t = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=cwd)
    return proc.returncode, time.perf_counter() - t


def measured_package(env, cwd):
    """(file, version) of the knee3d the benchmark processes import (same interpreter, environment
    and working directory); exits with a message if there is none."""
    proc = subprocess.run([sys.executable, "-c", PROBE], env=env, cwd=cwd, capture_output=True, text=True)
    if proc.returncode:
        last = (proc.stderr.strip().splitlines() or ["?"])[-1]
        sys.exit(f"knee3d is not importable by {sys.executable} ({last}): install it first, "
                 f"e.g. pip install -e {ROOT}")
    file, version = proc.stdout.splitlines()[-2:]
    return Path(file).resolve(), version


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="fewer repeats in every benchmark")
    mode.add_argument("--smoke", action="store_true",
                      help="every benchmark once at tiny sizes: that they run, the figures mean nothing")
    ap.add_argument("--cold-jit", action="store_true", help="time the numba compile with an empty cache")
    args = ap.parse_args()
    env = env_one_core()
    flag = ["--quick"] if args.quick else ["--smoke"] if args.smoke else []
    with tempfile.TemporaryDirectory(prefix="knee3d-bench-cwd-") as cwd:  # no source tree on sys.path
        file, version = measured_package(env, cwd)
        print(f"knee3d benchmarks: {sys.executable}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}",
              flush=True)
        print(f"measuring knee3d {version} at {file.parent}", flush=True)
        if not file.is_relative_to(ROOT):
            print(f"  (installed from elsewhere than this checkout, {ROOT}: its benchmarks measure that package)",
                  flush=True)
        failed = []
        for name in BENCHES:
            path = HERE / name
            if not path.exists():
                print(f"\n== {name}: not present, skipped", flush=True)
                continue
            print(f"\n== {' '.join([name] + flag)}", flush=True)
            rc, dt = run([sys.executable, str(path)] + flag, env, cwd)
            print(f"   ({name} took {dt:.1f} s{'' if rc == 0 else f', exit code {rc}'})", flush=True)
            if rc:
                failed.append(name)
        print("\n== cached numba kernels: first isometric evaluate in a fresh process", flush=True)
        if run([sys.executable, "-c", COLD], env, cwd)[0]:
            failed.append("cached-kernels probe")
        if args.cold_jit:
            with tempfile.TemporaryDirectory() as cache:
                print("\n== cold numba compile (empty NUMBA_CACHE_DIR): first isometric evaluate", flush=True)
                if run([sys.executable, "-c", COLD], dict(env, NUMBA_CACHE_DIR=cache), cwd)[0]:
                    failed.append("cold-compile probe")
    if failed:
        print(f"\nfailed: {', '.join(failed)}")
        sys.exit(1)


if __name__ == "__main__":
    main()
