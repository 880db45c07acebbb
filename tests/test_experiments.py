import dataclasses

import numpy as np
import pytest

from knee3d.errors import Knee3dError
from knee3d.experiments.calibration import LaxityTarget, calibrate_ligaments, load_laxity_targets, model_laxities
from knee3d.experiments.passive import laxity, passive_path

ANGLES = np.arange(0, 91, 15)
IDX = {n: i for i, n in enumerate(("aAC", "pAC", "aPC", "pPC", "aMC", "cMC", "pMC", "aCM", "pCM", "LCL", "mCAP", "lCAP"))}


@pytest.fixture(scope="module")
def unloaded(knee):
    return passive_path(knee, ANGLES)


def test_passive_path_converges_everywhere(knee):
    sweep = passive_path(knee, np.arange(0, 121, 10))
    assert all(r.converged for r in sweep.results)


def _increase(res, names):
    return np.array([sum(l.state.ligaments.tensions[IDX[n]] - u.state.ligaments.tensions[IDX[n]] for n in names)
                     for l, u in zip(res.loaded, res.unloaded)])


def test_drawer_laxity_is_mm_scale_and_carried_by_the_cruciates(knee, unloaded):
    """The ACL is the primary restraint to anterior drawer at every angle, the PCL to posterior
    drawer once it is taut (>= 30 deg; at full extension the default PCL is slack, as in Lenhart
    2015, and the posterior oblique ligament, LCL and capsule hold the tibia)."""
    ant = laxity(knee, "anterior", 100.0, ANGLES, unloaded=unloaded)
    post = laxity(knee, "posterior", 100.0, ANGLES, unloaded=unloaded)
    flexed = ANGLES >= 30
    for res, carriers, where in ((ant, ("aAC", "pAC"), ANGLES >= 0), (post, ("aPC", "pPC"), flexed)):
        assert all(r.converged for r in res.loaded)
        assert np.all((res.displacement > 0.5) & (res.displacement < 15.0)), res.displacement
        carried = _increase(res, carriers)[where]
        for o in IDX:
            if o not in carriers:
                assert np.all(carried > _increase(res, (o,))[where]), o
        # and the carriers take most of the applied 100 N drawer force
        assert np.all(carried > 50.0)


def test_varus_valgus_resisted_by_the_collaterals(knee, unloaded):
    var = laxity(knee, "varus", 10.0, ANGLES, unloaded=unloaded)
    val = laxity(knee, "valgus", 10.0, ANGLES, unloaded=unloaded)
    assert np.all((var.displacement > 0.2) & (var.displacement < 20))
    assert np.all((val.displacement > 0.2) & (val.displacement < 20))
    assert np.all(_increase(var, ("LCL",)) > 20.0)
    assert np.all(_increase(val, ("aMC", "cMC", "pMC", "aCM", "pCM")) > 20.0)
    # varus opens the lateral compartment: lateral contact unloads
    for l, u in zip(var.loaded, var.unloaded):
        assert l.state.contact.force[1] < u.state.contact.force[1] + 1e-9


def test_rotation_tests_and_bad_input(knee, unloaded):
    ir = laxity(knee, "internal", 5.0, ANGLES, unloaded=unloaded)
    assert np.all((ir.displacement > 1) & (ir.displacement < 40))
    with pytest.raises(Knee3dError, match="valid tests"):
        laxity(knee, "sideways", 5.0, ANGLES)
    with pytest.raises(Knee3dError, match="outside the model's range"):
        laxity(knee, "internal", 5.0, [0, 150])
    with pytest.raises(Knee3dError, match=">= 0"):
        laxity(knee, "internal", float("nan"), ANGLES)


def test_packaged_targets():
    targets = load_laxity_targets()
    assert {t.test for t in targets} == {"anterior", "posterior", "varus", "valgus", "internal", "external"}
    assert all(t.spread > 0 for t in targets)


def test_calibration_recovers_a_known_reference_strain(params):
    """Synthetic data made by the model itself at a known aAC reference strain: the fit from a
    perturbed start must recover it (the prior is switched off)."""
    truth = params.with_value("ligaments.pAC.reference_strain", params.ligament("pAC").reference_strain + 0.02)
    angles = (0.0, 30.0)
    stub = [LaxityTarget("anterior", a, 100.0, 0.0, 1.0, "mm", "synthetic") for a in angles]
    values, failed = model_laxities(truth, stub)
    assert failed == 0
    targets = [dataclasses.replace(t, value=float(v)) for t, v in zip(stub, values)]
    res = calibrate_ligaments(params, targets, bundles=("pAC",), prior_weight=0.0, max_evaluations=40)
    assert res.success, res.message
    np.testing.assert_allclose(res.params.ligament("pAC").reference_strain,
                               truth.ligament("pAC").reference_strain, atol=2e-4)
    assert res.rms_normalized(res.model_after) < 0.01 < res.rms_normalized(res.model_before)


def test_bad_laxity_file(tmp_path):
    p = tmp_path / "lax.csv"
    p.write_text("a,b\n1,2\n")
    with pytest.raises(Knee3dError, match="needs the columns"):
        load_laxity_targets(p)
