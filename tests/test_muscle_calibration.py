import numpy as np
import pytest

from knee3d.experiments.muscle_calibration import apply_scales, calibrate_muscles, model_torques
from knee3d.muscle_parameters import base_muscle_file, load_muscle_set
from knee3d.patellofemoral import load_patellofemoral


@pytest.mark.slow
def test_calibration_recovers_known_force_scales(params):
    """Torques made by the model itself with known force scales at 45 deg: the fit from the
    unscaled muscles recovers the scales (slack-length scales held at 1 by their prior)."""
    muscles = load_muscle_set(base_muscle_file())
    pf = load_patellofemoral()
    truth = np.array([1.15, 0.9, 1.0, 1.0, 1.0, 1.0])
    angles = np.array([45.0])
    model, failed = model_torques(params, apply_scales(muscles, truth), pf, angles)
    assert failed == 0
    targets = {t: {"flexion_deg": angles, "mean": model[t], "sd": np.array([5.0])} for t in model}
    res = calibrate_muscles(params, muscles, pf, targets, angles, max_evaluations=40)
    assert res.success, res.message
    np.testing.assert_allclose(res.x[:2], truth[:2], rtol=2e-3)
    assert res.rms_normalized(res.after) < 0.01 < res.rms_normalized(res.before)


def test_apply_scales_is_a_copy():
    muscles = load_muscle_set(base_muscle_file())
    scaled = apply_scales(muscles, np.array([2.0, 0.5, 1.1, 1.0, 1.0, 1.0]))
    assert scaled.muscle("VLAT").max_isometric_force == 2.0 * muscles.muscle("VLAT").max_isometric_force
    assert scaled.muscle("BFLH").max_isometric_force == 0.5 * muscles.muscle("BFLH").max_isometric_force
    assert scaled.muscle("RF").tendon_slack_length == pytest.approx(1.1 * muscles.muscle("RF").tendon_slack_length)
    assert muscles.muscle("VLAT").max_isometric_force != scaled.muscle("VLAT").max_isometric_force
