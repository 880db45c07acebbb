import argparse
import csv
import io
import re
import sys
from pathlib import Path

import numpy as np
import pytest

import knee3d
from knee3d.cli import build_parser, main, parse_angles
from knee3d.cli_common import (ANGLE_STEP_DEG, ANGLES_HELP, COMPILING, Reporter, attach_negative_values,
                               describe_angles, kernels_cached)
from knee3d.errors import Knee3dError
from knee3d.parameters import LIGAMENT_NAMES, base_parameter_path


def test_parse_angles():
    np.testing.assert_allclose(parse_angles("0:90:15"), [0, 15, 30, 45, 60, 75, 90])
    np.testing.assert_allclose(parse_angles("0,30,60"), [0, 30, 60])
    np.testing.assert_allclose(parse_angles(" 30 "), [30])
    for bad in ("0:90:0", "a:b", "90:0:5", "0:90:5:1", "", "nan", "0:inf", "30,,x"):
        with pytest.raises(Knee3dError):
            parse_angles(bad)


def test_a_range_states_its_default_step_and_always_includes_its_stop():
    a = parse_angles("0:90")  # the default step, 5 deg
    assert ANGLE_STEP_DEG == 5.0 and len(a) == 19 and a[-1] == 90.0
    np.testing.assert_allclose(np.diff(a), 5.0)
    a = parse_angles("0:90:7")  # 7 does not divide 90: the last step is shorter, 90 is kept
    np.testing.assert_allclose(a, [0, 7, 14, 21, 28, 35, 42, 49, 56, 63, 70, 77, 84, 90])
    assert parse_angles("0:0.3:0.1")[-1] == 0.3 and len(parse_angles("0:0.3:0.1")) == 4  # no rounding twin
    np.testing.assert_allclose(parse_angles("-10:30:10"), [-10, 0, 10, 20, 30])
    np.testing.assert_allclose(parse_angles("30:30"), [30])
    # the parsed result says it too: the phase lines and the help
    assert describe_angles(parse_angles("0:90")) == "0-90 deg, step 5 (19 angles)"
    assert describe_angles(parse_angles("0:90:7")) == "0-90 deg, step 7, last step 6 (14 angles)"
    assert describe_angles([30]) == "30 deg" and describe_angles([0, 30, 45]) == "0, 30, 45 deg"
    assert "step default 5 deg; stop always included" in ANGLES_HELP
    help_text = build_parser()._subparsers._group_actions[0].choices["passive"].format_help()
    assert "step default 5 deg; stop always included" in " ".join(help_text.split())


def test_a_negative_angle_is_a_value_not_an_option():
    assert attach_negative_values(["sweep", "--flexion", "-10:30:10", "--out", "x"]) == \
        ["sweep", "--flexion=-10:30:10", "--out", "x"]
    assert attach_negative_values(["--load", "-.5", "--flexion=-5", "-q"]) == ["--load=-.5", "--flexion=-5", "-q"]
    args = build_parser().parse_args(attach_negative_values(["passive", "--flexion", "-10:30:10", "--out", "x"]))
    assert args.flexion == "-10:30:10"


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"knee3d {knee3d.__version__}\n"


def _actions(parser, where="knee3d"):
    """(where, action) of every action of ``parser`` and of its sub-commands' parsers."""
    for action in parser._actions:
        yield where, action
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _actions(sub, f"{where} {name}")


def test_every_command_and_option_has_help_with_its_default():
    parser = build_parser()
    commands = parser._subparsers._group_actions[0]
    assert {a.dest for a in commands._choices_actions} == set(commands.choices)
    assert all(a.help for a in commands._choices_actions)  # the command list
    hidden = []
    for where, action in _actions(parser):
        if action.help == argparse.SUPPRESS:
            hidden.append((where.split()[-1], action.option_strings[0]))
            continue
        assert action.help and action.help.strip(), f"{where} {action.option_strings}: no help"
        if action.option_strings and not action.required and action.default not in (None, False, argparse.SUPPRESS):
            assert "%(default)s" in action.help or str(action.default) in action.help, \
                f"{where} {action.option_strings}: help does not state the default {action.default!r}"
        parser.format_help()  # every %(...)s of the help expands
    # the hidden actions are the old spellings of --flexion, and nothing else
    assert {o for _, o in hidden} == {"--angles", "--sweep"}
    with_flexion = {w.split()[-1] for w, a in _actions(parser) if "--flexion" in a.option_strings}
    assert with_flexion == {"passive", "laxity", "sweep", "reproduce", "calibrate-muscles", "view", "sensitivity"}
    assert {c for c, o in hidden if o == "--angles"} == with_flexion and {c for c, o in hidden if o == "--sweep"} == {
        "view"}
    flexion_help = {w.split()[-1]: a.help for w, a in _actions(parser) if "--flexion" in a.option_strings}
    assert "within 0-120" in flexion_help["passive"] and "within 0-120" in flexion_help["laxity"]
    assert all("within 0-100" in flexion_help[c] for c in with_flexion - {"passive", "laxity"})
    for name, sub in commands.choices.items():  # --quiet everywhere
        assert "--quiet" in sub.format_help(), name
        sub.format_help()


