"""Path geometry parameters shared by muscles and ligaments: fixed points on the bodies, wrap
surfaces (OpenSim's WrapCylinder and WrapEllipsoid properties) and which segment wraps over which,
with their TOML readers and validation (the checks of :mod:`knee3d.toml_io`: errors name the file and
the field)."""

from __future__ import annotations

from dataclasses import dataclass

from .toml_io import check_keys, check_number, check_table, check_tables, check_vector, field_error

BODIES = ("femur", "tibia", "patella")
QUADRANTS = ("all", "x", "-x", "+x", "y", "-y", "+y")  # a cylinder's (about its axis z)
ELLIPSOID_QUADRANTS = QUADRANTS + ("z", "-z", "+z")


@dataclass(frozen=True)
class PathPoint:
    """A fixed path point: ``location`` (m) in the frame of ``body`` (femur F, tibia T, patella P)."""

    name: str
    body: str
    location: tuple[float, float, float]


@dataclass(frozen=True)
class WrapObject:
    """A wrap surface fixed to ``body``: local frame = translation + body-fixed X-Y-Z rotation.

    Cylinder: axis = local z, ``radius``, ``length`` (centred). Ellipsoid: semi-axes
    ``dimensions`` along local x, y, z. ``quadrant`` as OpenSim: "all" (unconstrained) or a local
    axis ("x", "-x", "y", "-y"; an ellipsoid's also "z", "-z") on whose side the path must pass.
    """

    name: str
    kind: str  # "cylinder" | "ellipsoid"
    body: str
    translation: tuple[float, float, float]
    xyz_body_rotation: tuple[float, float, float]
    quadrant: str = "all"
    radius: float | None = None
    length: float | None = None
    dimensions: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class WrapAssignment:
    """Wrap object ``object`` acts on path segment ``segment`` (points segment -> segment+1)."""

    object: str
    segment: int


def parse_path(t: dict, name: str, src: str, where: str) -> tuple[tuple[PathPoint, ...], tuple[WrapAssignment, ...]]:
    """The ``points`` (an array of tables {name, body, location}; a point without a name is
    ``<name>-P<i+1>``) and ``wraps`` (an array of tables {object, segment}, optional) of the path table
    ``t`` of muscle or strand ``name``; ``where`` names the table in messages (e.g. ``muscles.RF``).
    :func:`validate_path` checks them against the bodies and wrap objects."""
    points = []
    for i, p in enumerate(check_tables(t["points"], src, f"{where}.points")):
        pw = f"{where}.points[{i}]"
        check_keys(p, {"name", "body", "location"}, {"body", "location"}, src, pw)
        points.append(PathPoint(str(p.get("name", f"{name}-P{i + 1}")), p["body"],
                                check_vector(p["location"], src, f"{pw}.location")))
    wraps = []
    for i, a in enumerate(check_tables(t.get("wraps", []), src, f"{where}.wraps")):
        check_keys(a, {"object", "segment"}, {"object", "segment"}, src, f"{where}.wraps[{i}]")
        wraps.append(WrapAssignment(a["object"], a["segment"]))
    return tuple(points), tuple(wraps)


def validate_path(points, wraps, objects: dict, src: str, where: str) -> None:
    """A path's points (>= 2, known bodies, 3-vectors) and wraps (known objects, valid segments, at
    most one per segment); ``where`` names the path in messages (e.g. ``muscles.RF``)."""
    w = where
    if len(points) < 2:
        raise field_error(src, f"{w}.points", "a path needs at least 2 points")
    for i, p in enumerate(points):
        if p.body not in BODIES:
            raise field_error(src, f"{w}.points[{i}].body", f"{p.body!r} is not one of {BODIES}")
        check_vector(p.location, src, f"{w}.points[{i}].location")
    for i, a in enumerate(wraps):
        if a.object not in objects:
            raise field_error(src, f"{w}.wraps[{i}].object",
                       f"unknown wrap object {a.object!r}; valid: {sorted(objects)}")
        if not (isinstance(a.segment, int) and 0 <= a.segment < len(points) - 1):
            raise field_error(src, f"{w}.wraps[{i}].segment", f"must be in 0..{len(points) - 2}, got {a.segment!r}")
    segs = [a.segment for a in wraps]
    if len(set(segs)) != len(segs):
        raise field_error(src, f"{w}.wraps", "at most one wrap object per segment is supported")


def parse_wrap_object(name: str, t: dict, src: str) -> WrapObject:
    where = f"wrap_objects.{name}"
    check_table(t, src, where)
    common = {"kind", "body", "translation", "xyz_body_rotation", "quadrant"}
    kind = t.get("kind")
    if kind == "cylinder":
        check_keys(t, common | {"radius", "length"}, common | {"radius", "length"}, src, where)
    elif kind == "ellipsoid":
        check_keys(t, common | {"dimensions"}, common | {"dimensions"}, src, where)
    else:
        raise field_error(src, f"{where}.kind", f"must be 'cylinder' or 'ellipsoid', got {kind!r}")
    if t["body"] not in BODIES:
        raise field_error(src, f"{where}.body", f"{t['body']!r} is not one of {BODIES}")
    allowed = QUADRANTS if kind == "cylinder" else ELLIPSOID_QUADRANTS
    if t["quadrant"] not in allowed:
        article = "an" if kind == "ellipsoid" else "a"
        raise field_error(src, f"{where}.quadrant", f"{t['quadrant']!r} is not one of {allowed} (for {article} {kind})")
    return WrapObject(
        name=name, kind=kind, body=t["body"],
        translation=check_vector(t["translation"], src, f"{where}.translation"),
        xyz_body_rotation=check_vector(t["xyz_body_rotation"], src, f"{where}.xyz_body_rotation"),
        quadrant=t["quadrant"],
        radius=check_number(t["radius"], src, f"{where}.radius", positive=True) if kind == "cylinder" else None,
        length=check_number(t["length"], src, f"{where}.length", positive=True) if kind == "cylinder" else None,
        dimensions=check_vector(t["dimensions"], src, f"{where}.dimensions", positive=True)
        if kind == "ellipsoid" else None,
    )
