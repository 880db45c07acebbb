"""Command line: ``knee3d passive | laxity | sweep | reproduce | calibrate-muscles |
calibrate-ligaments | lump-ligaments`` here, ``view`` (``cli_view``) and ``sensitivity``
(``cli_sensitivity``) in modules of their own; :func:`build_parser` assembles them, :func:`main` runs one.

Every command checks its whole input before it solves anything: the angles against the range its model
covers, the numbers, the input files (read and validated), the outputs (a file where a folder is
expected, or the reverse, is refused; an existing output file is overwritten only with ``--force``).

Exit status (``cli_common``): 0 success; 1 input refused (one line on stderr naming the option or file);
2 a command line that does not parse; 3 the command finished but some angle did not converge (those
rows say ``converged=false`` with their diagnostics); 130 interrupted.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from . import cli_sensitivity, cli_view
from .cli_common import (COCONTRACTION, EXIT_ERROR, EXIT_INTERRUPTED, EXIT_NOT_CONVERGED, EXIT_OK, EXIT_USAGE,
                         GRAVITY, ISOMETRIC_KERNELS, PARAMS, PASSIVE_KERNELS, PRELOAD, TORQUE_TARGETS, Parser,
                         Reporter, add_flexion, add_isometric_options, add_out, add_passive_options, add_run_options,
                         add_task, attach_negative_values, check_number, check_out_file, check_out_folder,
                         describe_angles, isometric_inputs, isometric_knee, isometric_range, load_input, make_folder,
                         parse_angles, passive_conditions, passive_range)
from .errors import Knee3dError

# parse_angles and the exit codes are re-exported: ``from knee3d.cli import main, parse_angles``
__all__ = ["EXIT_ERROR", "EXIT_NOT_CONVERGED", "EXIT_OK", "EXIT_USAGE", "build_parser", "main", "parse_angles"]


def _passive_params(args):
    from .parameters import load_parameters
    return load_input("--params", args.params, load_parameters)


def cmd_passive(args) -> int:
    from .equilibrium import PassiveKnee
    from .experiments.passive import passive_path
    from .outputs.plots import plot_passive
    from .outputs.tables import state_columns, write_csv
    rep = args.reporter
    angles = passive_range(args)
    out = check_out_folder("--out", args.out, ["passive.csv", "passive.png"], args.force)
    conditions = passive_conditions(args)
    params = _passive_params(args)
    make_folder("--out", out)
    rep.kernels(PASSIVE_KERNELS)
    knee = PassiveKnee(params)
    with rep.phase(f"passive path {describe_angles(angles)}", len(angles)) as cb:
        sweep = passive_path(knee, angles, conditions, progress=cb)
    rows = [state_columns(knee, r) for r in sweep.results]
    csv_path = write_csv(rows, out / "passive.csv")
    png = plot_passive(rows, out / "passive.png")
    return _summary(rep, [r.converged for r in sweep.results], angles, [csv_path, png], {"passive": rows})


def cmd_laxity(args) -> int:
    from .equilibrium import PassiveKnee
    from .experiments.calibration import load_laxity_targets
    from .experiments.passive import check_laxity_load, laxity, passive_path
    from .outputs.plots import plot_laxity
    from .outputs.tables import state_columns, write_csv
    rep = args.reporter
    angles = passive_range(args)
    check_number("--load", args.load, low=0.0)
    check_laxity_load(args.test, args.load)  # (a load no knee carries: refused before any solve)
    names = [f"laxity-{args.test}.csv", f"laxity-{args.test}.png"]
    out = check_out_folder("--out", args.out, names, args.force)
    conditions = passive_conditions(args)
    params = _passive_params(args)
    targets = load_input("--data", args.data, load_laxity_targets)
    make_folder("--out", out)
    rep.kernels(PASSIVE_KERNELS)
    knee = PassiveKnee(params)
    unit = "N m" if args.test in ("varus", "valgus", "internal", "external") else "N"
    with rep.phase(f"{args.test} laxity, {args.load:g} {unit}, {describe_angles(angles)} (unloaded and loaded)",
                   2 * len(angles)) as cb:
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
    csv_path = write_csv(rows, out / names[0])
    png = plot_laxity(res, out / names[1], targets, knee.ligaments.names)
    return _summary(rep, [r["converged"] for r in rows], angles, [csv_path, png], {f"{args.test} laxity": rows})


def cmd_calibrate(args) -> int:
    from .equilibrium import PassiveKnee
    from .experiments.calibration import (calibrate_ligaments, calibrated_header, calibrated_sources,
                                          calibration_report, default_fit_tests, default_laxity_data_path,
                                          load_laxity_targets, model_laxities)
    from .experiments.passive import LAXITY_TESTS
    from .experiments.restraints import roles_report
    from .outputs.plots import plot_calibration
    from .parameters import base_parameter_path, load_parameters, save_parameters
    rep = args.reporter
    out = check_out_file("--out", args.out, (".report.md", ".report.png"), args.force)
    check_number("--prior-sigma", args.prior_sigma, low=0.0, low_open=True)
    check_number("--prior-weight", args.prior_weight, low=0.0)
    check_number("--max-evaluations", args.max_evaluations, low=1, integer=True)
    conditions = passive_conditions(args)
    params = load_input("--params", args.params or base_parameter_path(), load_parameters)
    data = args.data or default_laxity_data_path()
    tests = (default_fit_tests(params) if args.tests == "auto"
             else [t.strip() for t in args.tests.split(",") if t.strip()])
    if not tests:
        raise Knee3dError("--tests is empty: name laxity tests, comma separated, or auto")
    unknown = [t for t in tests if t not in LAXITY_TESTS]
    if unknown:
        raise Knee3dError(f"--tests: unknown laxity test {unknown[0]!r}; valid tests: {', '.join(LAXITY_TESTS)}")
    targets = load_input("--data", data, load_laxity_targets, tests=tests)
    everything = load_input("--data", data, load_laxity_targets)
    make_folder("--out", out.parent)
    rep.kernels(PASSIVE_KERNELS)
    with rep.phase(f"calibrating to {len(targets)} laxity target(s)", unit="laxity-set evaluation") as cb:
        res = calibrate_ligaments(params, targets, conditions, fit_stiffness=args.fit_stiffness,
                                  prior_sigma=args.prior_sigma, prior_weight=args.prior_weight,
                                  max_evaluations=args.max_evaluations, progress=cb)
    save_parameters(res.params, out, calibrated_header(res, str(data)), calibrated_sources(res))
    report = out.with_suffix(".report.md")
    # predictions for every target in the file, fitted or not
    with rep.phase(f"the laxities of all {len(everything)} target(s), before and after the fit"):
        pred_before, _ = model_laxities(res.initial, everything, conditions)
        pred_after, _ = model_laxities(res.params, everything, conditions)
    report.write_text(calibration_report(res, out.name, Path(data).name, everything, pred_before, pred_after)
                      + "\n## What each bundle does (the fitted knee)\n\n" + roles_report(PassiveKnee(res.params)))
    plot_calibration(res, out.with_suffix(".report.png"), everything, pred_before, pred_after)
    rep.info(f"wrote {out}, {report} and {out.with_suffix('.report.png')}")
    print(f"normalized RMS laxity error: {res.rms_normalized(res.model_before):.3f} -> "
          f"{res.rms_normalized(res.model_after):.3f}; {res.message}")
    return EXIT_OK if res.success else EXIT_NOT_CONVERGED


def _run_sweep(rep, knee, task_name, angles, cocontraction=0.0):
    from .experiments.isometric import isometric_sweep
    from .isometric import IsometricTask
    from .outputs.tables import isometric_columns
    task = IsometricTask(task_name, cocontraction)
    with rep.phase(f"{task_name} sweep {describe_angles(angles)}", len(angles)) as cb:
        sweep = isometric_sweep(knee, task, angles, progress=cb)
    return [isometric_columns(knee, r) for r in sweep.results]


def cmd_sweep(args) -> int:
    from .outputs.tables import write_csv
    rep = args.reporter
    angles = isometric_range(args)
    out = check_out_folder("--out", args.out, [f"{args.task}.csv"], args.force)
    inputs = isometric_inputs(args)
    make_folder("--out", out)
    rep.kernels(ISOMETRIC_KERNELS)
    knee = isometric_knee(args, inputs)
    rows = _run_sweep(rep, knee, args.task, angles, args.cocontraction)
    path = write_csv(rows, out / f"{args.task}.csv")
    return _summary(rep, [r["converged"] for r in rows], angles, [path], {args.task: rows})


def cmd_reproduce(args) -> int:
    from .experiments.isometric import load_torque_targets
    from .outputs.plots import plot_sweep_forces, plot_torque
    from .outputs.tables import write_csv
    rep = args.reporter
    angles = isometric_range(args)
    names = ["extension.csv", "flexion.csv", "torque-angle.png", "forces.png"]
    out = check_out_folder("--out", args.out, names, args.force)
    targets = load_input("--targets", args.targets, load_torque_targets)
    inputs = isometric_inputs(args)
    make_folder("--out", out)
    rep.kernels(ISOMETRIC_KERNELS)
    knee = isometric_knee(args, inputs)
    tables, paths, conv = {}, [], []
    for task in ("extension", "flexion"):
        rows = _run_sweep(rep, knee, task, angles)
        tables[task] = rows
        paths.append(write_csv(rows, out / f"{task}.csv"))
        conv += [r["converged"] for r in rows]
    paths.append(plot_torque(tables, targets, out / "torque-angle.png"))
    paths.append(plot_sweep_forces(tables, out / "forces.png"))
    return _summary(rep, conv, np.concatenate([angles, angles]), paths, tables)


def cmd_calibrate_muscles(args) -> int:
    from .experiments.isometric import default_torque_targets_path, isometric_sweep, load_torque_targets
    from .experiments.muscle_calibration import (agonist_activity, calibrate_muscles, muscle_calibration_report,
                                                 write_calibrated_muscles)
    from .isometric import IsometricKnee, IsometricTask
    from .muscle_parameters import base_muscle_file
    from .outputs.plots import plot_muscle_calibration
    rep = args.reporter
    angles = isometric_range(args)
    out = check_out_file("--out", args.out, (".report.md", ".report.png"), args.force)
    check_number("--max-evaluations", args.max_evaluations, low=1, integer=True)
    data = args.targets or default_torque_targets_path()
    targets = load_input("--targets", data, load_torque_targets)
    start = args.muscles or base_muscle_file()
    args.muscles = start
    params, muscles, pf = isometric_inputs(args)
    make_folder("--out", out.parent)
    rep.kernels(ISOMETRIC_KERNELS)
    with rep.phase(f"calibrating muscles at {describe_angles(angles)}", unit="sweep pair") as cb:
        res = calibrate_muscles(params, muscles, pf, targets, angles, max_evaluations=args.max_evaluations,
                                progress=cb)
    write_calibrated_muscles(res, start, out, Path(data).name)
    knee = IsometricKnee(params, res.muscle_set, pf)
    with rep.phase("both sweeps of the fitted muscles", 2 * len(angles)) as cb:
        sweeps = {t: isometric_sweep(knee, IsometricTask(t), angles, progress=cb) for t in ("extension", "flexion")}
    activity = agonist_activity(knee, sweeps)
    report = out.with_suffix(".report.md")
    report.write_text(muscle_calibration_report(res, out.name, Path(data).name, activity))
    plot_muscle_calibration(res, out.with_suffix(".report.png"))
    rep.info(f"wrote {out}, {report} and {out.with_suffix('.report.png')}")
    print(f"normalized RMS torque error: {res.rms_normalized(res.before):.3f} -> {res.rms_normalized(res.after):.3f}; "
          f"{res.message}")
    return EXIT_OK if res.success else EXIT_NOT_CONVERGED


def cmd_lump_ligaments(args) -> int:
    from .experiments.lumping import BUNDLE_SETS, lump_ligaments, lumped_header, lumped_sources, lumping_report
    from .parameters import base_parameter_path, load_parameters, save_parameters
    from .strand_parameters import default_strand_file, load_strands
    rep = args.reporter
    out = check_out_file("--out", args.out, (".report.md",), args.force)
    conditions = passive_conditions(args)
    start = args.params or base_parameter_path()
    strand_file = args.strands or default_strand_file()
    base = load_input("--params", start, load_parameters)
    strands = load_input("--strands", strand_file, load_strands)
    make_folder("--out", out.parent)
    rep.kernels(PASSIVE_KERNELS)
    with rep.phase(f"lumping {len(strands.strands)} strands into the {args.bundles} bundles",
                   unit="strand knee pose") as cb:
        res = lump_ligaments(base, strands, BUNDLE_SETS[args.bundles], conditions, progress=cb)
    save_parameters(res.params, out, lumped_header(res, str(start), str(strand_file)), lumped_sources(res))
    report = out.with_suffix(".report.md")
    report.write_text(lumping_report(res, out.name))
    print(f"wrote {out} and {report}")
    return EXIT_OK


def _summary(rep, converged, angles, paths, tables=None) -> int:
    """Print what was written (unless quiet) and, last, how many angles converged; warn (stderr) about
    the rows of ``tables`` ({name: rows}) outside a law's validity range (their ``validity_reasons``
    column). Returns the exit status: 3 if some angle did not converge."""
    from .experiments.validity import validity_summary
    n_ok = int(np.sum(converged))
    for p in paths:
        rep.info(f"wrote {p}")
    for name, rows in (tables or {}).items():
        for line in validity_summary(rows):
            print(f"warning: {name}: {line} (see the validity_reasons column)", file=sys.stderr)
    print(f"{n_ok} of {len(angles)} angles converged")
    if n_ok < len(angles):
        bad = [f"{a:g}" for a, c in zip(angles, converged) if not c]
        print(f"not converged at {', '.join(bad)} deg (see the converged/status columns)", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def _command(sub, name: str, help: str, description: str | None = None):
    """A sub-command's parser: ``help`` in the command list, ``description`` (default ``help``) on top of
    its own help."""
    return sub.add_parser(name, help=help, description=description or help[0].upper() + help[1:] + ".")


def build_parser() -> Parser:
    """The knee3d argument parser: every sub-command, every option with its help and default."""
    from . import __version__
    from .experiments.lumping import BUNDLE_SETS
    from .experiments.passive import LAXITY_TESTS
    p = Parser(prog="knee3d", description="3-D musculoskeletal knee model (after Kim 1998): passive path, laxity "
               "tests, isometric torque sweeps, calibrations, sensitivity studies and a 3-D viewer. Angles are "
               "in deg, forces in N, moments in N m, lengths in m (--pad-distance) or as the option says.",
               epilog="exit status: 0 success; 1 input refused (one line naming the option or file, before any "
                      "solve); 2 a command line that does not parse; 3 some angle (sample, fit) did not converge; "
                      "130 interrupted")
    p.add_argument("--version", action="version", version=f"knee3d {__version__}",
                   help="print the version (knee3d X.Y.Z) and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND",
                           help="the command to run (knee3d COMMAND --help for its options)")

    sp = _command(sub, "passive", "passive path (unloaded knee under the preload) over flexion")
    add_flexion(sp, "0:120:5", "passive")
    add_out(sp, "output folder (passive.csv, passive.png)")
    add_passive_options(sp)
    add_run_options(sp)
    sp.set_defaults(func=cmd_passive)

    sp = _command(sub, "laxity", "in vitro style laxity test over flexion")
    sp.add_argument("--test", required=True, choices=list(LAXITY_TESTS),
                    help="laxity test: anterior/posterior drawer (load in N), varus/valgus or internal/external "
                         "rotation (load in N m) (required)")
    sp.add_argument("--load", required=True, type=float, metavar="LOAD",
                    help="load magnitude, >= 0: N for drawer tests, N m for rotations; its direction comes from "
                         "--test (required)")
    add_flexion(sp, "0:90:15", "passive")
    add_out(sp, "output folder (laxity-<test>.csv and .png)")
    sp.add_argument("--data", default=None, metavar="CSV",
                    help="laxity data CSV for the plot (default: the packaged copy of the pooled cadaver data)")
    add_passive_options(sp)
    add_run_options(sp)
    sp.set_defaults(func=cmd_laxity)

    sp = _command(sub, "sweep", "maximum isometric extension or flexion over flexion angles")
    add_task(sp)
    add_flexion(sp, "0:90:5", "isometric")
    add_out(sp, "output folder (<task>.csv)")
    COCONTRACTION.add(sp)
    add_isometric_options(sp)
    add_run_options(sp)
    sp.set_defaults(func=cmd_sweep)

    sp = _command(sub, "reproduce", "the main job: both isometric sweeps, tables and figures")
    add_out(sp, "output folder (extension.csv, flexion.csv, torque-angle.png, forces.png)", default="results")
    add_flexion(sp, "0:90:5", "isometric")
    TORQUE_TARGETS.add(sp)
    add_isometric_options(sp)
    add_run_options(sp)
    sp.set_defaults(func=cmd_reproduce)

    sp = _command(sub, "calibrate-muscles", "fit muscle force scales and tendon slack lengths to torque data")
    add_out(sp, "muscle TOML to write (plus .report.md and .report.png beside it)")
    add_flexion(sp, "0:90:5", "isometric", "sweep angles of the fit, deg (the grid of reproduce)")
    TORQUE_TARGETS.add(sp)
    sp.add_argument("--max-evaluations", type=int, default=120, metavar="N",
                    help="limit on Levenberg-Marquardt trial evaluations (each: both sweeps), after the start grid "
                         "(default %(default)s)")
    # the fit's knees have the packaged pad distance (experiments.muscle_calibration): no --pad-distance here
    add_isometric_options(sp, "the uncalibrated Lenhart 2015 base, the start of the fit", pad=False)
    add_run_options(sp)
    sp.set_defaults(func=cmd_calibrate_muscles)

    sp = _command(sub, "calibrate-ligaments", "fit ligament reference strains to laxity data")
    PARAMS.add(sp, help="starting parameter file (default: the packaged uncalibrated base)")
    sp.add_argument("--data", default=None, metavar="CSV",
                    help="laxity data CSV (default: the packaged copy of the pooled cadaver data)")
    add_out(sp, "parameter file to write (plus .report.md and .report.png beside it)")
    sp.add_argument("--fit-stiffness", action="store_true", help="also fit one stiffness scale per ligament group")
    sp.add_argument("--tests", default="auto", metavar="TESTS",
                    help="laxity tests to fit, comma separated (default %(default)s: all but external rotation, and "
                         "external rotation too for a knee with the posterolateral corner PFL; docs/laxity.md)")
    sp.add_argument("--max-evaluations", type=int, default=400, metavar="N",
                    help="limit on laxity-set evaluations (default %(default)s)")
    sp.add_argument("--prior-sigma", type=float, default=0.02, metavar="STRAIN",
                    help="strain deviation from the starting reference strain that costs as much as one target "
                         "spread, > 0 (default %(default)s)")
    sp.add_argument("--prior-weight", type=float, default=1.0, metavar="W",
                    help="weight of that prior, >= 0 (0 switches it off; default %(default)s)")
    PRELOAD.add(sp)
    GRAVITY.add(sp, help="gravity on the shank during the laxity tests; off by default")
    add_run_options(sp)
    sp.set_defaults(func=cmd_calibrate)

    sp = _command(sub, "lump-ligaments", "lump the source's ligament strands into bundles (fit slack length "
                  "and stiffness to the strands' summed force)")
    sp.add_argument("--bundles", default="kim12", choices=list(BUNDLE_SETS),
                    help="bundle set: Kim's 12 (kim12) or the 12 plus the posterolateral corner PFL "
                         "(default %(default)s)")
    PARAMS.add(sp, help="knee file whose contact, surfaces and shank are kept "
                        "(default: the packaged uncalibrated base)")
    sp.add_argument("--strands", default=None, metavar="TOML",
                    help="strand TOML (default: the packaged Lenhart 2015 strands)")
    add_out(sp, "parameter file to write (plus .report.md beside it)")
    PRELOAD.add(sp, help="compressive preload of the strand knee's poses, N (default %(default)s)")
    GRAVITY.add(sp, help="gravity on the shank during those solves; off by default")
    add_run_options(sp)
    sp.set_defaults(func=cmd_lump_ligaments)

    cli_view.register(sub)  # commands of their own modules: view, sensitivity
    cli_sensitivity.register(sub)
    return p


def main(argv=None) -> int:
    """Run one command (``argv``: its arguments, default ``sys.argv[1:]``); returns the exit status.
    A user error is one line on stderr, never a traceback."""
    argv = attach_negative_values(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help and --version (0), or a usage error (2), its line printed
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    args.reporter = Reporter(args.command, args.quiet)
    try:
        return args.func(args)
    except Knee3dError as exc:
        print(f"knee3d: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("\nknee3d: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
