"""The source model's ligament strands (Lenhart et al. 2015): loader and the strand knee.

``knee3d/data/ligament-strands-lenhart2015.toml`` (written by
``docs/scripts/extract_lenhart_ligaments.py`` from lenhart2015.osim) holds every
Blankevoort1991Ligament strand of the knee: stiffness k (N per unit strain), slack length, path
points, wrap surfaces, the Lenhart group and the Kim (1998) bundle it belongs to. knee3d's bundles
lump these strands (``knee3d.experiments.lumping``); the *strand knee*
(:func:`strand_knee_parameters`) is a knee whose "bundles" are the tibiofemoral strands
themselves, with the source's own slack lengths: the mechanics the lumped bundles must reproduce.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .path_parameters import parse_path, parse_wrap_object, validate_path
from .toml_io import check_keys, check_number, check_table, data_file, read_toml

STRAND_FILE = "ligament-strands-lenhart2015.toml"
PATELLOFEMORAL_GROUPS = ("PT", "mPFL", "lPFL")


@dataclass(frozen=True)
class Strand:
    """One ligament strand of the source: Blankevoort law (stiffness, slack length) on a path."""

    name: str
    group: str  # Lenhart group, e.g. "MCLs"
    bundle: str  # the knee3d bundle it lumps into ("" for none)
    stiffness: float  # N per unit strain
    slack_length_m: float
    points: tuple  # PathPoint
    wraps: tuple = ()  # WrapAssignment


@dataclass(frozen=True)
class StrandSet:
    strands: tuple
    wrap_objects: tuple
    transition_strain: float
    source_file: str = ""

    @property
    def names(self) -> tuple:
        return tuple(s.name for s in self.strands)

    def of_bundle(self, bundle: str) -> tuple:
        """The strands lumped into ``bundle`` (KeyError listing the bundles if there are none)."""
        out = tuple(s for s in self.strands if s.bundle == bundle)
        if not out:
            raise KeyError(f"no strands of bundle {bundle!r}; bundles: {', '.join(self.bundles)}")
        return out

    @property
    def bundles(self) -> tuple:
        seen = []
        for s in self.strands:
            if s.bundle and s.bundle not in seen:
                seen.append(s.bundle)
        return tuple(seen)

    def tibiofemoral(self) -> tuple:
        """Strands from the femur to the tibia (all but the patellofemoral ones)."""
        return tuple(s for s in self.strands if [p.body for p in s.points] == ["femur", "tibia"])


def default_strand_file() -> Path:
    return data_file(STRAND_FILE)


def load_strands(path: str | Path | None = None) -> StrandSet:
    """Load and validate a strand file (the packaged Lenhart 2015 strands when ``path`` is None)."""
    p = default_strand_file() if path is None else Path(path)
    src = str(p)
    _, data = read_toml(p, "strand file")
    check_keys(data, {"source", "wrap_objects", "strands"}, {"source", "strands"}, src, "top level")
    et = check_number(check_table(data["source"], src, "source").get("transition_strain"), src,
                      "source.transition_strain", positive=True)
    objects = {n: parse_wrap_object(n, t, src)
               for n, t in check_table(data.get("wrap_objects", {}), src, "wrap_objects").items()}
    strands = []
    for name, t in check_table(data["strands"], src, "strands").items():
        where = f"strands.{name}"
        check_table(t, src, where)
        check_keys(t, {"group", "bundle", "stiffness", "slack_length_m", "points", "wraps"},
                   {"group", "bundle", "stiffness", "slack_length_m", "points"}, src, where)
        points, wraps = parse_path(t, name, src, where)
        validate_path(points, wraps, objects, src, where)
        strands.append(Strand(name, str(t["group"]), str(t["bundle"]),
                              check_number(t["stiffness"], src, f"{where}.stiffness", positive=True),
                              check_number(t["slack_length_m"], src, f"{where}.slack_length_m", positive=True),
                              points, wraps))
    return StrandSet(tuple(strands), tuple(objects.values()), et, src)
