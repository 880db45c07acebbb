"""Rows of solved states: one dict per state, column names as in docs/isometric.md (degrees and
millimetres at this edge; SI inside). The table writers in ``knee3d.outputs.tables`` and the
sensitivity studies both read results through these."""

from __future__ import annotations

import numpy as np

from ..equilibrium import EquilibriumResult, PassiveKnee
from ..limits import clinical_tibial_pose
from .validity import validity_text


def tibial_pose_columns(result: EquilibriumResult) -> dict:
    """Tibial translation of the origin resolved on the flexed clinical axes (mm) and angles (deg).

    ap: along the floating axis Rz(-phi) x_F (anterior +); pd: along Rz(-phi) y_F (proximal +);
    ml: along z_F (lateral +). Equal to the Grood & Suntay components at zero adduction.
    """
    p = clinical_tibial_pose(result.q)
    return {
        "tibia_ap_mm": 1e3 * p["ap"],
        "tibia_pd_mm": 1e3 * p["pd"],
        "tibia_ml_mm": 1e3 * p["ml"],
        "tibia_adduction_deg": np.degrees(p["adduction"]),
        "tibia_internal_rotation_deg": np.degrees(p["internal_rotation"]),
    }


def patellar_pose_columns(q) -> dict:
    """Patellar angles (deg) from knee3d's patellar coordinates (translation, then Rz(-q9) Rx(q10)
    Ry(q11) in F; Lenhart's pf_flex, pf_rot, pf_tilt):

    flexion: q9, about -z (the knee's flexion sense; positive = flexed with the knee);
    tilt: about the patellar long axis y_P, positive = lateral tilt (the lateral edge toward the
        femur, the anterior surface turned laterally) = -q11;
    rotation: about the patellar anterior axis x_P (in the frontal plane), positive = the apex
        (distal pole) moving medially = q10.
    The mediolateral shift is ``patella_z_mm`` (the patellar origin along z_F, lateral +)."""
    return {"patella_flexion_deg": np.degrees(q[9]), "patella_tilt_deg": -np.degrees(q[11]),
            "patella_rotation_deg": np.degrees(q[10])}


def _convergence_columns(result) -> dict:
    return {
        "flexion_deg": np.degrees(result.flexion_rad),
        "converged": bool(result.converged),
        "valid": bool(result.valid),
        "status": result.status,
        "iterations": result.iterations,
        "residual_norm": result.residual_norm,
    }


def element_columns(model, evaluations: dict) -> dict:
    """Every force element's declared outputs (``ForceElement.columns``), in the model's element
    order: adding an element to a knee adds its columns."""
    return model.columns(evaluations)


def state_columns(knee: PassiveKnee, result: EquilibriumResult) -> dict:
    """Convergence, pose, ligament and contact columns of one solved state."""
    row = _convergence_columns(result)
    row.update({
        "force_residual_N": result.force_residual_N,
        "moment_residual_Nm": result.moment_residual_Nm,
    })
    row.update(tibial_pose_columns(result))
    st = result.state
    names = knee.ligaments.names
    if st is None:
        for n in names:
            row[f"lig_{n}_N"] = np.nan
            row[f"lig_{n}_strain"] = np.nan
        row["validity_reasons"] = validity_text(result.validity_reasons)
        return row
    row.update(element_columns(knee.model, {"ligaments": st.ligaments, "tibiofemoral_contact": st.contact}))
    row["flexion_moment_Nm"] = result.flexion_moment_Nm
    row["validity_reasons"] = validity_text(result.validity_reasons)
    return row


def laxity_columns(knee: PassiveKnee, flexion_deg: float, load: float, displacement: float,
                   loaded: EquilibriumResult, unloaded: EquilibriumResult) -> dict:
    """One row of a laxity table: the angle (deg), the load magnitude (N or N m), the displacement from
    the unloaded pose (mm or deg, positive along the load), then the loaded state's columns
    (:func:`state_columns`; ``converged`` only when both solves converged) and the unloaded solve's
    residual norm."""
    row = {"flexion_deg": float(flexion_deg), "load": float(load), "displacement": float(displacement)}
    row["converged"] = bool(loaded.converged and unloaded.converged)
    for k, v in state_columns(knee, loaded).items():
        if k not in ("flexion_deg", "converged"):
            row[k] = v
    row["valid"] = bool(row["converged"] and loaded.valid)
    row["unloaded_residual_norm"] = unloaded.residual_norm
    return row


def isometric_columns(knee, result) -> dict:
    """One row of an isometric sweep table (names as in docs/isometric.md). ``pad_force_N`` is the pad's
    push against the contraction, -s P (positive in both tasks; ``IsometricResult.pad_force_N``).
    ``mus_<name>_flexion_moment_arm_mm`` is -dL/dphi with the patella held: 0 for the quadriceps, which
    insert on the patella (their moment reaches the tibia through the patellar ligament)."""
    row = _convergence_columns(result)
    row["torque_Nm"] = result.torque_Nm
    st = result.state
    row["pad_force_N"] = result.pad_force_N
    row.update(tibial_pose_columns(result))
    for k in ("tibia_force_residual_N", "tibia_moment_residual_Nm", "patella_force_residual_N",
              "patella_moment_residual_Nm", "gap_residual_m", "length_residual_m"):
        row[k] = getattr(result, k)
    if st is None:
        row["validity_reasons"] = validity_text(result.validity_reasons)
        return row
    row.update(element_columns(knee.model, st.evaluations))
    q = result.q
    for i, name in enumerate(("x", "y", "z")):
        row[f"patella_{name}_mm"] = 1e3 * q[6 + i]
    row.update(patellar_pose_columns(q))
    row["validity_reasons"] = validity_text(result.validity_reasons)
    return row
