"""Mutable per-data state of an element: warm starts of its inner solvers (no element keeps any).

An element's ``workspace()`` makes one of these per :class:`knee3d.model.KneeData`; its evaluate
reads and updates it. ``snapshot()`` copies the warm starts, ``restore()`` puts a copy back.
"""

from __future__ import annotations

import numpy as np


class WarmStart:
    """Warm starts of ``n`` inner problems of ``size`` unknowns each (e.g. the contact point of
    each compartment): ``values`` (n, size) and ``known`` (n,) bool (False: start cold)."""

    __slots__ = ("values", "known")

    def __init__(self, n: int, size: int):
        self.values = np.zeros((n, size))
        self.known = np.zeros(n, bool)

    def set(self, i: int, value) -> None:
        self.values[i] = value
        self.known[i] = True

    def get(self, i: int):
        """Row i, or None when it is not known."""
        return self.values[i].copy() if self.known[i] else None

    def snapshot(self):
        return self.values.copy(), self.known.copy()

    def restore(self, snapshot) -> None:
        values, known = snapshot
        self.values[...] = values
        self.known[...] = known

    def __deepcopy__(self, memo):
        new = WarmStart.__new__(WarmStart)
        new.values, new.known = self.values.copy(), self.known.copy()
        return new
