"""This checkout's speed beside another git revision's, measured in one run on this machine.

    python benchmarks/compare_revisions.py                 # against fe1cedc (before the model/data split)
    python benchmarks/compare_revisions.py --baseline REV  # any revision of this repository
    python benchmarks/compare_revisions.py --rounds 3      # more alternations (default 2)

The baseline is checked out into a temporary git worktree (its numba kernels compile there once, a
minute or two). One timing script runs in both trees, alternately, each in a fresh process with BLAS
on one thread. The table gives the best of each tree's rounds:
* the isometric residual + exact Jacobian at 45 deg (maximum extension), with every element's
  outputs, and as Newton iterates on it (without them, where the tree has that choice);
* a warm-started isometric equilibrium at 45 deg from the 44 deg solution, the inner solvers' warm
  starts restored to their state there before every solve (so that both trees start alike);
* 91-angle isometric sweeps (0-90 deg) of both tasks;
* a passive equilibrium warm-started 1 deg away, and a 91-angle passive path.
Both trees' results must agree (torque at 45 deg, to 1e-6 N m) for the comparison to mean anything.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BASELINE = "fe1cedc"  # main before the model/data split (issue 11)

TIMING = r"""
import json, os, statistics, sys, time
import numpy as np
from knee3d import load_parameters
from knee3d.equilibrium import PassiveKnee, TibialLoad, solve_equilibrium
from knee3d.experiments.isometric import isometric_sweep
from knee3d.experiments.passive import passive_path
from knee3d.isometric import IsometricKnee, IsometricTask, solve_isometric
from knee3d.muscle_parameters import load_muscle_set
from knee3d.patellofemoral import load_patellofemoral

def med(f, n):
    ts = []
    for _ in range(n):
        t = time.perf_counter(); f(); ts.append(time.perf_counter() - t)
    return statistics.median(ts)

knee = IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())
new = hasattr(knee, "create_data")
task = IsometricTask("extension")
r44, r45 = isometric_sweep(knee, task, [44.0, 45.0]).results
act, phi = r45.state.activation, r45.flexion_rad
kw = {"data": knee.create_data()} if new else {}
knee.evaluate(r45.z, phi, act, **kw)
out = {"evaluate_ms": 1e3 * med(lambda: knee.evaluate(r45.z, phi, act, **kw), 400)}
# the evaluation the solver iterates on: without the elements' outputs where a tree has that choice
prob = knee.problem(phi, act) if new else None
try:
    prob.evaluate(kw["data"], r45.z, outputs=False)
    solver_eval = lambda: prob.evaluate(kw["data"], r45.z, outputs=False)
except (TypeError, AttributeError):
    solver_eval = lambda: knee.evaluate(r45.z, phi, act, **kw)
out["solver_evaluate_ms"] = 1e3 * med(solver_eval, 400)
# the warm solve starts every time from the inner solvers' state at the 44 deg solution (a snapshot
# restored before each solve, outside the timing): what a sweep's next angle starts from
knee.evaluate(r44.z, r44.flexion_rad, r44.state.activation, **kw)
snap = kw["data"].snapshot() if new else knee.warm_state()
restore = (lambda: kw["data"].restore(snap)) if new else (lambda: knee.set_warm_state(snap))
ts = []
for _ in range(150):
    restore()
    t = time.perf_counter(); solve_isometric(knee, task, phi, r44.z, activation=act, **kw); ts.append(time.perf_counter() - t)
out["warm_solve_ms"] = 1e3 * statistics.median(ts)
restore()
res = solve_isometric(knee, task, phi, r44.z, activation=act, **kw)
out["torque_Nm"] = res.torque_Nm
angles = np.arange(0.0, 91.0, 1.0)
out["sweep_extension_s"] = med(lambda: isometric_sweep(knee, task, angles), 3)
out["sweep_flexion_s"] = med(lambda: isometric_sweep(knee, IsometricTask("flexion"), angles), 3)
pk = PassiveKnee(load_parameters())
load = TibialLoad(compression_N=20.0)
pkw = {"data": pk.create_data()} if new else {}
p29 = solve_equilibrium(pk, np.radians(29.0), load, **pkw)
psnap = pkw["data"].snapshot() if new else None
ts = []
for _ in range(150):
    if new:
        pkw["data"].restore(psnap)
    t = time.perf_counter(); solve_equilibrium(pk, np.radians(30.0), load, p29.q[[0, 1, 2, 4, 5]], **pkw)
    ts.append(time.perf_counter() - t)
out["passive_warm_solve_ms"] = 1e3 * statistics.median(ts)
out["passive_path_s"] = med(lambda: passive_path(pk, angles), 3)
print("RESULT " + json.dumps(out))
"""

ROWS = (("evaluate_ms", "isometric residual + exact Jacobian (ms)"),
        ("solver_evaluate_ms", "  the same as Newton evaluates it (ms)"),
        ("warm_solve_ms", "warm isometric equilibrium, 45 deg (ms)"),
        ("sweep_extension_s", "91-angle extension sweep (s)"),
        ("sweep_flexion_s", "91-angle flexion sweep (s)"),
        ("passive_warm_solve_ms", "warm passive equilibrium, 30 deg (ms)"),
        ("passive_path_s", "91-angle passive path (s)"))


def run(tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1",
               MKL_NUM_THREADS="1")
    p = subprocess.run([sys.executable, "-c", TIMING], cwd=tempfile.gettempdir(), env=env, capture_output=True,
                       text=True)
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise SystemExit(f"timing failed in {tree}:\n{p.stderr[-3000:]}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help=f"git revision to compare with (default {DEFAULT_BASELINE})")
    ap.add_argument("--rounds", type=int, default=2, help="alternations of the two trees (default 2)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(base), args.baseline],
                       check=True)
        try:
            print(f"compiling the baseline's kernels ({args.baseline}) ...", file=sys.stderr)
            run(base)  # (first run: numba compiles and caches; not counted)
            run(ROOT)
            results = {"this checkout": [], args.baseline: []}
            for i in range(args.rounds):
                print(f"round {i + 1}/{args.rounds}", file=sys.stderr)
                results["this checkout"].append(run(ROOT))
                results[args.baseline].append(run(base))
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=False)
    best = {k: {m: min(r[m] for r in v) for m in v[0]} for k, v in results.items()}
    load = os.getloadavg()[0]
    print(f"knee3d speed, this checkout beside {args.baseline} (best of {args.rounds} alternated rounds; "
          f"load average {load:.2f} on {os.cpu_count()} cores)")
    print(f"{'':44s} {'this checkout':>14s} {args.baseline:>14s} {'ratio':>7s}")
    for key, label in ROWS:
        a, b = best["this checkout"][key], best[args.baseline][key]
        print(f"{label:44s} {a:14.3f} {b:14.3f} {a / b:7.2f}")
    dt = abs(best["this checkout"]["torque_Nm"] - best[args.baseline]["torque_Nm"])
    print(f"torque at 45 deg: {best['this checkout']['torque_Nm']:.6f} vs {best[args.baseline]['torque_Nm']:.6f} N m "
          f"(difference {dt:.1e})")
    return 0 if dt < 1e-6 else 1


if __name__ == "__main__":
    sys.exit(main())
