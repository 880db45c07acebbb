"""Scalar outputs of a study, read from the sweep columns of each sample.

Spec syntax (comma separated on the command line):

* ``COLUMN@ANGLE``: the column at one of the study's angles, e.g. ``torque_Nm@60``;
* ``max(COLUMN)``, ``min(COLUMN)``, ``mean(COLUMN)``: over the study's angles, e.g. ``max(lig_aAC_N)``
  (the peak ACL bundle force);
* ``COLUMN``: the column at every angle (one output per angle).

COLUMN is any numeric sweep column (``knee3d sweep`` writes them: ``torque_Nm``, ``lig_aAC_N``,
``tf_total_N``, ``pf_total_N``, ``tibia_ap_mm``, ``mus_VLAT_N``, ...). An output that needs an angle whose
solve failed is NaN for that sample.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ...errors import Knee3dError

REDUCTIONS = ("max", "min", "mean")
_RED = re.compile(r"^(max|min|mean)\((\w+)\)$")
_AT = re.compile(r"^(\w+)@([-+0-9.eE]+)$")
DEFAULT_OUTPUTS = "max(lig_pAC_N),max(tf_total_N),max(pf_total_N),max(torque_Nm)"


@dataclass(frozen=True)
class OutputSpec:
    name: str
    column: str
    reduction: str  # "at" | max | min | mean
    angle_index: int = -1

    def evaluate(self, table: np.ndarray) -> np.ndarray:
        """``table`` (n_samples, n_angles) of this column -> (n_samples,). A reduction over
        angles is NaN when any angle is NaN (a failed solve is never skipped)."""
        if self.reduction == "at":
            return table[:, self.angle_index]
        return {"max": np.max, "min": np.min, "mean": np.mean}[self.reduction](table, axis=1)

    def nominal_angle_index(self, nominal_values: np.ndarray) -> list[int]:
        """The angles the output's derivative is taken at: the one angle, the arg-max/min of the
        nominal values, or all angles (mean)."""
        if self.reduction == "at":
            return [self.angle_index]
        if self.reduction == "max":
            return [int(np.argmax(nominal_values))]
        if self.reduction == "min":
            return [int(np.argmin(nominal_values))]
        return list(range(len(nominal_values)))


def _fmt_angle(a) -> str:
    return f"{float(a):g}"


def parse_outputs(text: str, angles_deg, columns) -> list[OutputSpec]:
    """Output specs from ``text``, checked against the study's angles and the sweep columns."""
    angles = [float(a) for a in angles_deg]
    columns = list(columns)
    out = []
    items = [t.strip() for t in re.split(r",(?![^(]*\))", text) if t.strip()]
    if not items:
        raise Knee3dError("--outputs is empty: give e.g. max(lig_aAC_N),torque_Nm@60")

    def check(col, item):
        if col not in columns:
            close = [c for c in columns if col.lower() in c.lower()][:8]
            hint = f"; similar: {', '.join(close)}" if close else "; e.g. torque_Nm, lig_aAC_N, tf_total_N, pf_total_N"
            raise Knee3dError(f"output {item!r}: no sweep column {col!r}{hint}")

    for item in items:
        m = _RED.match(item)
        if m:
            check(m.group(2), item)
            out.append(OutputSpec(item, m.group(2), m.group(1)))
            continue
        m = _AT.match(item)
        if m:
            check(m.group(1), item)
            a = float(m.group(2))
            hits = [i for i, b in enumerate(angles) if abs(a - b) < 1e-9]
            if not hits:
                raise Knee3dError(f"output {item!r}: {a:g} deg is not one of the study's angles "
                                  f"({', '.join(_fmt_angle(b) for b in angles)})")
            out.append(OutputSpec(f"{m.group(1)}@{_fmt_angle(a)}", m.group(1), "at", hits[0]))
            continue
        if re.match(r"^\w+$", item):
            check(item, item)
            out += [OutputSpec(f"{item}@{_fmt_angle(a)}", item, "at", i) for i, a in enumerate(angles)]
            continue
        raise Knee3dError(f"output {item!r}: use COLUMN@ANGLE, max(COLUMN), min(COLUMN), mean(COLUMN) or COLUMN")
    names = [o.name for o in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise Knee3dError(f"output {dup[0]!r} requested twice")
    return out
