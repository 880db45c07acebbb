"""Regenerate the figures of docs/ from the packaged default knee.

    python docs/scripts/make_figures.py

Runs the six laxity tests (0-90 deg), the passive path (0-120 deg) and `knee3d reproduce` through
the command line, into docs/figures/. ``calibration.png`` is redrawn from the targets table of the packaged
``knee3d/data/default.report.md`` (the output of `knee3d calibrate-ligaments`, model laxities to 0.01);
``muscle-calibration.png`` is the packaged ``knee3d/data/muscles.report.png`` of `knee3d calibrate-muscles`
(its before/after torques are not in the report; redrawing it means re-running that calibration).
"""

import shutil
from pathlib import Path
from types import SimpleNamespace

from knee3d.cli import main
from knee3d.experiments.calibration import LaxityTarget, load_laxity_targets
from knee3d.outputs.plots import plot_calibration

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "figures"
LOADS = {"anterior": 100, "posterior": 100, "varus": 10, "valgus": 10, "internal": 5, "external": 5}
# the calibration reports' targets are the packaged pooled rows (their header names laxity-data.csv)
POOLED_SOURCE = load_laxity_targets()[0].source


def calibration_from_report(report: Path):
    """(fitted targets, every target, model before, model after) from a calibration report's
    "Targets" table."""
    targets, before, after = [], [], []
    for line in report.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 8 or cells[0] not in LOADS:
            continue
        test, flexion, load, target, spread, fitted, b, a = cells
        value, unit = target.split()
        targets.append((LaxityTarget(test, float(flexion), float(load), float(value), float(spread), unit,
                                     POOLED_SOURCE), fitted == "yes"))
        before.append(float(b))
        after.append(float(a))
    every = [t for t, _ in targets]
    return [t for t, f in targets if f], every, before, after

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
    fitted, every, before, after = calibration_from_report(ROOT / "knee3d" / "data" / "default.report.md")
    plot_calibration(SimpleNamespace(targets=fitted), OUT / "calibration.png", every, before, after)
    shutil.rmtree(tmp)
