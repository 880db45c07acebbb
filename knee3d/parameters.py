"""Knee parameters: frozen, typed dataclasses loaded from (and saved to) TOML.

The packaged default is ``knee3d/data/default.toml``; it is the output of
``knee3d calibrate-ligaments`` run on ``knee3d/data/lenhart2015-base.toml`` (the uncalibrated knee
assembled from Lenhart et al. 2015), and every number carries its source in a TOML comment.
Loading validates every field and raises :class:`~knee3d.errors.ParameterError` naming the field
and the file (the checks of :mod:`knee3d.toml_io`, shared by every loader). A perturbed knee is a
copy: ``params.with_value("ligaments.aAC.stiffness", 5e3)`` (``dataclasses.replace`` underneath).

Units: SI inside (m, N, Pa, rad). The file uses the same units, except angles in degrees (keys
ending in ``_deg``).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .path_parameters import parse_wrap_object
from .toml_io import TomlTable, check_table, data_file, field_error, packaged_file, read_toml

# Kim's (1998) 12 bundles, the default knee's; a knee file may hold others too (e.g. the posterolateral
# corner PFL of the 13-bundle knee), in its own order
LIGAMENT_NAMES = ("aAC", "pAC", "aPC", "pPC", "aMC", "cMC", "pMC", "aCM", "pCM", "LCL", "mCAP", "lCAP")
COMPARTMENTS = ("medial", "lateral")
DEFAULT_FILE = "default.toml"
BASE_FILE = "lenhart2015-base.toml"
_MAX_POINT_DISTANCE_M = 0.6  # beyond this a "metre" coordinate is almost surely mm


@dataclass(frozen=True)
class Ligament:
    """One ligament bundle: Blankevoort (1991) law on a path femur -> tibia.

    stiffness: N per unit strain; reference_strain: strain at the reference pose (full
    extension, q = 0), which sets the slack length L0 = L_ref / (1 + reference_strain), L_ref the
    path length there. ``wrap``: the name of a wrap object (``KneeParameters.wrap_objects``) the
    path wraps over, as the source model wraps the strands of this bundle; "" for a straight line.
    """

    name: str
    stiffness: float
    reference_strain: float
    femur_point_m: tuple[float, float, float]
    tibia_point_m: tuple[float, float, float]
    wrap: str = ""


@dataclass(frozen=True)
class LigamentLaw:
    """transition_strain = 2 eps_l: end of the quadratic toe region (OpenSim's name)."""

    transition_strain: float = 0.06


LAYER_LAWS = ("linear", "blankevoort1991")


@dataclass(frozen=True)
class ContactCompartment:
    """Thin elastic layer on a rigid foundation (An et al. 1990; Blankevoort et al. 1991).

    ``layer_law``: the pressure-overlap law of the layer, "linear" (p = K d / h) or
    "blankevoort1991" (p = -K ln(1 - d/h), Blankevoort et al. 1991; equal to the linear law for
    d << h, valid up to large depths); a file without the key means "linear"."""

    youngs_modulus: float  # Pa
    poissons_ratio: float
    layer_thickness: float  # m, total (femoral + tibial cartilage)
    layer_law: str = "linear"

    @property
    def aggregate_modulus(self) -> float:
        """K = (1 - nu) E / ((1 + nu)(1 - 2 nu)), the confined-compression modulus."""
        nu = self.poissons_ratio
        return (1.0 - nu) * self.youngs_modulus / ((1.0 + nu) * (1.0 - 2.0 * nu))


@dataclass(frozen=True)
class Condyle:
    """Femoral condyle articular surface: the ellipsoid fitted to the subchondral bone with
    the femoral cartilage thickness added to each semi-axis (a second-order surface)."""

    center_m: tuple[float, float, float]
    bone_semi_axes_m: tuple[float, float, float]
    cartilage_thickness_m: float

    @property
    def semi_axes_m(self) -> tuple[float, float, float]:
        return tuple(a + self.cartilage_thickness_m for a in self.bone_semi_axes_m)


@dataclass(frozen=True)
class Plateau:
    """Tibial plateau: a plane in T through ``centroid_m``, descending posteriorly by
    ``posterior_slope`` and toward the periphery of its compartment by ``frontal_slope`` (rad)."""

    centroid_m: tuple[float, float, float]
    posterior_slope: float
    frontal_slope: float


@dataclass(frozen=True)
class Shank:
    """Shank + foot (ankle neutral) lumped on the tibia: mass, centre of mass in T and the rotational
    inertia about that centre in T's axes (Ixx, Iyy, Izz, Ixy, Ixz, Iyz; products as tensor entries,
    Ixy = -sum m x y). Statics read only the mass and the centre; dynamics read the inertia."""

    mass_kg: float
    com_m: tuple[float, float, float]
    inertia_kg_m2: tuple[float, float, float, float, float, float] | None = None


@dataclass(frozen=True)
class KneeParameters:
    ligaments: tuple[Ligament, ...]
    ligament_law: LigamentLaw
    contact: dict  # compartment -> ContactCompartment (read-only by convention)
    condyles: dict  # compartment -> Condyle
    plateaus: dict  # compartment -> Plateau
    shank: Shank
    wrap_objects: tuple = ()  # WrapObject (knee3d.path_parameters), the surfaces ligaments wrap over
    sources: tuple = field(default=(), compare=False, repr=False)  # (path, comment) pairs
    header: str = field(default="", compare=False, repr=False)
    source_file: str = field(default="", compare=False)

    @property
    def ligament_names(self) -> tuple[str, ...]:
        return tuple(lig.name for lig in self.ligaments)

    def wrap_object(self, name: str):
        for w in self.wrap_objects:
            if w.name == name:
                return w
        raise KeyError(f"no wrap object {name!r}; valid names: {', '.join(w.name for w in self.wrap_objects)}")

    def ligament(self, name: str) -> Ligament:
        for lig in self.ligaments:
            if lig.name == name:
                return lig
        raise KeyError(f"no ligament bundle {name!r}; valid names: {', '.join(self.ligament_names)}")

    # ----- dotted paths, for calibration and sensitivity -------------------------------------
    def get_value(self, path: str):
        obj = self
        for part in path.split("."):
            obj = _child(obj, part, path)
        return obj

    def with_value(self, path: str, value) -> "KneeParameters":
        """A copy with the field at ``path`` (e.g. ``ligaments.aAC.reference_strain``) replaced."""
        parts = path.split(".")
        new = _replace_path(self, parts, value, path)
        _validate(new, new.source_file or "<in memory>")
        return new

    def with_values(self, values: dict) -> "KneeParameters":
        """A copy with every ``path -> value`` of ``values`` replaced, validated once at the end."""
        new = self
        for path, value in values.items():
            new = _replace_path(new, path.split("."), value, path)
        _validate(new, new.source_file or "<in memory>")
        return new

    def source_of(self, path: str) -> str:
        return dict(self.sources).get(path, "")


def _child(obj, part, path):
    if isinstance(obj, KneeParameters) and part == "ligaments":
        return _LigamentView(obj)
    if isinstance(obj, _LigamentView):
        try:
            return obj.params.ligament(part)
        except KeyError as exc:
            raise KeyError(f"{path}: {exc.args[0]}") from None
    if isinstance(obj, dict):
        if part not in obj:
            raise KeyError(f"{path}: no {part!r}; valid: {', '.join(obj)}")
        return obj[part]
    if dataclasses.is_dataclass(obj):
        names = [f.name for f in dataclasses.fields(obj)]
        if part in names:
            return getattr(obj, part)
        if part.endswith("_deg") and part[:-4] in names:
            return math.degrees(getattr(obj, part[:-4]))
        raise KeyError(f"{path}: no field {part!r}; valid: {', '.join(names)}")
    raise KeyError(f"{path}: cannot descend into {part!r}")


@dataclass(frozen=True)
class _LigamentView:
    params: KneeParameters


def _replace_path(obj, parts, value, path):
    head, rest = parts[0], parts[1:]
    if isinstance(obj, KneeParameters) and head == "ligaments":
        if not rest:
            raise KeyError(f"{path}: name a bundle")
        lig = obj.ligament(rest[0])
        new_lig = _replace_path(lig, rest[1:], value, path) if rest[1:] else value
        ligs = tuple(new_lig if l.name == lig.name else l for l in obj.ligaments)
        return dataclasses.replace(obj, ligaments=ligs)
    if isinstance(obj, dict):
        if head not in obj:
            raise KeyError(f"{path}: no {head!r}; valid: {', '.join(obj)}")
        new = dict(obj)
        new[head] = _replace_path(obj[head], rest, value, path) if rest else value
        return new
    names = [f.name for f in dataclasses.fields(obj)]
    if head.endswith("_deg") and head[:-4] in names and not rest:
        return dataclasses.replace(obj, **{head[:-4]: math.radians(float(value))})
    if head not in names:
        raise KeyError(f"{path}: no field {head!r}; valid: {', '.join(names)}")
    if rest:
        return dataclasses.replace(obj, **{head: _replace_path(getattr(obj, head), rest, value, path)})
    old = getattr(obj, head)
    if isinstance(old, tuple):
        value = tuple(float(v) for v in value)
    elif isinstance(old, float):
        value = float(value)
    return dataclasses.replace(obj, **{head: value})


# ----------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------

def default_parameter_path() -> Path:
    return data_file(DEFAULT_FILE)


def base_parameter_path() -> Path:
    return data_file(BASE_FILE)


def load_parameters(path: str | Path | None = None) -> KneeParameters:
    """Load and validate a knee parameter file (the packaged default when ``path`` is None; a bare
    name such as ``default-13`` names a packaged file, :func:`packaged_file`)."""
    path = packaged_file(path) if path is not None else default_parameter_path()
    where = str(path)
    text, raw = read_toml(path, "parameter file")
    params = _from_dict(raw, where)
    header, sources = _read_comments(text)
    params = dataclasses.replace(params, sources=tuple(sources.items()), header=header,
                                 source_file=where)
    _validate(params, where)
    return params


def _from_dict(raw: dict, where: str) -> KneeParameters:
    top = TomlTable(raw, "", where)
    top.raw.pop("meta", None)
    law_t = top.table("ligament_law")
    law = LigamentLaw(transition_strain=law_t.number("transition_strain"))
    law_t.done()
    ligs_t = top.table("ligaments")
    if not ligs_t.raw:
        raise field_error(where, "ligaments", f"no bundle (Kim's knee has {', '.join(LIGAMENT_NAMES)})")
    ligaments = []
    for name in list(ligs_t.raw):  # in file order
        t = ligs_t.table(name)
        wrap = t.text("wrap", "", what="the name of a wrap object")
        ligaments.append(Ligament(name, t.number("stiffness"), t.number("reference_strain"),
                                  t.vector("femur_point_m"), t.vector("tibia_point_m"), wrap))
        t.done()
    wraps_raw = check_table(top.raw.pop("wrap_objects", {}), where, "wrap_objects")
    wrap_objects = tuple(parse_wrap_object(n, w, where) for n, w in wraps_raw.items())
    contact, condyles, plateaus = {}, {}, {}
    c_t, f_t, p_t = top.table("contact"), top.table("condyles"), top.table("plateaus")
    for comp in COMPARTMENTS:
        t = c_t.table(comp)
        layer_law = t.choice("layer_law", LAYER_LAWS, "linear")
        contact[comp] = ContactCompartment(t.number("youngs_modulus"), t.number("poissons_ratio"),
                                           t.number("layer_thickness"), layer_law)
        t.done()
        t = f_t.table(comp)
        condyles[comp] = Condyle(t.vector("center_m"), t.vector("bone_semi_axes_m"),
                                 t.number("cartilage_thickness_m"))
        t.done()
        t = p_t.table(comp)
        plateaus[comp] = Plateau(t.vector("centroid_m"), math.radians(t.number("posterior_slope_deg")),
                                 math.radians(t.number("frontal_slope_deg")))
        t.done()
    for t in (c_t, f_t, p_t):
        t.done()
    s_t = top.table("shank")
    inertia = s_t.vector("inertia_kg_m2", 6) if "inertia_kg_m2" in s_t.raw else None
    shank = Shank(s_t.number("mass_kg"), s_t.vector("com_m"), inertia)
    s_t.done()
    top.done()
    return KneeParameters(tuple(ligaments), law, contact, condyles, plateaus, shank, wrap_objects)


def _validate(p: KneeParameters, where: str) -> None:
    def bad(path, msg):
        raise field_error(where, path, msg)

    def finite(path, v):
        vals = v if isinstance(v, tuple) else (v,)
        if any(not math.isfinite(x) for x in vals):
            bad(path, f"must be finite, got {v}")

    def point(path, v):
        finite(path, v)
        if math.sqrt(sum(x * x for x in v)) > _MAX_POINT_DISTANCE_M:
            bad(path, f"{v} is more than {_MAX_POINT_DISTANCE_M} m from the knee origin "
                      "(coordinates are in metres, not mm)")

    if not p.ligaments:
        bad("ligaments", "a knee needs at least one bundle")
    seen = set()
    for lig in p.ligaments:
        if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", lig.name):
            bad(f"ligaments.{lig.name}", "a bundle name is letters, digits and _ (e.g. aAC)")
        if lig.name in seen:
            bad(f"ligaments.{lig.name}", "bundle named twice")
        seen.add(lig.name)
    objects = {w.name: w for w in p.wrap_objects}
    for lig in p.ligaments:
        if lig.wrap and lig.wrap not in objects:
            bad(f"ligaments.{lig.name}.wrap", f"unknown wrap object {lig.wrap!r}; valid: "
                f"{', '.join(objects) or '(none: add a [wrap_objects.<name>] table)'}")
    for w in p.wrap_objects:
        if w.body not in ("femur", "tibia"):
            bad(f"wrap_objects.{w.name}.body", f"ligaments wrap over femur or tibia surfaces, got {w.body!r}")
    eps_t = p.ligament_law.transition_strain
    finite("ligament_law.transition_strain", eps_t)
    if not 0.0 < eps_t < 0.5:
        bad("ligament_law.transition_strain", f"must lie in (0, 0.5), got {eps_t}")
    for lig in p.ligaments:
        base = f"ligaments.{lig.name}"
        finite(f"{base}.stiffness", lig.stiffness)
        if lig.stiffness <= 0:
            bad(f"{base}.stiffness", f"must be positive (N per unit strain), got {lig.stiffness}")
        finite(f"{base}.reference_strain", lig.reference_strain)
        if not -0.9 < lig.reference_strain < 1.0:
            bad(f"{base}.reference_strain", f"must lie in (-0.9, 1.0), got {lig.reference_strain}")
        point(f"{base}.femur_point_m", lig.femur_point_m)
        point(f"{base}.tibia_point_m", lig.tibia_point_m)
        if lig.femur_point_m == lig.tibia_point_m:
            bad(base, "femur and tibia attachments coincide")
    for comp in COMPARTMENTS:
        c = p.contact[comp]
        for name in ("youngs_modulus", "poissons_ratio", "layer_thickness"):
            finite(f"contact.{comp}.{name}", getattr(c, name))
        if c.youngs_modulus <= 0:
            bad(f"contact.{comp}.youngs_modulus", f"must be positive (Pa), got {c.youngs_modulus}")
        if not 0.0 <= c.poissons_ratio < 0.5:
            bad(f"contact.{comp}.poissons_ratio", f"must lie in [0, 0.5), got {c.poissons_ratio}")
        if not 0.0 < c.layer_thickness < 0.05:
            bad(f"contact.{comp}.layer_thickness", f"must lie in (0, 0.05) m, got {c.layer_thickness}")
        if c.layer_law not in LAYER_LAWS:
            bad(f"contact.{comp}.layer_law", f"must be one of {', '.join(LAYER_LAWS)}, got {c.layer_law!r}")
        f = p.condyles[comp]
        point(f"condyles.{comp}.center_m", f.center_m)
        finite(f"condyles.{comp}.bone_semi_axes_m", f.bone_semi_axes_m)
        if min(f.bone_semi_axes_m) <= 0 or max(f.bone_semi_axes_m) > 0.2:
            bad(f"condyles.{comp}.bone_semi_axes_m", f"must lie in (0, 0.2] m, got {f.bone_semi_axes_m}")
        finite(f"condyles.{comp}.cartilage_thickness_m", f.cartilage_thickness_m)
        if not 0.0 <= f.cartilage_thickness_m < 0.02:
            bad(f"condyles.{comp}.cartilage_thickness_m", f"must lie in [0, 0.02) m, got {f.cartilage_thickness_m}")
        pl = p.plateaus[comp]
        point(f"plateaus.{comp}.centroid_m", pl.centroid_m)
        for name in ("posterior_slope", "frontal_slope"):
            v = getattr(pl, name)
            finite(f"plateaus.{comp}.{name}_deg", v)
            if abs(v) > math.radians(30):
                bad(f"plateaus.{comp}.{name}_deg", f"must lie within +-30 deg, got {math.degrees(v):.3g}")
    finite("shank.mass_kg", p.shank.mass_kg)
    if not 0.0 <= p.shank.mass_kg < 50:
        bad("shank.mass_kg", f"must lie in [0, 50) kg, got {p.shank.mass_kg}")
    point("shank.com_m", p.shank.com_m)
    if p.shank.inertia_kg_m2 is not None:
        xx, yy, zz, xy, xz, yz = p.shank.inertia_kg_m2
        tensor = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
        eig = np.linalg.eigvalsh(tensor) if np.all(np.isfinite(tensor)) else np.array([np.nan] * 3)
        # a rigid body's principal moments are positive and obey the triangle inequality
        if not (np.all(eig > 0) and eig[0] + eig[1] >= eig[2] * (1 - 1e-9)):
            bad("shank.inertia_kg_m2", f"is not the inertia of a rigid body (principal moments {eig})")


# ----------------------------------------------------------------------------------------------
# comments (sources) and saving
# ----------------------------------------------------------------------------------------------

_TABLE_RE = re.compile(r"^\s*\[([^\]]+)\]\s*(#.*)?$")
_KEY_RE = re.compile(r"^\s*([A-Za-z0-9_]+)\s*=\s*(.*?)\s*(#\s*(.*))?$")


def _read_comments(text: str) -> tuple[str, dict]:
    """Header comment block and the trailing comment of every ``key = value`` line.

    The values themselves are read by tomllib; this only keeps the sources so that a file
    written back (e.g. by calibration) still says where each number came from.
    """
    header_lines, sources, table = [], {}, ""
    in_header = True
    for line in text.splitlines():
        if in_header and line.startswith("#"):
            header_lines.append(line[1:].strip() if len(line) > 1 else "")
            continue
        in_header = False
        m = _TABLE_RE.match(line)
        if m:
            table = m.group(1).strip()
            if m.group(2):
                sources[table] = m.group(2)[1:].strip()
            continue
        m = _KEY_RE.match(line)
        if m and m.group(4) and '"' not in m.group(2):
            sources[f"{table}.{m.group(1)}" if table else m.group(1)] = m.group(4).strip()
    return "\n".join(header_lines), sources


def _fmt(v) -> str:
    if isinstance(v, tuple):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(round(v, 12))
    if isinstance(v, str):
        return '"' + v.replace('"', '\\"') + '"'
    return repr(v)


def to_toml(p: KneeParameters, header: str | None = None, sources: dict | None = None) -> str:
    """Serialize to the packaged TOML layout, with each number's source as a comment."""
    src = dict(p.sources)
    src.update(sources or {})
    head = p.header if header is None else header
    lines = [("# " + h).rstrip() for h in head.splitlines()] + [""]

    def table(name):
        lines.append("")
        c = src.get(name)
        lines.append(f"[{name}]" + (f"  # {c}" if c else ""))

    def kv(tab, key, value):
        c = src.get(f"{tab}.{key}")
        lines.append(f"{key} = {_fmt(value)}" + (f"  # {c}" if c else ""))

    table("ligament_law")
    kv("ligament_law", "transition_strain", p.ligament_law.transition_strain)
    for lig in p.ligaments:
        t = f"ligaments.{lig.name}"
        table(t)
        kv(t, "stiffness", lig.stiffness)
        kv(t, "reference_strain", lig.reference_strain)
        kv(t, "femur_point_m", lig.femur_point_m)
        kv(t, "tibia_point_m", lig.tibia_point_m)
        if lig.wrap:
            kv(t, "wrap", lig.wrap)
    for w in p.wrap_objects:
        t = f"wrap_objects.{w.name}"
        table(t)
        kv(t, "kind", w.kind)
        kv(t, "body", w.body)
        kv(t, "translation", w.translation)
        kv(t, "xyz_body_rotation", w.xyz_body_rotation)
        kv(t, "quadrant", w.quadrant)
        if w.kind == "cylinder":
            kv(t, "radius", w.radius)
            kv(t, "length", w.length)
        else:
            kv(t, "dimensions", w.dimensions)
    for comp in COMPARTMENTS:
        t = f"contact.{comp}"
        c = p.contact[comp]
        table(t)
        kv(t, "youngs_modulus", c.youngs_modulus)
        kv(t, "poissons_ratio", c.poissons_ratio)
        kv(t, "layer_thickness", c.layer_thickness)
        kv(t, "layer_law", c.layer_law)
    for comp in COMPARTMENTS:
        t = f"condyles.{comp}"
        f = p.condyles[comp]
        table(t)
        kv(t, "center_m", f.center_m)
        kv(t, "bone_semi_axes_m", f.bone_semi_axes_m)
        kv(t, "cartilage_thickness_m", f.cartilage_thickness_m)
    for comp in COMPARTMENTS:
        t = f"plateaus.{comp}"
        pl = p.plateaus[comp]
        table(t)
        kv(t, "centroid_m", pl.centroid_m)
        kv(t, "posterior_slope_deg", math.degrees(pl.posterior_slope))
        kv(t, "frontal_slope_deg", math.degrees(pl.frontal_slope))
    table("shank")
    kv("shank", "mass_kg", p.shank.mass_kg)
    kv("shank", "com_m", p.shank.com_m)
    if p.shank.inertia_kg_m2 is not None:
        kv("shank", "inertia_kg_m2", p.shank.inertia_kg_m2)
    return "\n".join(lines).lstrip("\n") + "\n"


def save_parameters(p: KneeParameters, path: str | Path, header: str | None = None,
                    sources: dict | None = None) -> Path:
    path = Path(path)
    path.write_text(to_toml(p, header, sources))
    return path
