"""Musculotendon units: paths (``knee3d.paths``) times the isometric Hill equation.

Paths (Lenhart et al. 2015 geometry, ``muscle_parameters``): :class:`MusclePaths` is the path set
(:class:`knee3d.paths.PathSet`) of a :class:`MuscleSet`: musculotendon length L_MT(q), dL/dq (the
moment arm about q_k is r_k = -dL/dq_k) and d2L/dq2, exact, with cylinder and ellipsoid wrapping.

The Hill model is :class:`HillModel` (Zajac 1989; Millard 2012 or Thelen 2003 curves; linear
tendon), solved per muscle in a compiled kernel (:mod:`knee3d.hill`, re-exported here).
"""

from __future__ import annotations

import numpy as np

from .hill import (MILLARD, PASSIVE_ONSET_BLEND, THELEN, HillModel,  # noqa: F401  (re-exported)
                   HillSolution, MuscleSolveError, passive_force_length)
from .kinematics import lenhart_pose_to_q  # noqa: F401  (re-exported: a pose map of the source model)
from .muscle_parameters import MuscleSet
from .paths import (PathEvaluation, PathSet, cylinder_wrap, ellipsoid_wrap,  # noqa: F401  (re-exported)
                    rotation_xyz)


class MusclePaths(PathSet):
    """The musculotendon paths of a :class:`MuscleSet` (in its order), built once, evaluated at any
    KinematicState (see :class:`knee3d.paths.PathSet`)."""

    def __init__(self, muscle_set: MuscleSet, ellipsoid_chords: int = 32):
        super().__init__(muscle_set.names, muscle_set.muscles, muscle_set.wrap_objects, ellipsoid_chords)
        self.muscle_set = muscle_set


# ----------------------------------------------------------------------------------------------
# generalized forces

def muscle_generalized_force(tendon_force, dforce_dlength, dL, d2L=None):
    """tau = -sum_m F_T,m dL_m/dq (12,), and its exact Jacobian
    dtau/dq = -sum_m [(dF_T/dL)_m dL_m dL_m^T + F_T,m d2L_m] (12, 12) when ``d2L`` is given."""
    F = np.asarray(tendon_force, float)
    tau = -F @ dL
    if d2L is None:
        return tau, None
    dF = np.asarray(dforce_dlength, float)
    jac = -np.einsum("m,mk,mj->kj", dF, dL, dL) - np.einsum("m,mkj->kj", F, d2L)
    return tau, jac
