"""Sample OpenSim's Millard2012 muscle curves into tests/data/millard_curves_opensim.csv (dev tool).

Usage (from the repository root; needs the ``opensim`` Python package, 4.x)::

    python docs/scripts/sample_opensim_millard_curves.py \
        [--osim /work/shared/data/opensim/lenhart2015.osim] [--out tests/data/millard_curves_opensim.csv]

Rows ``curve,x,value,d1,d2`` = calcValue(x), calcDerivative(x, 1), calcDerivative(x, 2) of

* ``active_default``   ActiveForceLengthCurve() (OpenSim defaults, minimum_value 0.1);
* ``active_lenhart``   the ActiveForceLengthCurve of vasmed_r in the .osim (minimum_value 0; the
  same for every muscle of the model);
* ``passive_default``  FiberForceLengthCurve() (strain_at_one_norm_force 0.7), which is also the
  FiberForceLengthCurve of semiten_r in the .osim;
* ``passive_lenhart``  the FiberForceLengthCurve of vasmed_r (strain_at_one_norm_force 2);
* ``tendon_default``   TendonForceLengthCurve() (also the TendonForceLengthCurve of vasmed_r),

on x = 0.3 .. 2.2 step 0.002 (passive_lenhart, whose domain is [1, 3]: to 3.5; tendon: 0.99 .. 1.06
step 0.0002) plus each curve's domain ends.
The .osim muscles are loaded as stand-alone OpenSim objects (the full model needs the JAM
plugin) and finalized, so the fixture reflects exactly the curves of the source model; the script
checks that they equal the curves built from the stated properties.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import opensim

ROOT = Path(__file__).resolve().parents[2]


def _osim_muscle(root, muscle: str):
    """Millard muscle ``muscle`` of the .osim as a stand-alone OpenSim object, finalized from its
    properties as a model does at initSystem (that is when its curves are rebuilt from the
    properties read from the file; before it they are still the default curves)."""
    mus = [m for m in root.iter("Millard2012EquilibriumMuscle") if m.get("name") == muscle]
    if len(mus) != 1:
        raise SystemExit(f"muscle {muscle} not found once in the .osim")
    doc = ET.Element("OpenSimDocument", root.attrib)
    doc.append(mus[0])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{muscle}.xml"
        ET.ElementTree(doc).write(path)
        obj = opensim.Millard2012EquilibriumMuscle.safeDownCast(
            opensim.OpenSimObject.makeObjectFromFile(str(path)))
    if obj is None:
        raise SystemExit(f"could not load muscle {muscle}")
    obj.finalizeFromProperties()
    return obj


def _samples(curve, xs):
    return [(float(x), curve.calcValue(float(x)), curve.calcDerivative(float(x), 1),
             curve.calcDerivative(float(x), 2)) for x in xs]


def _grid(lo, hi, step, curve):
    dom = curve.getCurveDomain()
    xs = np.round(np.arange(lo, hi + 0.5 * step, step), 10)
    return np.unique(np.concatenate([xs, [dom.get(0), dom.get(1)]]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--osim", default="/work/shared/data/opensim/lenhart2015.osim")
    ap.add_argument("--out", default=str(ROOT / "tests/data/millard_curves_opensim.csv"))
    args = ap.parse_args(argv)
    root = ET.parse(args.osim).getroot()

    vasmed = _osim_muscle(root, "vasmed_r")
    semiten = _osim_muscle(root, "semiten_r")
    active_default = opensim.ActiveForceLengthCurve()
    active_lenhart = vasmed.getActiveForceLengthCurve()
    passive_default = opensim.FiberForceLengthCurve()
    passive_lenhart = vasmed.getFiberForceLengthCurve()
    tendon_default = opensim.TendonForceLengthCurve()

    # the .osim curves are the OpenSim curves with the stated properties
    active_min0 = opensim.ActiveForceLengthCurve()
    active_min0.setMinValue(0.0)
    passive_e2 = opensim.FiberForceLengthCurve()
    passive_e2.setCurveStrains(0.0, 2.0)
    checks = [(active_lenhart, active_min0), (semiten.getActiveForceLengthCurve(), active_min0),
              (passive_lenhart, passive_e2), (semiten.getFiberForceLengthCurve(), passive_default),
              (vasmed.getTendonForceLengthCurve(), tendon_default)]
    for a, b in checks:
        for x in np.linspace(0.3, 3.5, 321):
            if a.calcValue(x) != b.calcValue(x) or a.calcDerivative(x, 1) != b.calcDerivative(x, 1):
                raise SystemExit(f"{a.getName()} differs from the curve built from its properties at x = {x}")

    curves = {"active_default": (active_default, _grid(0.3, 2.2, 0.002, active_default)),
              "active_lenhart": (active_lenhart, _grid(0.3, 2.2, 0.002, active_lenhart)),
              "passive_default": (passive_default, _grid(0.3, 2.2, 0.002, passive_default)),
              "passive_lenhart": (passive_lenhart, _grid(0.3, 3.5, 0.002, passive_lenhart)),
              "tendon_default": (tendon_default, _grid(0.99, 1.06, 0.0002, tendon_default))}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as fh:
        fh.write(f"# OpenSim {opensim.__version__} Millard2012 curves, made by "
                 f"docs/scripts/sample_opensim_millard_curves.py from {Path(args.osim).name}\n")
        fh.write("# value = calcValue(x), d1 = calcDerivative(x, 1), d2 = calcDerivative(x, 2)\n")
        w = csv.writer(fh)
        w.writerow(["curve", "x", "value", "d1", "d2"])
        n = 0
        for name, (curve, xs) in curves.items():
            for row in _samples(curve, xs):
                w.writerow([name] + [repr(v) for v in row])
                n += 1
    print(f"wrote {n} rows to {out}")


if __name__ == "__main__":
    main()