def test_the_old_angle_spellings_still_work_with_a_note(capsys):
    parser = build_parser()
    args = parser.parse_args(["sweep", "--task", "extension", "--angles", "30", "--out", "x"])
    assert (args.flexion, args.flexion_option) == ("30", "--angles")
    assert capsys.readouterr().err == ("knee3d: note: --angles is deprecated and will be removed in the next "
                                       "release; use --flexion (same meaning)\n")
    args = parser.parse_args(["view", "--task", "extension", "--sweep", "0:90:30"])
    assert (args.flexion, args.flexion_option) == ("0:90:30", "--sweep")
    assert "--sweep is deprecated" in capsys.readouterr().err
    args = parser.parse_args(["passive", "--out", "x"])
    assert (args.flexion, args.flexion_option) == ("0:120:5", None) and capsys.readouterr().err == ""


def test_off_a_terminal_each_phase_is_a_line_and_quiet_is_silent():
    stream = io.StringIO()  # not a terminal
    rep = Reporter("reproduce", stream=stream)
    with rep.phase("extension sweep 0-90 deg, step 5 (19 angles)", 19) as cb:
        cb(1)
        cb(1)
    with rep.phase("calibrating") as cb:  # open-ended: one tick per call
        cb(3)
        cb(7)
    lines = stream.getvalue().splitlines()
    assert lines[0] == "reproduce: extension sweep 0-90 deg, step 5 (19 angles) ..."
    assert re.fullmatch(r"reproduce: extension sweep 0-90 deg, step 5 \(19 angles\) done in \d+\.\d s", lines[1])
    assert lines[2] == "reproduce: calibrating ..."
    assert re.fullmatch(r"reproduce: calibrating done in \d+\.\d s, 2 evaluations", lines[3])
    assert len(lines) == 4
    quiet = Reporter("reproduce", quiet=True, stream=io.StringIO())
    with quiet.phase("extension sweep", 19) as cb:
        assert cb is None
    quiet.note("x")
    quiet.kernels()
    assert quiet.stream.getvalue() == ""


def test_the_compile_note_follows_numba_cache(tmp_path, monkeypatch):
    from numba.core.caching import _CacheLocator

    import knee3d.cli_common as cc
    package = Path(cc.__file__).parent
    cache = tmp_path / "numba-cache"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(cache))
    # the folder we look in is the one numba uses for the package's modules
    sub = cache / _CacheLocator.get_suitable_cache_subpath(str(package / "elements.py"))
    assert cc._numba_cache_dirs(package) == [sub]
    rep = Reporter("sweep", stream=io.StringIO())
    rep.kernels(("elements", "hill"))  # cold: said once
    rep.kernels(("elements", "hill"))
    assert rep.stream.getvalue() == f"sweep: {COMPILING}\n"
    assert COMPILING == "compiling numerical kernels (first run only, 1-3 min)"
    sub.mkdir(parents=True)
    tag = f"py{sys.version_info.major}{sys.version_info.minor}"
    (sub / f"elements._kernel-31.{tag}.nbi").write_bytes(b"")
    assert kernels_cached(["elements"]) and not kernels_cached(["elements", "hill"])
    (sub / "hill.active_force-12.py30.nbi").write_bytes(b"")  # another Python's cache does not count
    assert not kernels_cached(["elements", "hill"])
    (sub / f"hill.active_force-12.{tag}.nbi").write_bytes(b"")
    warm = Reporter("sweep", stream=io.StringIO())
    warm.kernels(("elements", "hill"))
    assert warm.stream.getvalue() == ""
    # without NUMBA_CACHE_DIR: the package's __pycache__ (or the user-wide cache) is where numba writes
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    assert cc._numba_cache_dirs(package)[0] == package / "__pycache__"


def test_laxity_command_writes_table_and_plot(tmp_path, capsys):
    code = main(["laxity", "--test", "anterior", "--load", "100", "--flexion", "0:90:45", "--out", str(tmp_path)])
    assert code == 0
    rows = list(csv.DictReader((tmp_path / "laxity-anterior.csv").open()))
    assert len(rows) == 3
    need = ["flexion_deg", "load", "displacement", "converged", "residual_norm", "tf_medial_N", "tf_lateral_N"]
    need += [f"lig_{n}_N" for n in LIGAMENT_NAMES] + [f"lig_{n}_strain" for n in LIGAMENT_NAMES]
    for k in need:
        assert k in rows[0], k
    assert all(r["converged"] == "true" for r in rows)
    assert all(0.5 < float(r["displacement"]) < 15 for r in rows)
    assert (tmp_path / "laxity-anterior.png").stat().st_size > 10_000
    assert "3 of 3 angles converged" in capsys.readouterr().out


