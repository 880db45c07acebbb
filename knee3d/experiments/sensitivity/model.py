"""The parameters of one isometric model as a single frozen bundle, addressed by dotted paths.

``ModelParameters`` = knee (``KneeParameters``) + muscles (``MuscleSet``) + patellofemoral geometry +
the pad distance. Paths:

* ``ligaments.<bundle>.<field>``, ``contact.<side>.<field>``, ``condyles...``, ``plateaus...``,
  ``shank...``, ``ligament_law.transition_strain``: the knee (``KneeParameters.get_value/with_value``);
* ``muscles.<NAME>.<field>`` with field ``max_isometric_force``, ``optimal_fiber_length``,
  ``tendon_slack_length`` or ``pennation_angle_at_optimal`` (``..._deg`` for degrees), and
  ``muscles.hill.<constant>`` (Hill curve constants);
* ``patellofemoral.stabilizers.<mPFL|lPFL>.stiffness`` (N per unit strain) or ``.reference_strain``,
  and ``patellofemoral.patellar_ligament.length_zero_pose_m`` (the inextensible patellar ligament's
  length);
* ``pad_distance_m``.

A changed bundle is a validated copy; an unknown path raises ``ParameterError`` naming it and the
valid choices.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass

from ...errors import ParameterError
from ...isometric import IsometricKnee
from ...muscle_parameters import MUSCLE_NAMES, HillConstants, MuscleSet, load_muscle_set
from ...parameters import COMPARTMENTS, KneeParameters, load_parameters
from ...patellofemoral import PatellofemoralGeometry, load_patellofemoral
from ...toml_io import check_number, field_error

MUSCLE_FIELDS = ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length",
                 "pennation_angle_at_optimal")
KNEE_ROOTS = ("ligaments", "ligament_law", "contact", "condyles", "plateaus", "shank")


@dataclass(frozen=True)
class ModelParameters:
    """Everything an :class:`~knee3d.isometric.IsometricKnee` is built from."""

    knee: KneeParameters
    muscles: MuscleSet
    patellofemoral: PatellofemoralGeometry
    pad_distance_m: float = 0.35

    @classmethod
    def load(cls, params=None, muscles=None, patellofemoral=None, pad_distance_m: float = 0.35):
        """From files (None: the packaged defaults)."""
        return cls(load_parameters(params), load_muscle_set(muscles), load_patellofemoral(patellofemoral),
                   float(pad_distance_m))

    def build(self) -> IsometricKnee:
        return IsometricKnee(self.knee, self.muscles, self.patellofemoral, pad_distance_m=self.pad_distance_m)

    # ----- paths ---------------------------------------------------------------------------------
    def get_value(self, path: str):
        root = path.split(".")[0]
        if path == "pad_distance_m":
            return self.pad_distance_m
        if root == "muscles":
            return _muscle_get(self.muscles, path)
        if root == "patellofemoral":
            return _pf_get(self.patellofemoral, path)
        if root in KNEE_ROOTS:
            try:
                return self.knee.get_value(path)
            except KeyError as exc:
                raise ParameterError(exc.args[0]) from None
        raise ParameterError(f"{path}: unknown parameter root {root!r}; valid: {', '.join(KNEE_ROOTS)}, "
                             "muscles, patellofemoral, pad_distance_m")

    def with_value(self, path: str, value) -> "ModelParameters":
        """A validated copy with the value at ``path`` replaced."""
        root = path.split(".")[0]
        if path == "pad_distance_m":
            v = float(value)
            if not (math.isfinite(v) and 0.1 <= v <= 0.6):
                raise ParameterError(f"pad_distance_m: must lie in [0.1, 0.6] m, got {value}")
            return dataclasses.replace(self, pad_distance_m=v)
        if root == "muscles":
            return dataclasses.replace(self, muscles=_muscle_with(self.muscles, path, value))
        if root == "patellofemoral":
            return dataclasses.replace(self, patellofemoral=_pf_with(self.patellofemoral, path, value))
        self.get_value(path)  # unknown paths -> ParameterError
        try:
            knee = self.knee.with_value(path, value)
        except KeyError as exc:
            raise ParameterError(exc.args[0]) from None
        return dataclasses.replace(self, knee=knee)

    def with_values(self, values: dict) -> "ModelParameters":
        """A copy with every ``{path: value}`` replaced; the knee is validated once, after all
        replacements (validating per value made this the bulk of a sample's set-up)."""
        knee_vals = {p: v for p, v in values.items() if p.split(".")[0] in KNEE_ROOTS}
        new = self
        for path, v in values.items():
            if path not in knee_vals:
                new = new.with_value(path, v)
        if knee_vals:
            for path in knee_vals:
                self.get_value(path)  # unknown paths -> ParameterError
            try:
                knee = self.knee.with_values(knee_vals)
            except KeyError as exc:
                raise ParameterError(exc.args[0]) from None
            new = dataclasses.replace(new, knee=knee)
        return new

    def children(self, prefix: str) -> tuple[str, ...]:
        """Names that may replace a ``*`` after ``prefix`` (e.g. ``ligaments`` -> the 12 bundles)."""
        if prefix == "ligaments":
            return tuple(self.knee.ligament_names)
        if prefix in ("contact", "condyles", "plateaus"):
            return COMPARTMENTS
        if prefix == "muscles":
            return tuple(self.muscles.names)
        if prefix == "patellofemoral.stabilizers":
            return tuple(st.name for st in self.patellofemoral.stabilizers)
        raise ParameterError("'*' may follow ligaments, contact, condyles, plateaus, muscles or "
                             f"patellofemoral.stabilizers, not {prefix!r}")

    def digest(self) -> str:
        """A stable fingerprint of every value (reprs of the frozen dataclasses)."""
        h = hashlib.sha256()
        for part in (self.knee, self.muscles, self.patellofemoral, self.pad_distance_m):
            h.update(repr(part).encode())
        return h.hexdigest()


def _muscle_parts(path):
    parts = path.split(".")
    if len(parts) != 3:
        raise ParameterError(f"{path}: muscle paths are muscles.<NAME>.<field> or muscles.hill.<constant>")
    return parts[1], parts[2]


def _muscle_get(ms: MuscleSet, path: str):
    name, fld = _muscle_parts(path)
    if name == "hill":
        names = [f.name for f in dataclasses.fields(HillConstants)]
        if fld not in names:
            raise ParameterError(f"{path}: no Hill constant {fld!r}; valid: {', '.join(names)}")
        return getattr(ms.hill, fld)
    if name not in ms.names:
        raise ParameterError(f"{path}: unknown muscle {name!r}; valid: {', '.join(MUSCLE_NAMES)}, hill")
    m = ms.muscle(name)
    if fld.endswith("_deg") and fld[:-4] in MUSCLE_FIELDS:
        return math.degrees(getattr(m, fld[:-4]))
    if fld not in MUSCLE_FIELDS:
        raise ParameterError(f"{path}: no muscle field {fld!r}; valid: {', '.join(MUSCLE_FIELDS)}")
    return getattr(m, fld)


def _muscle_with(ms: MuscleSet, path: str, value) -> MuscleSet:
    _muscle_get(ms, path)  # validates the path
    name, fld = _muscle_parts(path)
    v = float(value)
    if not math.isfinite(v):
        raise ParameterError(f"{path}: must be finite, got {value}")
    if name == "hill":
        if fld == "curves":
            raise ParameterError(f"{path}: the curve family is not a number")
        return dataclasses.replace(ms, hill=dataclasses.replace(ms.hill, **{fld: v}))  # validated by HillConstants
    if fld.endswith("_deg"):
        fld, v = fld[:-4], math.radians(v)
    return ms.replace_muscle(name, **{fld: v})


PF_STABILIZER_FIELDS = ("stiffness", "reference_strain")
PF_LIGAMENT_FIELDS = ("length_zero_pose_m",)


def _pf_parts(pf: PatellofemoralGeometry, path: str):
    """(kind, index or None, field) of a patellofemoral path; ParameterError naming the choices."""
    parts = path.split(".")
    names = [st.name for st in pf.stabilizers]
    if len(parts) == 4 and parts[1] == "stabilizers":
        if parts[2] not in names:
            raise ParameterError(f"{path}: unknown stabilizer {parts[2]!r}; valid: {', '.join(names)}")
        if parts[3] not in PF_STABILIZER_FIELDS:
            raise ParameterError(f"{path}: no stabilizer field {parts[3]!r}; valid: {', '.join(PF_STABILIZER_FIELDS)}")
        return "stabilizers", names.index(parts[2]), parts[3]
    if len(parts) == 3 and parts[1] == "patellar_ligament":
        if parts[2] not in PF_LIGAMENT_FIELDS:
            raise ParameterError(f"{path}: no patellar-ligament field {parts[2]!r}; valid: {', '.join(PF_LIGAMENT_FIELDS)}")
        return "patellar_ligament", None, parts[2]
    raise ParameterError(f"{path}: patellofemoral paths are patellofemoral.stabilizers.<{'|'.join(names)}>."
                         f"<{'|'.join(PF_STABILIZER_FIELDS)}> or patellofemoral.patellar_ligament.length_zero_pose_m")


def _pf_get(pf: PatellofemoralGeometry, path: str):
    kind, i, fld = _pf_parts(pf, path)
    obj = pf.stabilizers[i] if kind == "stabilizers" else pf.patellar_ligament
    return getattr(obj, fld)


def _pf_with(pf: PatellofemoralGeometry, path: str, value) -> PatellofemoralGeometry:
    """A copy with one stabilizer or patellar-ligament value replaced, checked as the file loader does
    (stiffness and length > 0, reference strain > -1)."""
    kind, i, fld = _pf_parts(pf, path)
    v = check_number(float(value), None, path, positive=fld != "reference_strain")
    if fld == "reference_strain" and not v > -1.0:
        raise field_error(None, path, f"must exceed -1, got {v}")
    if kind == "stabilizers":
        stabs = list(pf.stabilizers)
        stabs[i] = dataclasses.replace(stabs[i], **{fld: v})
        return dataclasses.replace(pf, stabilizers=tuple(stabs))
    return dataclasses.replace(pf, patellar_ligament=dataclasses.replace(pf.patellar_ligament, **{fld: v}))
