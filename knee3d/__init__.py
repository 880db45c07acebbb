"""knee3d: a fast, open 3-D musculoskeletal model of the human knee (after Kim 1998).

Public API (everything else is private detail)::

    params = knee3d.load_parameters()                  # packaged, calibrated knee
    knee = knee3d.PassiveKnee(params)
    res = knee3d.solve_equilibrium(knee, np.radians(30), knee3d.TibialLoad(compression_N=20))
    sweep = knee3d.passive_path(knee, range(0, 91, 5))
    lax = knee3d.laxity(knee, "anterior", 100.0, range(0, 91, 15))
"""

from .equilibrium import (EquilibriumResult, PassiveKnee, SolverOptions, TibialLoad, solve_equilibrium,
                          solve_with_continuation)
from .errors import ContactError, EquilibriumNotConverged, Knee3dError, Knee3dWarning, ParameterError
from .experiments.calibration import calibrate_ligaments, load_laxity_targets
from .experiments.passive import LAXITY_TESTS, PassiveConditions, laxity, passive_path
from .parameters import KneeParameters, load_parameters, save_parameters

__version__ = "0.1.0"

__all__ = [
    "ContactError", "EquilibriumNotConverged", "EquilibriumResult", "Knee3dError", "Knee3dWarning",
    "KneeParameters", "LAXITY_TESTS", "ParameterError", "PassiveConditions", "PassiveKnee", "SolverOptions",
    "TibialLoad", "calibrate_ligaments", "laxity", "load_laxity_targets", "load_parameters", "passive_path",
    "save_parameters", "solve_equilibrium", "solve_with_continuation",
]
