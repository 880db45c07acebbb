import os

# the tests' small dense solves run many times faster single-threaded on 2 shared cores (BLAS
# threads contend with each other and with numba); set before numpy loads, unless the caller chose
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from knee3d.equilibrium import PassiveKnee
from knee3d.parameters import base_parameter_path, default_parameter_path, load_parameters

settings.register_profile("knee3d", derandomize=True, max_examples=25, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("knee3d")


@pytest.fixture(scope="session")
def params():
    return load_parameters(default_parameter_path())


@pytest.fixture(scope="session")
def base_params():
    return load_parameters(base_parameter_path())


@pytest.fixture(scope="session")
def knee(params):
    return PassiveKnee(params)


@pytest.fixture(scope="session")
def model():
    """The packaged knee, muscles and patellofemoral geometry as one sensitivity model."""
    from knee3d.experiments.sensitivity.model import ModelParameters
    return ModelParameters.load()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def central_difference(fun, x, h):
    """Column j = (fun(x + h e_j) - fun(x - h e_j)) / 2h, for vector- or scalar-valued fun."""
    x = np.asarray(x, float)
    cols = []
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = h
        cols.append((np.asarray(fun(x + e)) - np.asarray(fun(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)
