"""The study folder: ``study.json`` (what was asked, and its key), ``design.csv`` (the samples) and
``results.csv`` (one row per sample and angle, appended as batches finish).

Resume: a rerun into the same folder reads ``results.csv``, keeps every sample whose rows for all
angles are there, and solves only the others. A torn last line or an incomplete sample (a run ended
mid-write) is dropped, and the file rewritten without it, before anything is appended. The study key
is a hash of the space, the method and its options, the task, the angles, the number of samples,
the solver and the model's values: a folder holding a different study is an error (nothing is
reused or overwritten), naming what differs.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import numpy as np

from ...errors import Knee3dError

VERSION = 1
LEAD_COLUMNS = ["sample", "flexion_deg", "converged", "status", "start", "message", "patella_unloaded",
                "solve_time_s"]


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v)) if math.isfinite(v) else "nan"  # repr round-trips exactly
    return str(v)


def _parse(v: str):
    if v == "true":
        return True
    if v == "false":
        return False
    try:
        return float(v)
    except ValueError:
        return v


def check_or_create(folder: Path, key: str, description: dict) -> bool:
    """Write ``study.json`` for a new study, or check that the folder holds the same one.
    Returns True when the folder already held it (a resume)."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "study.json"
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise Knee3dError(f"{path}: unreadable ({exc}); use another --out folder") from None
        if old.get("key") == key:
            return True
        prev = old.get("description", {})
        diff = [k for k in sorted(set(prev) | set(description)) if prev.get(k) != description.get(k)]
        raise Knee3dError(f"{folder} holds a different study (key {str(old.get('key'))[:12]} vs {key[:12]}; "
                          f"differs in: {', '.join(diff) or 'model or code version'}). Nothing was reused or "
                          "overwritten: use another --out folder (or delete that one) for the new study")
    path.write_text(json.dumps({"version": VERSION, "key": key, "description": description}, indent=1))
    return False


def write_design(folder: Path, names, unit, x) -> Path:
    path = folder / "design.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["sample"] + list(names) + [f"u:{n}" for n in names])
        for i, (xr, ur) in enumerate(zip(x, unit)):
            w.writerow([i] + [_fmt(float(v)) for v in xr] + [_fmt(float(v)) for v in ur])
    return path


def read_design(folder: Path, names) -> np.ndarray | None:
    """The unit-cube design stored by an earlier run (None if there is no design file)."""
    path = folder / "design.csv"
    if not path.exists():
        return None
    with path.open() as fh:
        rows = list(csv.reader(fh))
    want = [f"u:{n}" for n in names]
    if not rows or rows[0][1 + len(names):] != want:
        raise Knee3dError(f"{path}: its columns do not match this study's parameters; use another --out folder")
    return np.array([[float(v) for v in r[1 + len(names):]] for r in rows[1:]])


class ResultStore:
    """``results.csv``: rows appended per finished batch, each batch in one write, then fsync."""

    def __init__(self, folder: Path, columns, n_angles: int):
        self.path = Path(folder) / "results.csv"
        self.columns = LEAD_COLUMNS + [c for c in columns if c not in LEAD_COLUMNS]
        self.n_angles = n_angles
        self.discarded = 0

    def load(self) -> dict:
        """{sample: rows} of the complete samples already written (and clean the file)."""
        if not self.path.exists():
            self._write_header()
            return {}
        text = self.path.read_text()
        torn = not text.endswith("\n")
        if torn:
            text = text[: text.rfind("\n") + 1]
        reader = csv.reader(text.splitlines())
        header = next(reader, None)
        if header != self.columns:
            raise Knee3dError(f"{self.path}: its columns differ from this study's (written by another knee3d "
                              "version?); use another --out folder")
        by_sample: dict[int, list] = {}
        for rec in reader:
            if len(rec) != len(header):
                torn = True
                continue
            row = {k: _parse(v) for k, v in zip(header, rec)}
            row["message"] = rec[header.index("message")]
            row["status"] = rec[header.index("status")]
            row["start"] = rec[header.index("start")]
            by_sample.setdefault(int(row["sample"]), []).append(row)
        done = {s: rows for s, rows in by_sample.items() if len(rows) == self.n_angles}
        self.discarded = len(by_sample) - len(done)
        if torn or self.discarded:
            tmp = self.path.with_suffix(".csv.tmp")
            with tmp.open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(self.columns)
                for s in sorted(done):
                    for r in done[s]:
                        w.writerow([_fmt(r.get(c)) for c in self.columns])
            os.replace(tmp, self.path)
        return done

    def _write_header(self):
        with self.path.open("w", newline="") as fh:
            csv.writer(fh).writerow(self.columns)

    def append(self, rows) -> None:
        import io
        buf = io.StringIO()
        w = csv.writer(buf)
        for r in rows:
            w.writerow([_fmt(r.get(c, float("nan"))) for c in self.columns])
        with self.path.open("a", newline="") as fh:
            fh.write(buf.getvalue())
            fh.flush()
            os.fsync(fh.fileno())
