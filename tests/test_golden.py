"""Golden fixtures: the residuals and Jacobians of both equilibrium problems at fixed poses, and
the CSV headers of the commands, as recorded by ``tests/fixtures/golden/make_golden.py`` before
the model/data split. A structural change must leave all of them where they were: the residual
to 1e-9 of its scale and the Jacobian to 1e-8 of its largest entry per row (the inner root
finders, contact points and wrap geodesics, converge to ~1e-12 from any start)."""

from pathlib import Path

import numpy as np
import pytest

from knee3d.equilibrium import PassiveKnee, TibialLoad
from knee3d.isometric import IsometricKnee
from knee3d.muscle_parameters import load_muscle_set
from knee3d.parameters import load_parameters
from knee3d.patellofemoral import load_patellofemoral

GOLDEN = Path(__file__).parent / "fixtures" / "golden"
DATA = np.load(GOLDEN / "equilibrium.npz")
ISO = sorted({k.rsplit("_", 1)[0] for k in DATA.files if k.startswith("iso_") and k.endswith("_r")})
PAS = sorted({k.rsplit("_", 1)[0] for k in DATA.files if k.startswith("passive_") and k.endswith("_r")})


@pytest.fixture(scope="module")
def iso_parts():
    return load_parameters(), load_muscle_set(), load_patellofemoral()


def _close(r, r0, J, J0, label):
    scale = np.maximum(np.abs(r0).max(), 1.0)
    assert np.abs(r - r0).max() <= 1e-9 * scale, f"{label}: residual moved by {np.abs(r - r0).max():.3e}"
    row = np.maximum(np.abs(J0).max(axis=1, keepdims=True), 1.0)
    err = (np.abs(J - J0) / row).max()
    assert err <= 1e-8, f"{label}: Jacobian moved by {err:.3e} of its rows' scale"


def test_fixture_has_every_pose():
    assert len(ISO) == 30 and len(PAS) == 8
    lifted = [k for k in ISO if k.endswith("lifted")]
    assert len(lifted) == 10 and all(np.all(DATA[k + "_z"][11:13] == 0) for k in lifted)


@pytest.mark.parametrize("key", ISO)
def test_isometric_residual_and_jacobian_unchanged(key, iso_parts):
    knee = IsometricKnee(*iso_parts)
    r, J, _ = knee.evaluate(DATA[key + "_z"], float(DATA[key + "_phi"]), DATA[key + "_activation"])
    _close(r, DATA[key + "_r"], J, DATA[key + "_J"], key)


@pytest.mark.parametrize("key", PAS)
def test_passive_residual_and_jacobian_unchanged(key):
    knee = PassiveKnee(load_parameters())
    deg = float(key.split("_")[1])
    r, J, st = knee.residual(DATA[key + "_x"], np.radians(deg), TibialLoad(compression_N=20.0))
    _close(r, DATA[key + "_r"], J, DATA[key + "_J"], key)
    assert st.generalized_force[3] == pytest.approx(float(DATA[key + "_flexion_moment"]), rel=1e-9, abs=1e-9)


def test_csv_headers_unchanged():
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_golden", GOLDEN / "make_golden.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cli_headers = mod.cli_headers
    recorded = {}
    for line in (GOLDEN / "headers.txt").read_text().splitlines():
        name, cols = line.split(": ", 1)
        recorded[name] = cols.split(",")
    now = cli_headers()
    for name, cols in now.items():
        assert cols == recorded[name], name
    assert set(now) == {k for k in recorded if k.startswith("cli_")}