def test_passive_command(tmp_path):
    assert main(["passive", "--flexion", "0:60:30", "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader((tmp_path / "passive.csv").open()))
    assert [float(r["flexion_deg"]) for r in rows] == [0, 30, 60]
    for k in ("converged", "residual_norm", "tibia_ap_mm", "tibia_pd_mm", "tibia_ml_mm", "tibia_adduction_deg",
              "tibia_internal_rotation_deg", "tf_medial_point_x_mm", "lig_aAC_N"):
        assert k in rows[0]
    assert (tmp_path / "passive.png").exists()


def test_bad_parameter_file_gets_a_clear_error(tmp_path, capsys):
    text = base_parameter_path().read_text()
    bad = tmp_path / "bad.toml"
    start = text.index("[ligaments.LCL]")
    lcl = re.sub(r"^stiffness = [0-9.e+-]+", "stiffness = -2400.0", text[start:], count=1, flags=re.M)
    bad.write_text(text[:start] + lcl)
    code = main(["passive", "--flexion", "0:30:30", "--out", str(tmp_path / "o"), "--params", str(bad)])
    assert code == 1
    err = capsys.readouterr().err
    assert "ligaments.LCL.stiffness" in err and str(bad) in err and "positive" in err
    assert not (tmp_path / "o" / "passive.csv").exists()  # failed before any work


def test_angle_out_of_range(tmp_path, capsys):
    assert main(["passive", "--flexion", "0:150:50", "--out", str(tmp_path)]) == 1
    assert "outside the model's range" in capsys.readouterr().err


def test_quiet_prints_the_summary_line_only_and_force_overwrites(tmp_path, capsys):
    assert main(["passive", "--flexion", "30", "--out", str(tmp_path)]) == 0
    cap = capsys.readouterr()  # captured: not a terminal, so one line per phase
    assert f"wrote {tmp_path / 'passive.csv'}" in cap.out and cap.out.endswith("1 of 1 angles converged\n")
    assert "passive: passive path 30 deg ...\n" in cap.err and "passive: passive path 30 deg done in" in cap.err
    before = (tmp_path / "passive.csv").stat().st_mtime_ns
    assert main(["passive", "--flexion", "30", "--out", str(tmp_path), "--quiet"]) == 1  # exists: refused
    assert "already there; pass --force" in capsys.readouterr().err
    assert main(["passive", "--flexion", "30", "--out", str(tmp_path), "--quiet", "--force"]) == 0
    cap = capsys.readouterr()
    assert cap.out == "1 of 1 angles converged\n" and cap.err == ""
    assert (tmp_path / "passive.csv").stat().st_mtime_ns > before


def test_view_of_several_angles_prints_one_table(tmp_path, capsys):
    out = tmp_path / "s.html"
    assert main(["view", "--task", "extension", "--flexion", "30,45", "--html", str(out), "--no-browser"]) == 0
    text = capsys.readouterr().out.splitlines()
    assert text[0] == "extension: 2 solved states"
    assert text[1].split()[:7] == ["flexion", "torque", "pad", "TF", "med", "TF", "lat"]
    rows = [line.split() for line in text[3:5]]
    assert [r[0] for r in rows] == ["30", "45"] and all(float(r[1]) > 0 for r in rows)
    assert text[5] == f"wrote {out}" and len(text) == 6  # no block per angle


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_on_a_terminal_a_phase_is_a_progress_bar():
    stream = _Terminal()
    rep = Reporter("sweep", stream=stream)
    assert rep.terminal
    with rep.phase("extension sweep 30-40 deg", 2) as cb:
        cb(1)
        cb(1)
    with rep.phase("a phase with a bar of its own", 3, bar=False) as cb:
        assert cb is None
    text = stream.getvalue()
    assert "extension sweep 30-40 deg:" in text and "0/2" in text  # tqdm redraws at most every 0.1 s
    assert "done in" not in text and "a phase with a bar of its own" not in text


def test_ctrl_c_is_one_line_and_exit_130(tmp_path, capsys, monkeypatch):
    import knee3d.experiments.passive as exp_passive

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(exp_passive, "passive_path", interrupted)
    assert main(["passive", "--flexion", "30", "--out", str(tmp_path), "--quiet"]) == 130
    assert capsys.readouterr().err.strip() == "knee3d: interrupted"
