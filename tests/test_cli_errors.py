"""Every user error of the command line: one line on stderr naming the option or file, no traceback,
a nonzero exit status (2: the command line does not parse; 1: it parses but is refused), and no work
done (no solve started, no output written)."""

import json
import subprocess
import sys

import pytest

import knee3d.experiments.calibration as exp_calibration
import knee3d.experiments.isometric as exp_isometric
import knee3d.experiments.lumping as exp_lumping
import knee3d.experiments.muscle_calibration as exp_muscles
import knee3d.experiments.passive as exp_passive
import knee3d.experiments.sensitivity.solve as exp_solve
from knee3d.cli import main

# (module, name) of every function that starts solving: a refused command never reaches one
SOLVES = [(exp_passive, "passive_path"), (exp_passive, "laxity"), (exp_isometric, "isometric_sweep"),
          (exp_calibration, "calibrate_ligaments"), (exp_muscles, "calibrate_muscles"),
          (exp_lumping, "lump_ligaments"), (exp_solve, "nominal_solution")]


@pytest.fixture
def no_solves(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a solve started before the input was checked")
    for module, name in SOLVES:
        monkeypatch.setattr(module, name, refuse)


@pytest.fixture
def files(tmp_path):
    """Paths the error cases name: a plain file, a folder, a broken TOML and CSV, a missing file."""
    f = {"file": tmp_path / "a-file.txt", "folder": tmp_path / "a-folder", "bad_toml": tmp_path / "bad.toml",
         "bad_csv": tmp_path / "bad.csv", "missing": tmp_path / "missing.toml", "out": tmp_path / "out"}
    f["file"].write_text("not a folder\n")
    f["folder"].mkdir()
    f["bad_toml"].write_text("garbage = [\n")
    f["bad_csv"].write_text("a,b\n1,2\n")
    return {k: str(v) for k, v in f.items()}


# a valid space, so that the sensitivity cases fail at the option they are about
SPACE = '[[parameters]]\npath = "ligaments.pAC.stiffness"\nrelative = [0.7, 1.3]\n'

USAGE = [  # argparse: exit status 2
    (["passive"], "--out"),
    (["laxity", "--test", "drawer", "--load", "1", "--out", "{out}"], "--test"),
    (["laxity", "--test", "anterior", "--load", "abc", "--out", "{out}"], "--load"),
    (["sweep", "--task", "extension", "--out", "{out}", "--bogus"], "--bogus"),
    (["sweep", "--task", "sideways", "--out", "{out}"], "--task"),
    (["reproduce", "--out", "{out}", "--flexion"], "--flexion"),
    (["view", "--task", "extension", "--flexion", "30", "--sweep", "0:30"], "--sweep"),
    (["view", "--task", "extension", "--camera", "top"], "--camera"),
    (["sensitivity", "--space", "muscles", "--method", "morris", "--workers", "2", "--scheduler", "tcp://h:1",
      "--out", "{out}"], "--scheduler"),
    (["sensitivity", "--space", "muscles", "--method", "fast", "--out", "{out}"], "--method"),
    (["calibrate-muscles", "--out", "{out}", "--max-evaluations", "1.5"], "--max-evaluations"),
    (["calibrate-muscles", "--out", "{out}", "--pad-distance", "0.3"], "--pad-distance"),  # the fit's pad is fixed
    (["bogus-command"], "bogus-command"),
]

REFUSED = [  # knee3d's own checks: exit status 1
    # angles
    (["passive", "--flexion", "a:b", "--out", "{out}"], "cannot read angles 'a:b' of --flexion"),
    (["passive", "--flexion", "90:0", "--out", "{out}"], "--flexion 90:0: a range start:stop:step needs start <= stop"),
    (["passive", "--flexion", "0:90:0", "--out", "{out}"], "a step > 0"),
    (["passive", "--flexion", "0:90:5:1", "--out", "{out}"], "cannot read angles"),
    (["passive", "--flexion", "nan", "--out", "{out}"], "cannot read angles"),
    (["passive", "--flexion", "-10:30:10", "--out", "{out}"],
     "--flexion -10:30:10: -10 deg is outside the model's range: passive and laxity solves cover 0-120 deg"),
    (["laxity", "--test", "anterior", "--load", "100", "--flexion", "0:130:10", "--out", "{out}"],
     "130 deg is outside the model's range: passive and laxity solves cover 0-120 deg"),
    (["sweep", "--task", "extension", "--flexion", "0:200:5", "--out", "{out}"],
     "--flexion 0:200:5: 200 deg is outside the model's range: isometric sweeps cover 0-100 deg"),
    (["reproduce", "--flexion", "101", "--out", "{out}"], "isometric sweeps cover 0-100 deg"),
    (["calibrate-muscles", "--flexion", "0:150:50", "--out", "{out}/m.toml"], "isometric sweeps cover 0-100 deg"),
    (["view", "--task", "extension", "--flexion", "120", "--no-browser"], "isometric sweeps cover 0-100 deg"),
    (["sensitivity", "--space", "muscles", "--method", "local", "--flexion", "0:110:10", "--out", "{out}"],
     "isometric sweeps cover 0-100 deg"),
    # numbers
    (["laxity", "--test", "anterior", "--load", "-1", "--flexion", "30", "--out", "{out}"], "--load must be >= 0"),
    (["laxity", "--test", "anterior", "--load", "nan", "--flexion", "30", "--out", "{out}"], "--load must be >= 0"),
    (["passive", "--preload", "-5", "--flexion", "30", "--out", "{out}"], "--preload must be >= 0, got -5"),
    (["sweep", "--task", "flexion", "--flexion", "30", "--cocontraction", "2", "--out", "{out}"],
     "--cocontraction must be >= 0 and <= 1, got 2"),
    (["sweep", "--task", "flexion", "--flexion", "30", "--pad-distance", "0", "--out", "{out}"],
     "--pad-distance must be > 0"),
    (["view", "--task", "flexion", "--flexion", "30", "--cocontraction", "-0.5", "--no-browser"], "--cocontraction"),
    (["calibrate-ligaments", "--out", "{out}/fit.toml", "--prior-sigma", "0"], "--prior-sigma must be > 0"),
    (["calibrate-ligaments", "--out", "{out}/fit.toml", "--prior-weight", "-1"], "--prior-weight must be >= 0"),
    (["calibrate-ligaments", "--out", "{out}/fit.toml", "--max-evaluations", "0"],
     "--max-evaluations must be an integer >= 1"),
    (["calibrate-ligaments", "--out", "{out}/fit.toml", "--tests", ","], "--tests is empty"),
    (["calibrate-ligaments", "--out", "{out}/fit.toml", "--tests", "drawer"], "unknown laxity test 'drawer'"),
    (["calibrate-muscles", "--out", "{out}/m.toml", "--flexion", "30", "--max-evaluations", "0"],
     "--max-evaluations must be an integer >= 1"),
    (["lump-ligaments", "--out", "{out}/l.toml", "--preload", "-1"], "--preload must be >= 0"),
    (["sensitivity", "--space", "{space}", "--method", "morris", "--flexion", "30", "--samples", "1",
      "--out", "{out}"], "--samples must be >= 2"),
    (["sensitivity", "--space", "{space}", "--method", "sobol", "--flexion", "30", "--samples", "3",
      "--out", "{out}"], "--samples is the base sample N and must be a power of 2"),
    (["sensitivity", "--space", "{space}", "--method", "morris", "--flexion", "30", "--levels", "3",
      "--out", "{out}"], "--levels must be an even number"),
    (["sensitivity", "--space", "{space}", "--method", "morris", "--flexion", "30", "--workers", "0",
      "--out", "{out}"], "--workers must be an integer >= 1"),
    (["sensitivity", "--space", "{space}", "--method", "morris", "--flexion", "30", "--batch-size", "0",
      "--out", "{out}"], "--batch-size must be an integer >= 1"),
    (["sensitivity", "--space", "{space}", "--method", "morris", "--flexion", "30", "--seed", "-1",
      "--out", "{out}"], "--seed must be an integer >= 0"),
    (["sensitivity", "--space", "{space}", "--method", "morris", "--flexion", "30", "--scheduler", "nonsense",
      "--out", "{out}"], "--scheduler nonsense: missing port number"),
    (["sensitivity", "--space", "{space}", "--method", "morris", "--flexion", "30", "--scheduler",
      "tcp://127.0.0.1:1", "--out", "{out}"], "--scheduler tcp://127.0.0.1:1: no scheduler answers there"),
    (["sensitivity", "--space", "{space}", "--method", "local", "--flexion", "30", "--samples", "4",
      "--out", "{out}"], "--samples, --workers and --scheduler belong to morris and sobol"),
    # input files
    (["passive", "--flexion", "30", "--params", "{missing}", "--out", "{out}"],
     "--params: {missing}: cannot read parameter file"),
    (["passive", "--flexion", "30", "--params", "{bad_toml}", "--out", "{out}"],
     "--params: {bad_toml}: not valid TOML"),
    (["passive", "--flexion", "30", "--params", "{folder}", "--out", "{out}"], "--params: {folder}: cannot read"),
    (["laxity", "--test", "anterior", "--load", "100", "--flexion", "30", "--data", "{bad_csv}", "--out", "{out}"],
     "--data: {bad_csv}: a laxity CSV needs the columns"),
    (["sweep", "--task", "extension", "--flexion", "30", "--muscles", "{missing}", "--out", "{out}"],
     "--muscles: {missing}: cannot read muscle file"),
    (["sweep", "--task", "extension", "--flexion", "30", "--patellofemoral", "{bad_toml}", "--out", "{out}"],
     "--patellofemoral: {bad_toml}: not valid TOML"),
    (["reproduce", "--flexion", "30", "--targets", "{missing}", "--out", "{out}"],
     "--targets: {missing}: cannot read torque targets"),
    (["calibrate-muscles", "--flexion", "30", "--targets", "{bad_csv}", "--out", "{out}/m.toml"],
     "--targets: {bad_csv}: torque targets need the columns"),
    (["calibrate-ligaments", "--data", "{missing}", "--out", "{out}/fit.toml"], "--data: {missing}: cannot read"),
    (["lump-ligaments", "--strands", "{bad_toml}", "--out", "{out}/l.toml"], "--strands: {bad_toml}: not valid TOML"),
    (["lump-ligaments", "--params", "{missing}", "--out", "{out}/l.toml"], "--params: {missing}: cannot read"),
    (["view", "--task", "extension", "--flexion", "30", "--params", "{bad_toml}", "--no-browser"], "--params:"),
    (["sensitivity", "--space", "{missing}", "--method", "local", "--flexion", "30", "--out", "{out}"],
     "--space: {missing}: no such space file"),
    (["sensitivity", "--space", "{bad_toml}", "--method", "local", "--flexion", "30", "--out", "{out}"],
     "--space: {bad_toml}: not valid TOML"),
    (["sensitivity", "--space", "{space}", "--method", "local", "--flexion", "30", "--muscles", "{missing}",
      "--out", "{out}"], "--muscles: {missing}"),
    # outputs
    (["passive", "--flexion", "30", "--out", "{file}"], "--out {file}: is a file; name a folder"),
    (["passive", "--flexion", "30", "--out", "{file}/sub"], "--out {file}/sub: {file} is a file, not a folder"),
    (["sweep", "--task", "extension", "--flexion", "30", "--out", "{file}"], "--out {file}: is a file"),
    (["reproduce", "--flexion", "30", "--out", "{file}"], "--out {file}: is a file"),
    (["laxity", "--test", "anterior", "--load", "1", "--flexion", "30", "--out", "{file}"], "--out {file}: is a file"),
    (["calibrate-ligaments", "--out", "{folder}"], "--out {folder}: is a folder; name the file to write"),
    (["calibrate-muscles", "--flexion", "30", "--out", "{folder}"], "--out {folder}: is a folder"),
    (["calibrate-muscles", "--flexion", "30", "--out", "{out}/"], "is a folder; name the file to write"),
    (["lump-ligaments", "--out", "{folder}"], "--out {folder}: is a folder"),
    (["lump-ligaments", "--out", "{file}/l.toml"], "{file} is a file, not a folder"),
    (["view", "--task", "extension", "--flexion", "30", "--html", "{folder}", "--no-browser"],
     "--html {folder}: is a folder; name the file to write"),
    (["view", "--task", "extension", "--flexion", "30", "--html", "{file}", "--no-browser"],
     "--html {file}: {file} already there; pass --force to overwrite"),
    (["sensitivity", "--space", "{space}", "--method", "morris", "--flexion", "30", "--out", "{file}"],
     "--out {file}: is a file"),
    (["sensitivity", "--space", "{space}", "--method", "local", "--flexion", "30", "--out", "{file}"],
     "--out {file}: is a file"),
]


def _run(argv, files, tmp_path, capsys):
    space = tmp_path / "space.toml"
    space.write_text(SPACE)
    argv = [a.format(space=space, **files) for a in argv]
    code = main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _one_line(err):
    assert "Traceback" not in err
    assert err.endswith("\n") and err.count("\n") == 1, f"not one line: {err!r}"


@pytest.mark.parametrize("argv, fragment", USAGE, ids=[" ".join(a[:3]) for a, _ in USAGE])
def test_usage_errors_are_one_line_exit_2(argv, fragment, files, tmp_path, capsys, no_solves):
    code, out, err = _run(argv, files, tmp_path, capsys)
    assert code == 2
    _one_line(err)
    assert fragment in err and "error:" in err and "--help" in err
    assert out == ""


@pytest.mark.parametrize("argv, fragment", REFUSED, ids=[" ".join(a[:5]) for a, _ in REFUSED])
def test_refused_input_is_one_line_exit_1_before_any_work(argv, fragment, files, tmp_path, capsys, no_solves):
    code, out, err = _run(argv, files, tmp_path, capsys)
    assert code == 1
    _one_line(err)
    assert err.startswith("knee3d: error: ")
    assert fragment.format(**files) in err
    assert out == ""
    assert not (tmp_path / "out").exists()  # nothing written, not even the folder


EXISTING = [  # an output that exists: refused, naming it, unless --force
    (["passive", "--flexion", "30"], "passive.png"),
    (["laxity", "--test", "anterior", "--load", "100", "--flexion", "30"], "laxity-anterior.csv"),
    (["sweep", "--task", "flexion", "--flexion", "30"], "flexion.csv"),
    (["reproduce", "--flexion", "30"], "forces.png"),
]


@pytest.mark.parametrize("argv, name", EXISTING, ids=[a[0] for a, _ in EXISTING])
def test_an_existing_output_file_is_refused(argv, name, tmp_path, capsys, no_solves):
    (tmp_path / name).write_text("earlier results\n")
    assert main(argv + ["--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    _one_line(err)
    assert f"--out {tmp_path}: {name} already there; pass --force to overwrite" in err
    assert (tmp_path / name).read_text() == "earlier results\n"


def test_a_folder_where_an_output_file_goes_is_refused_even_with_force(tmp_path, capsys, no_solves):
    (tmp_path / "extension.csv").mkdir()
    assert main(["sweep", "--task", "extension", "--flexion", "30", "--out", str(tmp_path), "--force"]) == 1
    err = capsys.readouterr().err
    _one_line(err)
    assert f"{tmp_path / 'extension.csv'} is a folder where a file will be written" in err


@pytest.mark.parametrize("command, companion", [
    (["calibrate-ligaments"], ".report.md"), (["calibrate-muscles", "--flexion", "30"], ".report.png"),
    (["lump-ligaments"], ".report.md")])
def test_an_existing_output_file_or_its_report_is_refused(command, companion, tmp_path, capsys, no_solves):
    out = tmp_path / "fit.toml"
    out.with_suffix(companion).write_text("an earlier report\n")
    assert main(command + ["--out", str(out)]) == 1
    err = capsys.readouterr().err
    _one_line(err)
    assert f"{out.with_suffix(companion)} already there; pass --force" in err


def test_local_sensitivity_refuses_earlier_results(tmp_path, capsys, no_solves):
    space = tmp_path / "s.toml"
    space.write_text(SPACE)
    (tmp_path / "study").mkdir()
    (tmp_path / "study" / "local.csv").write_text("earlier\n")
    assert main(["sensitivity", "--space", str(space), "--method", "local", "--flexion", "30",
                 "--out", str(tmp_path / "study")]) == 1
    err = capsys.readouterr().err
    _one_line(err)
    assert "local.csv already there; pass --force" in err


def test_a_folder_of_another_study_is_refused_before_the_nominal_sweep(tmp_path, capsys, no_solves):
    space = tmp_path / "s.toml"
    space.write_text(SPACE)
    study = tmp_path / "study"
    study.mkdir()
    (study / "study.json").write_text(json.dumps({"key": "another", "description": {"samples": 3}}))
    argv = ["sensitivity", "--space", str(space), "--method", "morris", "--flexion", "30", "--samples", "2",
            "--out", str(study)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    _one_line(err)
    assert f"--out {study}: holds a different study (differs in:" in err and "samples" in err and "--force" in err
    assert (study / "study.json").exists()  # untouched
    # --force discards it: the command goes on to the nominal sweep (refused here by the fixture)
    with pytest.raises(AssertionError, match="a solve started"):
        main(argv + ["--force"])
    assert not (study / "study.json").exists()


def test_sensitivity_outputs_are_checked_before_any_solve(tmp_path, capsys, no_solves):
    """The output columns are those of a sweep row, named by one evaluation at a seated start: a wrong
    --outputs is refused before the nominal sweep (the fixture refuses every solve) and the study."""
    space = tmp_path / "s.toml"
    space.write_text(SPACE)
    assert main(["sensitivity", "--space", str(space), "--method", "morris", "--flexion", "45", "--samples", "2",
                 "--outputs", "max(nonsense)", "--out", str(tmp_path / "study"), "--quiet"]) == 1
    err = capsys.readouterr().err
    _one_line(err)
    assert "knee3d: error: --outputs: output 'max(nonsense)': no sweep column 'nonsense'" in err
    assert not (tmp_path / "study").exists()


def test_the_installed_command_prints_one_line_and_no_traceback(tmp_path):
    """The real entry point (``python -m knee3d``), not only ``main``: a user error is one line."""
    f = tmp_path / "results"
    f.write_text("a file\n")
    run = subprocess.run([sys.executable, "-m", "knee3d", "reproduce", "--flexion", "30", "--out", str(f)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 1
    assert run.stderr == f"knee3d: error: --out {f}: is a file; name a folder (it receives extension.csv, " \
                         "flexion.csv, torque-angle.png, forces.png)\n"
    run = subprocess.run([sys.executable, "-m", "knee3d", "sweep", "--task", "extension", "--flexion", "-10:30:10",
                          "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert run.returncode == 1 and run.stderr.count("\n") == 1 and "outside the model's range" in run.stderr
