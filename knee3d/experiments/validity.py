"""Converged is not valid: the validity reasons of solved states in tables and on the command line.

The checks and their limits, with sources, are in :mod:`knee3d.limits` (every result carries their
reasons as ``validity_reasons`` and ``valid``); tables carry them in a ``valid`` column (true when the
row converged with no reason) and a ``validity_reasons`` column (the reasons joined by "; ", empty when
there is none), and the command line warns about them (:func:`validity_summary`).
"""

from __future__ import annotations

from ..limits import LIMITS, ValidityLimits, isometric_validity, passive_validity  # noqa: F401  (re-exported)

__all__ = ["LIMITS", "ValidityLimits", "isometric_validity", "passive_validity", "validity_summary",
           "validity_text"]


def validity_text(reasons) -> str:
    """The table cell of the reasons: joined by "; ", empty when there is none."""
    return "; ".join(reasons)


def validity_summary(rows, angle_key: str = "flexion_deg") -> list[str]:
    """One line per kind of reason with the angles it occurs at (for the command line), from the rows'
    ``validity_reasons`` column."""
    kinds: dict[str, list] = {}
    for r in rows:
        v = r.get("validity_reasons", "")
        if v in ("", None):
            continue
        for flag in str(v).split("; "):
            kinds.setdefault(flag.split(" ")[0], []).append(r.get(angle_key))
    out = []
    for k, angles in kinds.items():
        a = ", ".join(f"{x:g}" for x in angles if x is not None)
        out.append(f"{k} outside its validity range at {len(angles)} row(s): {a} deg")
    return out
