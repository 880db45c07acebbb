"""Parameter sensitivity studies of the isometric knee (``knee3d sensitivity``, docs/sensitivity.md).

* ``space``: a parameter space as data (TOML: paths, bounds, distributions), validated;
* ``model``: ``ModelParameters``, the knee + muscle + patellofemoral parameters behind dotted paths;
* ``local``: derivatives at the nominal equilibrium by the implicit function theorem (and the
  finite-difference check);
* ``global_``: Morris and Sobol designs and indices (SALib);
* ``solve`` / ``runner`` / ``store``: solving samples serially or on Dask, the resumable result folder;
* ``outputs``: scalar outputs (a column at an angle, its max/min/mean over the angles).
"""

from .global_ import analyze, design
from .local import fd_sensitivities, local_sensitivities, local_table
from .model import ModelParameters
from .outputs import parse_outputs
from .runner import StudySpec, run_study
from .solve import nominal_solution
from .space import ParameterSpace, load_space, space_from_dict

__all__ = ["ModelParameters", "ParameterSpace", "StudySpec", "analyze", "design", "fd_sensitivities",
           "load_space", "local_sensitivities", "local_table", "nominal_solution", "parse_outputs", "run_study",
           "space_from_dict"]
