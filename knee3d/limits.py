"""The model's range: the flexion angles it covers, the loads it refuses, and the checks that say when a
solved state leaves its laws' range of validity. Every limit is defined here, once, with its source.

Converged is not valid. A state can satisfy its equations to tolerance and still be outside what its
force laws were made for, or under a load that the data behind the model never covered; each check
returns a short reason (``name value > limit``), and every result carries them as
``validity_reasons`` beside ``converged`` (``valid`` is converged with no reason).

**Flexion angles** (``FLEXION_RANGE_DEG``): the passive knee covers 0-120 deg (the range of the laxity
data and the passive path); the isometric knee 0-100 deg (the fitted patellar track). An angle outside
its range is refused before any work, naming the range in degrees and radians.

**Loads refused up front** (``TIBIAL_LOAD_LIMITS``, ``refused_above``): loads that no physiology
allows; a larger one is an error, not a result:

* anterior-posterior force 2000 N: 10x the largest drawer load of the packaged laxity data (200 N), and
  about the ultimate load of the young human ACL (2160 +- 157 N, Woo et al. 1991, Am J Sports Med 19:217);
* compression (either sign) 20 kN: 5x the largest tibiofemoral contact force of the packaged maximum
  isometric sweeps (3.8 kN); near it the default knee's cartilage layers crush (their force is bounded by
  2 pi K h sqrt(R1 R2), 20 and 22 kN, medial and lateral, ``docs/model.md``);
* varus-valgus moment 100 N m and internal-external moment 50 N m: 10x the laxity data's loads (10 and
  5 N m).

**Validity reasons** (``ValidityLimits``):

* **load beyond the data** (``covered``): a tibial load larger than any the packaged data and tests cover
  (laxity data: 200 N drawer, 10 N m varus-valgus, 5 N m internal-external; compression up to the 3.8 kN
  contact force of the isometric sweeps, rounded to 4 kN; no distraction);
* **cartilage layer depth** delta/h <= 0.5: the thin linear layer (p = K d/h) is a small-strain law;
  beyond half the layer thickness it is no longer a fair approximation (``docs/model.md`` section 3
  compares it with the nonlinear law). Under the nonlinear Blankevoort (1991) law the force stays defined
  to delta -> h, but a cartilage layer compressed past half its thickness is far beyond measured
  deformations of loaded human cartilage (six human patellofemoral joints under ~3.3 MPa mean contact
  stress: relative thickness change 7-9 %, peak local strains 12-16 %; "Two-dimensional strain fields on
  the cross-section of the human patellofemoral joint under physiological loading", PMC2980285), so the
  flag stands for both laws: the contact geometry or stiffness, not the law, is then the suspect;
* **ligament strain** <= 0.171: the ultimate tensile strain of human medial collateral ligament
  (longitudinal specimens, 17.1 +- 1.5 %, Quapp & Weiss 1998, J Biomech Eng 120:757); no bundle-specific
  failure strains are used, so one limit serves every bundle (and the patellar stabilizers);
* **tibial displacement**: the tibial origin within 25 mm of the femoral origin anteroposteriorly and
  mediolaterally, adduction within +-20 deg and internal-external rotation within +-45 deg. The data the
  model is compared with stay well inside (laxities up to 12 mm and 22 deg, passive in vivo rotation up to
  45 deg external; the packaged sweeps up to 12 mm and 19 deg): beyond, the contact surfaces and the
  ligament attachments are used far outside the region they were fitted to;
* **muscle active range**: an activated muscle (activation >= 0.5) whose fibre length gives an active
  force-length factor below 0.01 produces (almost) no active force: its fibre is outside the curve's
  active range (Millard 2012: 0.444-1.812 optimal lengths), so its force and moment are those of a
  passive structure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import Knee3dError

# ----------------------------------------------------------------------------------------------
# flexion angles

FLEXION_RANGE_DEG = {"passive": (0.0, 120.0), "isometric": (0.0, 100.0)}
_ANGLE_SLACK = 1e-9  # deg: an angle computed in radians and back is still in range


def _range_text(lo_deg: float, hi_deg: float) -> str:
    return f"{np.radians(lo_deg):.3g}-{np.radians(hi_deg):.3g} rad ({lo_deg:g}-{hi_deg:g} deg)"


def check_flexion_rad(flexion_rad: float, knee: str = "passive") -> float:
    """``flexion_rad`` as a float, or a :class:`Knee3dError` naming the ``knee`` kind's range in radians and
    degrees (and asking whether degrees were passed where they would be in range)."""
    lo, hi = FLEXION_RANGE_DEG[knee]
    try:
        x = float(flexion_rad)
    except (TypeError, ValueError):
        raise Knee3dError(f"flexion must be a number of radians, got {flexion_rad!r}") from None
    if not np.isfinite(x) or not np.radians(lo - _ANGLE_SLACK) <= x <= np.radians(hi + _ANGLE_SLACK):
        hint = "; did you pass degrees?" if np.isfinite(x) and lo <= x <= hi and x > np.radians(hi) else ""
        raise Knee3dError(f"flexion {x:g} rad is outside {_range_text(lo, hi)} for the {knee} knee{hint}")
    return x


def check_flexion_deg(angles_deg, knee: str = "passive") -> np.ndarray:
    """The angles (deg) as an array, or a :class:`Knee3dError` naming the first one outside the ``knee`` kind's
    range (in degrees and radians)."""
    lo, hi = FLEXION_RANGE_DEG[knee]
    try:
        a = np.asarray(list(angles_deg), float)
    except TypeError:  # one angle
        a = np.asarray([angles_deg], float)
    except ValueError:
        raise Knee3dError(f"flexion angles must be numbers (deg), got {angles_deg!r}") from None
    if a.size == 0:
        raise Knee3dError("no flexion angles given")
    if not np.all(np.isfinite(a)):
        raise Knee3dError(f"flexion angles must be finite numbers, got {a}")
    bad = a[(a < lo - _ANGLE_SLACK) | (a > hi + _ANGLE_SLACK)]
    if bad.size:
        raise Knee3dError(f"flexion angle {bad[0]:g} deg is outside the model's range {lo:g}-{hi:g} deg "
                          f"({np.radians(lo):.3g}-{np.radians(hi):.3g} rad) for the {knee} knee")
    return a


# ----------------------------------------------------------------------------------------------
# loads

@dataclass(frozen=True)
class LoadLimit:
    """One component of a tibial load: ``covered`` is the largest magnitude the packaged data and tests
    cover (beyond it a result is flagged), ``refused_above`` the largest any physiology allows (beyond it
    the load is refused); ``min_covered`` the smallest signed value covered (0: only one direction)."""

    field: str
    unit: str
    covered: float
    refused_above: float
    source: str
    min_covered: float | None = None  # None: -covered (both directions)


TIBIAL_LOAD_LIMITS = {
    "anterior_force_N": LoadLimit("anterior_force_N", "N", 200.0, 2000.0,
                                  "laxity data: 100 N cadaver and 200 N in vivo drawers; ACL ultimate load "
                                  "2160 N (Woo 1991)"),
    "compression_N": LoadLimit("compression_N", "N", 4000.0, 20000.0,
                               "isometric sweeps: tibiofemoral contact up to 3.8 kN; layers crush near 20 kN",
                               min_covered=0.0),
    "varus_moment_Nm": LoadLimit("varus_moment_Nm", "N m", 10.0, 100.0, "laxity data: 10 N m varus-valgus"),
    "internal_moment_Nm": LoadLimit("internal_moment_Nm", "N m", 5.0, 50.0,
                                    "laxity data: 5 N m internal-external"),
}


def check_load_value(field: str, value: float, name: str | None = None) -> float:
    """``value`` of the tibial load component ``field`` as a float, or a :class:`Knee3dError` naming
    ``name`` (default the field) and the limit (:data:`TIBIAL_LOAD_LIMITS`)."""
    lim = TIBIAL_LOAD_LIMITS[field]
    name = name or field
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise Knee3dError(f"{name} must be a number ({lim.unit}), got {value!r}") from None
    if not np.isfinite(v):
        raise Knee3dError(f"{name} must be a finite number ({lim.unit}), got {v}")
    if abs(v) > lim.refused_above:
        raise Knee3dError(f"{name} = {v:g} {lim.unit} is beyond {lim.refused_above:g} {lim.unit}, more than any "
                          f"knee carries ({lim.source}); the model covers up to {lim.covered:g} {lim.unit}")
    return v


def load_reasons(load) -> list[str]:
    """Reasons of a tibial load (any object with :data:`TIBIAL_LOAD_LIMITS`' fields) beyond what the
    data cover."""
    out = []
    for f, lim in TIBIAL_LOAD_LIMITS.items():
        v = float(getattr(load, f))
        lo = -lim.covered if lim.min_covered is None else lim.min_covered
        if v > lim.covered:
            out.append(f"load_{f} {v:g} > {lim.covered:g} (beyond the data)")
        elif v < lo:
            out.append(f"load_{f} {v:g} < {lo:g} (beyond the data)")
    return out


# ----------------------------------------------------------------------------------------------
# solved states

@dataclass(frozen=True)
class ValidityLimits:
    layer_depth_ratio: float = 0.5
    ligament_strain: float = 0.171
    active_force_fraction: float = 0.01
    activation_threshold: float = 0.5
    tibia_translation_m: float = 0.025  # anteroposterior and mediolateral
    tibia_adduction_rad: float = float(np.radians(20.0))
    tibia_internal_rotation_rad: float = float(np.radians(45.0))


LIMITS = ValidityLimits()


def clinical_tibial_pose(q) -> dict:
    """The tibial pose of configuration ``q`` on the flexed clinical axes: {"ap": m, "pd": m, "ml": m,
    "adduction": rad, "internal_rotation": rad}. ap along the floating axis Rz(-phi) x_F (anterior +), pd
    along Rz(-phi) y_F (proximal +), ml along z_F (lateral +): the Grood & Suntay components at zero
    adduction."""
    q = np.asarray(q, float)
    c, s = np.cos(q[3]), np.sin(q[3])
    return {"ap": c * q[0] - s * q[1], "pd": s * q[0] + c * q[1], "ml": q[2], "adduction": q[4],
            "internal_rotation": q[5]}


def pose_reasons(q, limits: ValidityLimits = LIMITS) -> list[str]:
    """Reasons of a tibial pose outside the region the model is fitted to (mm and deg in the text)."""
    if q is None:
        return []
    q = np.asarray(q, float)
    # |ap| and |ml| are bounded by the translation's norm: most states need no more than this test
    if (abs(q[4]) <= limits.tibia_adduction_rad and abs(q[5]) <= limits.tibia_internal_rotation_rad
            and q[0] * q[0] + q[1] * q[1] + q[2] * q[2] <= limits.tibia_translation_m ** 2):
        return []
    if not np.all(np.isfinite(q)):
        return []
    p = clinical_tibial_pose(q)
    out = [f"tibia_{k}_mm {1e3 * p[k]:.1f} beyond +-{1e3 * limits.tibia_translation_m:g}"
           for k in ("ap", "ml") if abs(p[k]) > limits.tibia_translation_m]
    for k, lim in (("adduction", limits.tibia_adduction_rad), ("internal_rotation", limits.tibia_internal_rotation_rad)):
        if abs(p[k]) > lim:
            out.append(f"tibia_{k}_deg {np.degrees(p[k]):.1f} beyond +-{np.degrees(lim):g}")
    return out


def _contact_flags(contact, limits):
    out = []
    if not np.any(contact.depth_ratio > limits.layer_depth_ratio):
        return out
    for side, r in zip(("medial", "lateral"), contact.depth_ratio):
        if np.isfinite(r) and r > limits.layer_depth_ratio:
            out.append(f"tf_{side}_depth_ratio {r:.2f} > {limits.layer_depth_ratio:g}")
    return out


def _ligament_flags(names, ligaments, limits, prefix="lig"):
    e = np.asarray(ligaments.strains)
    return [f"{prefix}_{names[i]}_strain {e[i]:.3f} > {limits.ligament_strain:g}"
            for i in np.flatnonzero(e > limits.ligament_strain)]


def passive_validity(knee, state, limits: ValidityLimits = LIMITS, load=None) -> list[str]:
    """Reasons of a passive knee state (``KneeState``): contact depths, ligament strains, the tibial pose
    and (given) the load beyond the data."""
    out = load_reasons(load) if load is not None else []
    if state is None:
        return out
    return (_contact_flags(state.contact, limits) + _ligament_flags(knee.ligaments.names, state.ligaments, limits)
            + pose_reasons(state.q, limits) + out)


def isometric_validity(knee, state, limits: ValidityLimits = LIMITS) -> list[str]:
    """Reasons of an isometric state (``IsometricState``): contact depths, ligament and patellar
    stabilizer strains, the tibial pose, and activated muscles outside their active force-length range."""
    if state is None:
        return []
    out = _contact_flags(state.contact, limits)
    out += _ligament_flags(knee.passive.ligaments.names, state.ligaments, limits)
    out += _ligament_flags(knee.stabilizers.names, state.stabilizers, limits, prefix="pfl")
    out += pose_reasons(state.q, limits)
    active = np.flatnonzero(np.asarray(state.activation) >= limits.activation_threshold)
    if active.size == 0:
        return out
    ln = np.asarray(state.hill.normalized_fiber_length)[active]
    fl = knee.hill.active_force_length(ln)
    for n, f, l in zip([knee.muscle_names[i] for i in active], fl, ln):
        if not np.isfinite(f) or f < limits.active_force_fraction:
            where = "slack musculotendon unit" if not np.isfinite(l) else f"fibre {l:.3f} l0"
            out.append(f"mus_{n} active force-length {0.0 if not np.isfinite(f) else f:.3f} < "
                       f"{limits.active_force_fraction:g} ({where})")
    return out
