"""The benchmarks run: ``python benchmarks/run_all.py --smoke`` exits 0 and every benchmark in it
printed its header and finished, measuring the knee3d these tests import.

``--smoke`` runs each benchmark's code paths once at tiny sizes (one repeat, 1-3 angles, 2
parameters per sensitivity space), the dask parts included (1 worker process, 3-6 tasks: a local
cluster starts in a few seconds). About 25 s on 2 shared cores once the numba kernels are cached.
Nothing here is timed: the figures of a smoke run mean nothing.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import knee3d

ROOT = Path(__file__).resolve().parents[1]

# each benchmark's section of the output (from its "== name --smoke" line) and what it must contain
SECTIONS = {
    "bench_passive.py": ("knee3d passive-knee benchmarks", "passive sweep, 3 angles"),
    "bench_isometric.py": ("knee3d isometric benchmarks", " maximum extension", " maximum flexion",
                           "3-angle extension sweep", "same 3 angles with scipy"),
    "bench_muscles.py": ("knee3d path benchmarks", "13 muscles (MusclePaths)", "ligaments (LigamentSet.paths)"),
    "bench_sensitivity.py": ("local sensitivities, 4 parameters", "throughput, Morris on ligaments-contact",
                             "1 worker(s): Newton"),
    "bench_distributed.py": ("Morris on ligaments-contact (2 parameters", "serial, this process",
                             "1 worker process(es), batches of 2"),
}


def test_run_all_smoke():
    # started at the repository root, where a careless "python -c" would import ./knee3d
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run_all.py"), "--smoke"], cwd=ROOT,
                          env=dict(os.environ, OPENBLAS_NUM_THREADS="1"), capture_output=True, text=True,
                          timeout=600)
    out = proc.stdout
    assert proc.returncode == 0, out + proc.stderr
    # the package measured is the one installed in this interpreter (the one these tests import)
    assert f"measuring knee3d {knee3d.__version__} at {Path(knee3d.__file__).resolve().parent}\n" in out, out
    sections = dict(re.findall(r"^== (\S+)[^\n]*\n(.*?)(?=^== |\Z)", out, flags=re.M | re.S))
    for name, expected in SECTIONS.items():
        assert f"\n== {name} --smoke\n" in out, out
        body = sections[name]
        for text in expected:
            assert text in body, f"{name}: {text!r} missing from\n{body}"
        assert f"({name} took " in body and "exit code" not in body, body
    assert "first evaluate" in sections["cached"] and "probe pose failed" not in out, out
    assert "failed:" not in out
