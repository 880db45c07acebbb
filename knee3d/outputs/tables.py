"""CSV tables of solved states (degrees and millimetres at this edge; SI inside)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

# the row builders live in experiments.columns (the sensitivity studies read them too); re-exported here
# beside the writers
from ..experiments.columns import element_columns, isometric_columns, state_columns, tibial_pose_columns

__all__ = ["element_columns", "isometric_columns", "read_csv", "state_columns", "tibial_pose_columns",
           "write_csv"]


def _fmt(v):
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return "nan" if not np.isfinite(v) else f"{float(v):.9g}"
    return str(v)


def write_csv(rows: list[dict], path: str | Path) -> Path:
    """Rows of dicts with the same keys (the first row sets the column order)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = list(rows[0])
    for r in rows[1:]:
        keys += [k for k in r if k not in keys]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(keys)
        for r in rows:
            w.writerow([_fmt(r.get(k, np.nan)) for k in keys])
    return path


def read_csv(path: str | Path) -> list[dict]:
    with Path(path).open() as fh:
        return list(csv.DictReader(fh))
