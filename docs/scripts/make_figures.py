"""Regenerate the figures of docs/ from the packaged default knee.

    python docs/scripts/make_figures.py

Runs the six laxity tests (0-90 deg), the passive path (0-120 deg) and `knee3d reproduce` through
the command line and copies the two calibration figures next to them, into docs/figures/.
"""

import shutil
from pathlib import Path

from knee3d.cli import main

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "figures"
LOADS = {"anterior": 100, "posterior": 100, "varus": 10, "valgus": 10, "internal": 5, "external": 5}

if __name__ == "__main__":
    OUT.mkdir(parents=True, exist_ok=True)
    tmp = OUT / "_tables"
    for test, load in LOADS.items():
        main(["laxity", "--test", test, "--load", str(load), "--flexion", "0:90:15", "--out", str(tmp)])
        shutil.copy(tmp / f"laxity-{test}.png", OUT / f"laxity-{test}.png")
    main(["passive", "--flexion", "0:120:5", "--out", str(tmp)])
    shutil.copy(tmp / "passive.png", OUT / "passive.png")
    main(["reproduce", "--out", str(tmp)])
    for name in ("torque-angle.png", "forces.png"):
        shutil.copy(tmp / name, OUT / name)
    shutil.copy(ROOT / "knee3d" / "data" / "muscles.report.png", OUT / "muscle-calibration.png")
    shutil.copy(ROOT / "knee3d" / "data" / "default.report.png", OUT / "calibration.png")
    shutil.rmtree(tmp)
