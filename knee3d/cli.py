"""Command line: ``knee3d passive | laxity | sweep | reproduce | calibrate-muscles |
calibrate-ligaments | lump-ligaments`` here, ``view`` (``cli_view``) and ``sensitivity``
(``cli_sensitivity``) in modules of their own; :func:`build_parser` assembles them, :func:`main` runs one.

Exit status (``cli_common``): 0 success; 1 a knee3d error (bad parameter file, angle out of range, ...),
with the message on stderr; 3 the command finished but some angle did not converge (those rows say
``converged=false`` with their diagnostics).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from . import cli_sensitivity, cli_view
from .cli_common import (COCONTRACTION, EXIT_ERROR, EXIT_NOT_CONVERGED, EXIT_OK, GRAVITY, PARAMS, PRELOAD,
                         TORQUE_TARGETS, add_angles, add_isometric_options, add_out, add_passive_options, add_task,
                         counter, isometric_knee, parse_angles, passive_conditions, passive_knee, progress)
from .errors import Knee3dError

# parse_angles and the exit codes are re-exported: ``from knee3d.cli import main, parse_angles``
__all__ = ["EXIT_ERROR", "EXIT_NOT_CONVERGED", "EXIT_OK", "build_parser", "main", "parse_angles"]


def cmd_passive(args) -> int:
    from .experiments.passive import check_flexion_angles, passive_path
    from .outputs.plots import plot_passive
    from .outputs.tables import state_columns, write_csv
    angles = check_flexion_angles(parse_angles(args.flexion))
    conditions = passive_conditions(args)
    knee = passive_knee(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with progress(len(angles), "passive path") as cb:
        sweep = passive_path(knee, angles, conditions, progress=cb)
    rows = [state_columns(knee, r) for r in sweep.results]
    csv_path = write_csv(rows, out / "passive.csv")
    png = plot_passive(rows, out / "passive.png")
    return _summary([r.converged for r in sweep.results], angles, [csv_path, png], {"passive": rows})


def cmd_laxity(args) -> int:
    from .experiments.calibration import load_laxity_targets
    from .experiments.passive import check_flexion_angles, check_laxity_load, laxity
    from .outputs.plots import plot_laxity
    from .outputs.tables import state_columns, write_csv
    angles = check_flexion_angles(parse_angles(args.flexion))
    check_laxity_load(args.test, args.load)  # before the unloaded path's solves
    conditions = passive_conditions(args)
    knee = passive_knee(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from .experiments.passive import passive_path
    with progress(2 * len(angles), f"{args.test} laxity") as cb:
        unloaded = passive_path(knee, angles, conditions, progress=cb)
        res = laxity(knee, args.test, args.load, angles, conditions, progress=cb, unloaded=unloaded)
    rows = []
    for a, d, r, u in zip(angles, res.displacement, res.loaded, res.unloaded):
        row = {"flexion_deg": a, "load": res.load, "displacement": d}
        cols = state_columns(knee, r)
        row["converged"] = bool(r.converged and u.converged)
        for k, v in cols.items():
            if k not in ("flexion_deg", "converged"):
                row[k] = v
        row["unloaded_residual_norm"] = u.residual_norm
        rows.append(row)
    csv_path = write_csv(rows, out / f"laxity-{args.test}.csv")
    targets = load_laxity_targets(args.data)
    png = plot_laxity(res, out / f"laxity-{args.test}.png", targets, knee.ligaments.names)
    return _summary([r["converged"] for r in rows], angles, [csv_path, png], {f"{args.test} laxity": rows})


def cmd_calibrate(args) -> int:
    from .experiments.calibration import (calibrate_ligaments, calibrated_header, calibrated_sources,
                                          calibration_report, default_laxity_data_path,
                                          load_laxity_targets, model_laxities)
    from .outputs.plots import plot_calibration
    from .parameters import base_parameter_path, load_parameters, save_parameters
    params = load_parameters(args.params or base_parameter_path())
    data = args.data or default_laxity_data_path()
    from .experiments.calibration import default_fit_tests
    tests = default_fit_tests(params) if args.tests == "auto" else [t.strip() for t in args.tests.split(",") if t.strip()]
    targets = load_laxity_targets(data, tests=tests)
    everything = load_laxity_targets(data)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not (args.prior_sigma > 0 and args.prior_weight >= 0):
        raise Knee3dError("--prior-sigma must be > 0 and --prior-weight >= 0")
    with counter("calibrating (laxity-set evaluations)") as cb:
        res = calibrate_ligaments(params, targets, passive_conditions(args), fit_stiffness=args.fit_stiffness,
                                  prior_sigma=args.prior_sigma, prior_weight=args.prior_weight,
                                  max_evaluations=args.max_evaluations, progress=cb)
    save_parameters(res.params, out, calibrated_header(res, str(data)), calibrated_sources(res))
    report = out.with_suffix(".report.md")
    # predictions for every target in the file, fitted or not
    pred_before, _ = model_laxities(res.initial, everything, passive_conditions(args))
    pred_after, _ = model_laxities(res.params, everything, passive_conditions(args))
    from .equilibrium import PassiveKnee
    from .experiments.restraints import roles_report
    report.write_text(calibration_report(res, out.name, Path(data).name, everything, pred_before, pred_after)
                      + "\n## What each bundle does (the fitted knee)\n\n" + roles_report(PassiveKnee(res.params)))
    plot_calibration(res, out.with_suffix(".report.png"), everything, pred_before, pred_after)
    print(f"wrote {out}, {report} and {out.with_suffix('.report.png')}")
    print(f"normalized RMS laxity error: {res.rms_normalized(res.model_before):.3f} -> "
          f"{res.rms_normalized(res.model_after):.3f}; {res.message}")
    return EXIT_OK if res.success else EXIT_NOT_CONVERGED


def _run_sweep(knee, task_name, angles, cocontraction=0.0):
    from .experiments.isometric import isometric_sweep
    from .isometric import IsometricTask
    from .outputs.tables import isometric_columns
    task = IsometricTask(task_name, cocontraction)
    with progress(len(angles), f"{task_name} sweep") as cb:
        sweep = isometric_sweep(knee, task, angles, progress=cb)
    return [isometric_columns(knee, r) for r in sweep.results]


def cmd_sweep(args) -> int:
    from .experiments.passive import check_flexion_angles
    from .outputs.tables import write_csv
    angles = check_flexion_angles(parse_angles(args.angles))
    knee = isometric_knee(args)
    rows = _run_sweep(knee, args.task, angles, args.cocontraction)
    path = write_csv(rows, Path(args.out) / f"{args.task}.csv")
    return _summary([r["converged"] for r in rows], angles, [path], {args.task: rows})


def cmd_reproduce(args) -> int:
    from .experiments.isometric import load_torque_targets
    from .experiments.passive import check_flexion_angles
    from .outputs.plots import plot_sweep_forces, plot_torque
    from .outputs.tables import write_csv
    angles = check_flexion_angles(parse_angles(args.angles))
    targets = load_torque_targets(args.targets)
    knee = isometric_knee(args)
    out = Path(args.out)
    tables, paths, conv = {}, [], []
    for task in ("extension", "flexion"):
        rows = _run_sweep(knee, task, angles)
        tables[task] = rows
        paths.append(write_csv(rows, out / f"{task}.csv"))
        conv += [r["converged"] for r in rows]
    paths.append(plot_torque(tables, targets, out / "torque-angle.png"))
    paths.append(plot_sweep_forces(tables, out / "forces.png"))
    return _summary(conv, np.concatenate([angles, angles]), paths, tables)


def cmd_calibrate_muscles(args) -> int:
    from .experiments.isometric import default_torque_targets_path, load_torque_targets
    from .experiments.muscle_calibration import (calibrate_muscles, muscle_calibration_report,
                                                 write_calibrated_muscles)
    from .experiments.passive import check_flexion_angles
    from .muscle_parameters import base_muscle_file, load_muscle_set
    from .outputs.plots import plot_muscle_calibration
    from .parameters import load_parameters
    from .patellofemoral import load_patellofemoral
    angles = check_flexion_angles(parse_angles(args.angles))
    data = args.targets or default_torque_targets_path()
    targets = load_torque_targets(data)
    start = args.muscles or base_muscle_file()
    params, muscles, pf = load_parameters(args.params), load_muscle_set(start), load_patellofemoral(args.patellofemoral)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with counter("calibrating muscles (sweep pairs)") as cb:
        res = calibrate_muscles(params, muscles, pf, targets, angles, max_evaluations=args.max_evaluations,
                                progress=cb)
    write_calibrated_muscles(res, start, out, Path(data).name)
    from .experiments.isometric import isometric_sweep
    from .experiments.muscle_calibration import agonist_activity
    from .isometric import IsometricKnee, IsometricTask
    knee = IsometricKnee(params, res.muscle_set, pf)
    activity = agonist_activity(knee, {t: isometric_sweep(knee, IsometricTask(t), angles) for t in ("extension", "flexion")})
    report = out.with_suffix(".report.md")
    report.write_text(muscle_calibration_report(res, out.name, Path(data).name, activity))
    plot_muscle_calibration(res, out.with_suffix(".report.png"))
    print(f"wrote {out}, {report} and {out.with_suffix('.report.png')}")
    print(f"normalized RMS torque error: {res.rms_normalized(res.before):.3f} -> {res.rms_normalized(res.after):.3f}; "
          f"{res.message}")
    return EXIT_OK if res.success else EXIT_NOT_CONVERGED


def cmd_lump_ligaments(args) -> int:
    from .experiments.lumping import BUNDLE_SETS, lump_ligaments, lumped_header, lumped_sources, lumping_report
    from .parameters import base_parameter_path, load_parameters, save_parameters
    from .strand_parameters import default_strand_file, load_strands
    start = args.params or base_parameter_path()
    strand_file = args.strands or default_strand_file()
    base, strands = load_parameters(start), load_strands(strand_file)
    out = Path(args.out)
    if out.is_dir():
        raise Knee3dError(f"--out {out}: is a folder; name the parameter file to write")
    out.parent.mkdir(parents=True, exist_ok=True)
    with counter("strand knee poses") as cb:
        res = lump_ligaments(base, strands, BUNDLE_SETS[args.bundles], passive_conditions(args), progress=cb)
    save_parameters(res.params, out, lumped_header(res, str(start), str(strand_file)), lumped_sources(res))
    report = out.with_suffix(".report.md")
    report.write_text(lumping_report(res, out.name))
    print(f"wrote {out} and {report}")
    return EXIT_OK


def _summary(converged, angles, paths, tables=None) -> int:
    """Print what was written and how many angles converged; warn (stderr) about the rows of
    ``tables`` ({name: rows}) outside a law's validity range (their ``validity_reasons`` column)."""
    from .experiments.validity import validity_summary
    n_ok = int(np.sum(converged))
    for p in paths:
        print(f"wrote {p}")
    print(f"{n_ok} of {len(angles)} angles converged")
    for name, rows in (tables or {}).items():
        for line in validity_summary(rows):
            print(f"warning: {name}: {line} (see the validity_reasons column)", file=sys.stderr)
    if n_ok < len(angles):
        bad = [f"{a:g}" for a, c in zip(angles, converged) if not c]
        print(f"not converged at {', '.join(bad)} deg (see the converged/status columns)", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="knee3d", description="3-D musculoskeletal knee model (after Kim 1998)")
    sub = p.add_subparsers(dest="command", required=True)

    sp = sub.add_parser("passive", help="passive path (unloaded knee under the preload) over flexion")
    add_angles(sp, "0:120:5", "angles in deg, start:stop:step (default 0:120:5)", flag="--flexion")
    add_out(sp, "output folder (passive.csv, passive.png)")
    add_passive_options(sp)
    sp.set_defaults(func=cmd_passive)

    from .experiments.passive import LAXITY_TESTS
    sp = sub.add_parser("laxity", help="in vitro style laxity test over flexion")
    sp.add_argument("--test", required=True, choices=list(LAXITY_TESTS))
    sp.add_argument("--load", required=True, type=float, help="load magnitude: N for drawer tests, N m for rotations")
    add_angles(sp, "0:90:15", flag="--flexion")
    add_out(sp, "output folder (laxity-<test>.csv and .png)")
    sp.add_argument("--data", default=None, help="laxity data CSV for the plot (default: the packaged copy)")
    add_passive_options(sp)
    sp.set_defaults(func=cmd_laxity)

    sp = sub.add_parser("sweep", help="maximum isometric extension or flexion over flexion angles")
    add_task(sp)
    add_angles(sp, "0:90:5")
    add_out(sp, "output folder (<task>.csv)")
    COCONTRACTION.add(sp)
    add_isometric_options(sp)
    sp.set_defaults(func=cmd_sweep)

    sp = sub.add_parser("reproduce", help="the main job: both isometric sweeps, tables and figures")
    add_out(sp, "output folder (default results)", default="results")
    add_angles(sp, "0:90:5")
    TORQUE_TARGETS.add(sp)
    add_isometric_options(sp)
    sp.set_defaults(func=cmd_reproduce)

    sp = sub.add_parser("calibrate-muscles", help="fit muscle force scales and tendon slack lengths to torque data")
    add_out(sp, "muscle TOML to write (plus .report.md and .report.png)")
    add_angles(sp, "0:90:5", "sweep angles of the fit, deg (default 0:90:5, the grid of reproduce)")
    TORQUE_TARGETS.add(sp)
    sp.add_argument("--max-evaluations", type=int, default=120, help="limit on Levenberg-Marquardt trial evaluations "
                    "(each: both sweeps), after the start grid")
    add_isometric_options(sp, "the uncalibrated Lenhart 2015 base, the start of the fit")
    sp.set_defaults(func=cmd_calibrate_muscles)

    sp = sub.add_parser("calibrate-ligaments", help="fit ligament reference strains to laxity data")
    PARAMS.add(sp, help="starting parameter file (default: the packaged uncalibrated base)")
    sp.add_argument("--data", default=None, help="laxity data CSV (default: the packaged copy of the pooled cadaver data)")
    add_out(sp, "parameter file to write (plus .report.md and .report.png)")
    sp.add_argument("--fit-stiffness", action="store_true", help="also fit one stiffness scale per ligament group")
    sp.add_argument("--tests", default="auto",
                    help="laxity tests to fit, comma separated (default auto: all but external rotation, and external "
                         "rotation too for a knee with the posterolateral corner PFL; docs/laxity.md)")
    sp.add_argument("--max-evaluations", type=int, default=400, help="limit on laxity-set evaluations")
    sp.add_argument("--prior-sigma", type=float, default=0.02,
                    help="strain deviation from the starting reference strain that costs as much as one target spread")
    sp.add_argument("--prior-weight", type=float, default=1.0, help="weight of that prior (0 switches it off)")
    PRELOAD.add(sp, help="compressive preload, N (default 20)")
    GRAVITY.add(sp, help="gravity on the shank during the laxity tests")
    sp.set_defaults(func=cmd_calibrate)

    from .experiments.lumping import BUNDLE_SETS
    sp = sub.add_parser("lump-ligaments", help="lump the source's ligament strands into bundles (fit slack length "
                        "and stiffness to the strands' summed force)")
    sp.add_argument("--bundles", default="kim12", choices=list(BUNDLE_SETS),
                    help="bundle set: Kim's 12 (default) or the 12 plus the posterolateral corner (PFL)")
    PARAMS.add(sp, help="knee file whose contact, surfaces and shank are kept "
                        "(default: the packaged uncalibrated base)")
    sp.add_argument("--strands", default=None, help="strand TOML (default: the packaged Lenhart 2015 strands)")
    add_out(sp, "parameter file to write (plus .report.md)")
    PRELOAD.add(sp, help="compressive preload of the strand knee's poses, N")
    GRAVITY.add(sp, help="gravity on the shank during those solves")
    sp.set_defaults(func=cmd_lump_ligaments)

    cli_view.register(sub)  # commands of their own modules: view, sensitivity
    cli_sensitivity.register(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except Knee3dError as exc:
        print(f"knee3d: error: {exc}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
