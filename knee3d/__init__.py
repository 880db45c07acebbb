"""knee3d: a fast, open 3-D musculoskeletal model of the human knee (after Kim 1998).

Public API (``docs/api.md``; everything else is detail)::

    knee = knee3d.load_knee()                               # the packaged, calibrated passive knee
    res = knee3d.solve(knee, "anterior", 30, load=100)      # one angle, in degrees: a TaskResult
    res.displacement_mm, res.ligament_forces_N["aAC"], res.valid, res.validity_reasons
    sweep = knee3d.solve(knee, "passive", [0, 30, 60])      # several angles: a TaskSweep
    sweep.to_csv("passive.csv"); knee3d.read_csv("passive.csv"); sweep.to_dataframe()
    iso = knee3d.load_isometric_knee()                      # muscles, patella, pad
    ext = knee3d.solve(iso, "extension", 45)                # ext.torque_Nm, ext.muscle_forces_N["VLAT"]

The solver-level functions take SI units and radians: ``solve_equilibrium(knee, flexion_rad, load)``;
every entry point refuses an angle outside the knee's range and a load beyond what any knee carries.
"""

from .api import TASK_NAMES, TaskResult, TaskSweep, load_isometric_knee, load_knee, read_csv, solve
from .equilibrium import (EquilibriumResult, PassiveKnee, SolverOptions, TibialLoad, solve_equilibrium,
                          solve_with_continuation)
from .errors import ContactError, EquilibriumNotConverged, Knee3dError, Knee3dWarning, ParameterError
from .experiments.calibration import calibrate_ligaments, load_laxity_targets
from .experiments.isometric import isometric_sweep
from .experiments.passive import LAXITY_TESTS, PassiveConditions, laxity, passive_path
from .isometric import IsometricKnee, IsometricResult, IsometricTask
from .limits import FLEXION_RANGE_DEG, LIMITS, TIBIAL_LOAD_LIMITS, ValidityLimits
from .parameters import KneeParameters, load_parameters, save_parameters

__version__ = "0.1.0"

__all__ = [
    "ContactError", "EquilibriumNotConverged", "EquilibriumResult", "FLEXION_RANGE_DEG", "IsometricKnee",
    "IsometricResult", "IsometricTask", "Knee3dError", "Knee3dWarning", "KneeParameters", "LAXITY_TESTS", "LIMITS",
    "ParameterError", "PassiveConditions", "PassiveKnee", "SolverOptions", "TASK_NAMES", "TIBIAL_LOAD_LIMITS",
    "TaskResult", "TaskSweep", "TibialLoad", "ValidityLimits", "calibrate_ligaments", "isometric_sweep", "laxity",
    "load_isometric_knee", "load_knee", "load_laxity_targets", "load_parameters", "passive_path", "read_csv",
    "save_parameters", "solve", "solve_equilibrium", "solve_with_continuation",
]
