"""Reading and checking knee3d's TOML data files: the one validator behind every loader (knee,
muscles, ligament strands, wrap objects and paths, patellofemoral geometry, sensitivity spaces).

Every problem is a :class:`~knee3d.errors.ParameterError` of one line naming the file and the field::

    knee3d/data/default.toml: ligaments.LCL.stiffness: must be > 0, got -2400.0

(:func:`field_error`; a value checked outside any file, e.g. a perturbed copy, names the field only).
One set of checks, two ways to walk a table:

* the ``check_*`` functions check one value (:func:`check_number`, :func:`check_vector`,
  :func:`check_choice`, :func:`check_table`, :func:`check_tables`) or a table's keys up front (:func:`check_keys`: every
  unknown and missing key listed); the muscle, strand and wrap-object loaders read this way;
* :class:`TomlTable` pops keys as it reads them with the same checks (``number``, ``vector``,
  ``table``, ``choice``, ``text``) and complains at :meth:`TomlTable.done` about the first key left
  over (with a hint when the key carries a unit the format does not use); the knee and patellofemoral
  loaders read this way.

:func:`read_toml` reads and parses a file, :func:`packaged_file` resolves a bare name to a packaged data
file, :func:`data_file` is the path of a packaged data file.
"""

from __future__ import annotations

import math
import re
import tomllib
from importlib import resources
from pathlib import Path

from .errors import ParameterError

__all__ = ["TomlTable", "check_choice", "check_keys", "check_number", "check_table", "check_tables", "check_vector",
           "data_file", "field_error", "packaged_file", "read_toml"]


# ----------------------------------------------------------------------------------------------
# files

def data_file(name: str) -> Path:
    """The packaged data file ``knee3d/data/<name>``."""
    return Path(str(resources.files("knee3d") / "data" / name))


def packaged_file(path: str | Path) -> Path:
    """``path`` itself, or, when no such file exists and it is a bare name, the packaged data file of
    that name (``default-13`` or ``default-13.toml`` -> ``knee3d/data/default-13.toml``), so that the
    shipped alternatives can be named on the command line."""
    p = Path(path)
    if p.exists() or p.parent != Path("."):
        return p
    packaged = data_file(p.name if p.suffix == ".toml" else f"{p.name}.toml")
    return packaged if packaged.exists() else p


def read_toml(path: str | Path, what: str) -> tuple[str, dict]:
    """(text, parsed tables) of a TOML file; a ParameterError naming the file if it cannot be read
    or parsed (``what``: e.g. "parameter file", for the message)."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read {what} ({exc.strerror})") from None
    try:
        return text, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{path}: not valid TOML: {exc}") from None


# ----------------------------------------------------------------------------------------------
# checks of one value

def field_error(src: str | None, where: str, msg: str) -> ParameterError:
    """``<src>: <where>: <msg>`` (``src`` the file; None or "" for a value checked outside a file)."""
    return ParameterError(f"{src}: {where}: {msg}" if src else f"{where}: {msg}")


def check_number(value, src: str | None, where: str, positive: bool = False, nonneg: bool = False) -> float:
    """A finite number (not a bool) as a float; ``positive``: > 0, ``nonneg``: >= 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise field_error(src, where, f"must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise field_error(src, where, f"must be finite, got {x!r}")
    if positive and not x > 0.0:
        raise field_error(src, where, f"must be > 0, got {x!r}")
    if nonneg and not x >= 0.0:
        raise field_error(src, where, f"must be >= 0, got {x!r}")
    return x


def check_vector(value, src: str | None, where: str, n: int = 3, positive: bool = False) -> tuple[float, ...]:
    """A list (or tuple) of ``n`` finite numbers as a tuple of floats; a bad element is named
    ``where[i]``."""
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise field_error(src, where, f"must be a list of {n} numbers, got {value!r}")
    return tuple(check_number(v, src, f"{where}[{i}]", positive=positive) for i, v in enumerate(value))


def check_choice(value, choices, src: str | None, where: str):
    """One of ``choices``."""
    if not isinstance(value, str) or value not in choices:
        raise field_error(src, where, f"must be one of {', '.join(choices)}, got {value!r}")
    return value


def check_tables(value, src: str | None, where: str) -> list:
    """An array of tables (a list of dicts; a bad element is named ``where[i]``)."""
    if not isinstance(value, list):
        raise field_error(src, where, f"must be an array of tables, got {value!r}")
    for i, v in enumerate(value):
        check_table(v, src, f"{where}[{i}]")
    return value


def check_table(value, src: str | None, where: str) -> dict:
    """A TOML table (a dict)."""
    if not isinstance(value, dict):
        raise field_error(src, where, f"must be a table, got {value!r}")
    return value


def check_keys(table: dict, allowed: set, required: set, src: str | None, where: str) -> None:
    """Every key of ``table`` in ``allowed`` and every key of ``required`` present (all of the
    offending keys listed)."""
    unknown = set(table) - set(allowed)
    if unknown:
        raise field_error(src, where, f"unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    missing = set(required) - set(table)
    if missing:
        raise field_error(src, where, f"missing key(s) {sorted(missing)}")


# ----------------------------------------------------------------------------------------------
# a table read key by key

_UNIT_SUFFIX = re.compile(r"(.*)_(mm|cm|kN|MPa|GPa|rad|deg)$")


class TomlTable:
    """Pops keys from a TOML table ``raw`` (named ``name``, "" at the top level, in file ``where``) as
    they are read and complains about what is missing, wrong or, at :meth:`done`, unknown."""

    def __init__(self, raw, name: str, where: str):
        if not isinstance(raw, dict):
            raise ParameterError(f"{where}: [{name}] must be a table")
        self.raw, self.name, self.where = dict(raw), name, where

    def field(self, key: str) -> str:
        """The dotted name of ``key`` in this table (``ligaments.aAC.stiffness``)."""
        return f"{self.name}.{key}" if self.name else key

    def error(self, key: str, msg: str) -> ParameterError:
        """The error to raise about ``key`` of this table (for the checks a loader adds)."""
        return field_error(self.where, self.field(key), msg)


    def _pop(self, key, what="missing"):
        if key not in self.raw:
            raise self.error(key, what)
        return self.raw.pop(key)

    def number(self, key: str, default=None, positive: bool = False) -> float:
        if key not in self.raw and default is not None:
            return float(default)
        return check_number(self._pop(key), self.where, self.field(key), positive=positive)

    def vector(self, key: str, n: int = 3) -> tuple[float, ...]:
        return check_vector(self._pop(key), self.where, self.field(key), n)

    def choice(self, key: str, choices, default=None):
        if key not in self.raw and default is not None:
            return default
        return check_choice(self._pop(key), choices, self.where, self.field(key))

    def text(self, key: str, default=None, what: str = "a string") -> str:
        if key not in self.raw and default is not None:
            return default
        v = self._pop(key)
        if not isinstance(v, str):
            raise self.error(key, f"must be {what}, got {v!r}")
        return v

    def table(self, key: str) -> "TomlTable":
        return TomlTable(self._pop(key, "missing table"), self.field(key), self.where)

    def done(self) -> None:
        """Every key has been read (else: the first unknown one, with a hint about units)."""
        if self.raw:
            key = sorted(self.raw)[0]
            hint = " (units are fixed by the key name: SI, angles in _deg)" if _UNIT_SUFFIX.match(key) else ""
            raise self.error(key, f"unknown key{hint}")
