"""Global studies on a two-worker dask cluster on loopback: the same rows as a serial run, also
when a worker process is killed while tasks are in flight; the command on an existing scheduler,
and resume."""

import csv
import os
import signal

import pytest

pytest.importorskip("distributed")

from dask.distributed import Client  # noqa: E402

from knee3d.cli import main  # noqa: E402
from knee3d.experiments.sensitivity.runner import StudySpec, local_cluster, run_study  # noqa: E402
from knee3d.experiments.sensitivity.solve import nominal_solution  # noqa: E402
from knee3d.experiments.sensitivity.space import space_from_dict  # noqa: E402

ANGLES = (40.0, 50.0)
SPEC = StudySpec("morris", "extension", ANGLES, samples=4, seed=7)  # 12 samples


@pytest.fixture(scope="module")
def space(model):
    return space_from_dict({"parameters": [
        {"path": "ligaments.pAC.stiffness", "relative": [0.7, 1.3]},
        {"name": "cartilage_E", "paths": ["contact.*.youngs_modulus"], "relative": [0.5, 2.0]}]}, model)


@pytest.fixture(scope="module")
def nominal(model):
    return nominal_solution(model, "extension", ANGLES)


@pytest.fixture(scope="module")
def serial(model, space, nominal, tmp_path_factory):
    folder = tmp_path_factory.mktemp("serial")
    run_study(model, space, SPEC, folder, nominal=nominal, progress=False)
    return _rows(folder)


def _rows(folder):
    """results.csv keyed by (sample, angle), without the timing column."""
    out = {}
    for r in csv.DictReader((folder / "results.csv").open()):
        r.pop("solve_time_s")
        out[(int(r["sample"]), float(r["flexion_deg"]))] = r
    return out


def test_two_local_workers_give_the_serial_rows(model, space, nominal, serial, tmp_path):
    run = run_study(model, space, SPEC, tmp_path, workers=2, nominal=nominal, progress=False)
    assert run.computed == 12 and not run.failed_samples
    got = _rows(tmp_path)
    assert got.keys() == serial.keys() and len(got) == 24
    assert got == serial  # every column, to the last digit: samples do not depend on where they ran
    assert all(r["converged"] == "true" for r in got.values())


def test_a_killed_worker_does_not_change_the_result(model, space, nominal, serial, tmp_path):
    cluster = local_cluster(2)
    client = Client(cluster)
    try:
        pids = client.run(os.getpid)
        assert len(pids) == 2
        killed = {}

        def kill_a_busy_worker(run):
            if killed:
                return
            busy = {w: keys for w, keys in client.processing().items() if keys}
            addr = sorted(busy)[0]
            killed.update(addr=addr, tasks=list(busy[addr]), done_before=run.computed)
            os.kill(pids[addr], signal.SIGKILL)

        run = run_study(model, space, SPEC, tmp_path, client=client, nominal=nominal, progress=False,
                        on_batch=kill_a_busy_worker)
        assert killed["tasks"] and killed["done_before"] < 12  # tasks were in flight on that worker
        assert run.computed == 12 and not run.failed_samples
        assert _rows(tmp_path) == serial
        assert set(client.run(os.getpid).values()) != set(pids.values())  # the nanny restarted the worker
    finally:
        client.close()
        cluster.close()


def test_command_on_an_existing_scheduler_then_resume(tmp_path, capsys):
    space = tmp_path / "s.toml"
    space.write_text('[[parameters]]\npath = "ligaments.pAC.reference_strain"\noffset = [-0.02, 0.02]\n\n'
                     '[[parameters]]\npath = "contact.*.youngs_modulus"\ntie = true\nrelative = [0.5, 2.0]\n')
    out = tmp_path / "study"
    args = ["sensitivity", "--space", str(space), "--method", "morris", "--angles", "45", "--samples", "2",
            "--outputs", "lig_pAC_N@45,torque_Nm", "--out", str(out)]
    cluster = local_cluster(2)
    try:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        assert main(args + ["--scheduler", address]) == 0
    finally:
        cluster.close()
    text = capsys.readouterr().out
    assert f"6 samples x 1 angles on the dask scheduler at {address}" in text and "solved 6 sample(s)" in text
    rows = list(csv.DictReader((out / "indices.csv").open()))
    assert [(r["output"], r["parameter"]) for r in rows] == [
        ("lig_pAC_N@45", "ligaments.pAC.reference_strain"), ("lig_pAC_N@45", "contact.*.youngs_modulus"),
        ("torque_Nm@45", "ligaments.pAC.reference_strain"), ("torque_Nm@45", "contact.*.youngs_modulus")]
    assert float(rows[0]["mu"]) > 0 and float(rows[0]["mu_star"]) > 0  # more reference strain, more ACL force
    assert (out / "morris.png").stat().st_size > 10_000
    assert len(list(csv.DictReader((out / "outputs.csv").open()))) == 6
    assert main(args) == 0  # the same study again, serially: everything is reused
    text = capsys.readouterr().out
    assert "resumed: 6 of 6 samples" in text and "solved 0 sample(s)" in text
    assert main(args[:-4] + ["--samples", "3", "--out", str(out)]) == 1
    assert "holds a different study" in capsys.readouterr().err
