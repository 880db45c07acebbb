"""Command line: ``knee3d sensitivity`` (local derivatives, Morris, Sobol; serial or on Dask).

    knee3d sensitivity --space ligaments-contact --method morris --task extension --angles 0:90:10 \\
        --outputs "max(lig_pAC_N),max(tf_total_N),torque_Nm@60" --samples 10 --out study --workers 2

Writes into ``--out``: ``study.json``, ``design.csv`` and ``results.csv`` (one row per sample and angle,
appended as batches finish; a rerun resumes), ``outputs.csv`` (the scalar outputs per sample),
``indices.csv`` and ``morris.png`` / ``sobol.png``; for ``--method local``: ``local.csv`` and
``tornado.png``. Exit status 3 when a sample failed or an output could not be analysed.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from .cli_common import (EXIT_INTERRUPTED, EXIT_NOT_CONVERGED, EXIT_OK, ISOMETRIC_KERNELS, add_flexion,
                         add_isometric_options, add_out, add_run_options, add_task, check_number, check_out_folder,
                         describe_angles, isometric_inputs, isometric_range, load_input)
from .errors import Knee3dError

LOCAL_FILES = ("local.csv", "tornado.png")
# what a global study writes in its folder (the study itself, then its analysis)
STUDY_FILES = ("study.json", "design.csv", "results.csv", "outputs.csv", "indices.csv")


def register(sub) -> None:
    """Add the ``sensitivity`` sub-command to the knee3d argument parser's sub-parsers ``sub``."""
    from .experiments.sensitivity.outputs import DEFAULT_OUTPUTS
    sp = sub.add_parser("sensitivity", help="parameter sensitivities: local (implicit function theorem), "
                                            "Morris or Sobol (SALib), serial or on Dask",
                        description="Which parameters drive the outputs of an isometric sweep, and by how much.")
    sp.add_argument("--space", required=True, metavar="TOML",
                    help="parameter space TOML, or a packaged space name (ligaments-contact, muscles) (required)")
    sp.add_argument("--method", required=True, choices=["local", "morris", "sobol"],
                    help="local derivatives at the nominal knee (implicit function theorem), Morris elementary "
                         "effects or Sobol indices (required)")
    add_task(sp, default="extension")
    add_flexion(sp, "0:90:10", "isometric", "flexion angles of the sweep, deg")
    sp.add_argument("--outputs", default=DEFAULT_OUTPUTS, metavar="LIST",
                    help="comma list of COLUMN@ANGLE, max(COLUMN), min(COLUMN), mean(COLUMN) or COLUMN (every "
                         "angle), COLUMN any sweep column (default %(default)s)")
    sp.add_argument("--samples", type=int, default=None, metavar="N",
                    help="morris: trajectories r (r (D+1) solves, default 10); sobol: base sample N, a power of 2 "
                         "(N (D+2) solves, default 64)")
    add_out(sp, "output folder (a folder holding the same study is resumed)")
    where = sp.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, metavar="N",
                       help="start a local dask cluster with N worker processes (default: solve in this process)")
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="address of an existing dask scheduler (tcp://host:port) (default: none)")
    sp.add_argument("--seed", type=int, default=0, help="seed of the design, >= 0 (default %(default)s)")
    sp.add_argument("--levels", type=int, default=4,
                    help="morris grid levels, an even number >= 2 (default %(default)s)")
    sp.add_argument("--second-order", action="store_true", help="sobol: also second-order indices (N (2D+2) solves)")
    sp.add_argument("--batch-size", type=int, default=1, metavar="N",
                    help="samples per task / per write (default %(default)s)")
    sp.add_argument("--on-failure", default="refuse", choices=["refuse", "drop"],
                    help="outputs with failed samples: refuse to analyse them, or drop the Morris trajectories / "
                         "Saltelli blocks that hold them (default %(default)s)")
    sp.add_argument("--fd-check", action="store_true",
                    help="local: also finite differences of re-solved equilibria, side by side")
    add_isometric_options(sp)
    add_run_options(sp)
    sp.epilog = ("--force: for local, overwrite local.csv and the tornado plots; for morris and sobol, discard "
                 "another study found in the --out folder (a folder holding the same study is resumed without it)")
    sp.set_defaults(func=cmd_sensitivity)


def _spec(args, angles, dimension):
    """The global study's StudySpec, checked (samples, levels) before any solve."""
    from .experiments.sensitivity.runner import StudySpec
    samples = args.samples if args.samples is not None else (10 if args.method == "morris" else 64)
    spec = StudySpec(args.method, args.task, tuple(float(a) for a in angles), samples, args.seed, args.levels,
                     args.second_order)
    spec.check(dimension)
    return spec


def _check_study_folder(out: Path, spec, space, model, force: bool) -> None:
    """An --out folder holding another study is refused (unless ``force``: its study files go);
    one holding the same study is resumed."""
    import json

    from .experiments.sensitivity.runner import study_description, study_key
    path = out / "study.json"
    if not path.exists():
        return
    desc = study_description(spec, space, model)
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        old = {"unreadable": str(exc)}
    if old.get("key") == study_key(desc):
        return
    if not force:
        prev = old.get("description", {})
        diff = [k for k in sorted(set(prev) | set(desc)) if prev.get(k) != desc.get(k)]
        what = ", ".join(diff) or "model or code version"
        raise Knee3dError(f"--out {out}: holds a different study (differs in: {what}); nothing was reused or "
                          "overwritten: use another --out folder, or --force to discard that study")
    for name in STUDY_FILES:
        (out / name).unlink(missing_ok=True)


def _check_scheduler(address: str) -> None:
    """``--scheduler``: an address dask can read and, for tcp/tls, a port that answers (a 5 s probe),
    so that a typo is one line before the nominal sweep rather than a traceback after it."""
    import socket

    from distributed.comm.addressing import parse_address, parse_host_port
    try:
        scheme, loc = parse_address(address)
        host, port = parse_host_port(loc)
    except ValueError as exc:
        raise Knee3dError(f"--scheduler {address}: {exc} (give e.g. tcp://host:8786)") from None
    if scheme in ("tcp", "tls"):
        try:
            socket.create_connection((host, port), timeout=5.0).close()
        except OSError as exc:
            raise Knee3dError(f"--scheduler {address}: no scheduler answers there ({exc.strerror or exc})") from None


def cmd_sensitivity(args) -> int:
    from .experiments.sensitivity.model import ModelParameters
    from .experiments.sensitivity.outputs import parse_outputs
    from .experiments.sensitivity.solve import nominal_solution, sweep_output_columns
    from .experiments.sensitivity.space import load_space

    rep = args.reporter
    angles = isometric_range(args)
    local = args.method == "local"
    if local and (args.workers is not None or args.scheduler is not None or args.samples is not None):
        raise Knee3dError("--samples, --workers and --scheduler belong to morris and sobol; local sensitivities "
                          "take one nominal solve per angle plus residual evaluations and run in this process")
    check_number("--workers", args.workers, low=1, integer=True)
    check_number("--batch-size", args.batch_size, low=1, integer=True)
    check_number("--seed", args.seed, low=0, integer=True)
    if args.scheduler is not None:
        _check_scheduler(args.scheduler)
    out = check_out_folder("--out", args.out, LOCAL_FILES if local else (), args.force)
    params, muscles, pf = isometric_inputs(args)
    model = ModelParameters(params, muscles, pf, float(args.pad_distance))
    space = load_input("--space", args.space, load_space, model)
    spec = None
    if not local:
        spec = _spec(args, angles, space.dimension)
        _check_study_folder(out, spec, space, model, args.force)
    try:
        rep.kernels(ISOMETRIC_KERNELS)
        # the output columns are those of a sweep row: named by one evaluation, checked before any solve
        # (where that evaluation cannot be made, after the nominal sweep as below)
        columns = sweep_output_columns(model, args.task, float(angles[0]))
        if columns is not None:
            load_input("--outputs", args.outputs, parse_outputs, angles, columns)
        with rep.phase(f"nominal {args.task} sweep {describe_angles(angles)}", len(angles)) as cb:
            nominal = nominal_solution(model, args.task, angles, progress=cb)
        outputs = load_input("--outputs", args.outputs, parse_outputs, angles, nominal.output_columns)
        if local:
            return _local(args, model, space, nominal, outputs, out)
        return _global(args, model, space, spec, nominal, outputs, out)
    except KeyboardInterrupt:
        if local:
            print("\ninterrupted", file=sys.stderr)
        else:
            done = _count_done(out, len(angles))
            print(f"\ninterrupted: {done} complete samples are in {out / 'results.csv'}; rerun the same command "
                  "to resume", file=sys.stderr)
        return EXIT_INTERRUPTED


def _local(args, model, space, nominal, outputs, out):
    from .experiments.sensitivity.local import fd_sensitivities, local_sensitivities, local_table
    from .outputs.sensitivity_plots import plot_tornado
    from .outputs.tables import write_csv
    rep = args.reporter
    out.mkdir(parents=True, exist_ok=True)
    with rep.phase(f"local sensitivities to {space.dimension} parameters", space.dimension, "parameter") as cb:
        ls = local_sensitivities(model, space, nominal, progress=cb)
    fd = None
    if args.fd_check:
        with rep.phase("finite differences of re-solved equilibria", space.dimension, "parameter") as cb:
            fd = fd_sensitivities(model, space, nominal, progress=cb)
    rows = local_table(ls, outputs, fd)
    paths = [write_csv(rows, out / "local.csv")] + plot_tornado(rows, out / "tornado")
    for p in paths:
        rep.info(f"wrote {p}")
    n_a = len(nominal.angles_deg)
    print(f"local sensitivities of {len(outputs)} output(s) to {space.dimension} parameters at {n_a} angle(s): "
          f"{ls.seconds:.2f} s (implicit function theorem, {ls.evaluations} residual evaluations)")
    if fd is not None:
        worst = max((r["fd_rel_diff"] for r in rows if np.isfinite(r["fd_rel_diff"])), default=float("nan"))
        print(f"finite differences of re-solved equilibria: {fd.seconds:.2f} s ({fd.notes['newton_iterations']} "
              f"Newton iterations); largest relative difference {worst:.1e}")
    _print_top(rows, "elasticity", "elasticity")
    bad = [s for s in ls.status if not s.startswith("ok")]
    if bad:
        print(f"not differentiated at {len(bad)} angle(s): {'; '.join(sorted(set(bad)))}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def _global(args, model, space, spec, nominal, outputs, out):
    from .experiments.sensitivity import global_
    from .experiments.sensitivity.runner import run_study
    from .outputs.sensitivity_plots import plot_morris, plot_sobol
    from .outputs.tables import write_csv
    rep = args.reporter
    n = global_.n_samples(args.method, space.dimension, spec.samples, args.second_order)
    where = (f"{args.workers} local dask worker(s)" if args.workers else
             f"the dask scheduler at {args.scheduler}" if args.scheduler else "this process")
    rep.info(f"{args.method}: {space.dimension} parameters, {n} samples x {len(nominal.angles_deg)} angles on {where}")
    # run_study draws its own bar on a terminal; off one, the phase's start and end lines
    with rep.phase(f"{args.method} samples ({n})", n, "sample", bar=False):
        run = run_study(model, space, spec, out, workers=args.workers, scheduler=args.scheduler,
                        batch_size=args.batch_size, nominal=nominal, progress=not rep.quiet)
    for note in run.notes:
        rep.info(note)
    solves = run.computed * len(nominal.angles_deg)
    rate = f", {solves / run.seconds:.1f} solves/s" if run.computed and run.seconds > 0 else ""
    print(f"solved {run.computed} sample(s) ({solves} equilibria) in {run.seconds:.1f} s{rate}; "
          f"{run.reused} reused from an earlier run")
    Y = run.outputs(outputs)
    rows = global_.analyze(space, args.method, run.unit, Y, args.levels, args.second_order, args.seed,
                           args.on_failure)
    table = []
    failed = set(run.failed_samples)
    for s in range(run.n_samples):
        row = {"sample": s, "failed": s in failed}
        row.update({p: float(v) for p, v in zip(space.names, run.x[s])})
        row.update({k: float(v[s]) for k, v in Y.items()})
        table.append(row)
    paths = [write_csv(table, out / "outputs.csv"), write_csv(rows, out / "indices.csv")]
    paths += (plot_morris if args.method == "morris" else plot_sobol)(rows, out / args.method)
    for p in paths:
        rep.info(f"wrote {p}")
    _print_top(rows, "mu_star" if args.method == "morris" else "ST", "mu*" if args.method == "morris" else "ST")
    code = EXIT_OK
    if failed:
        print(f"{len(failed)} of {run.n_samples} samples failed at some angle (their rows in results.csv say "
              f"why): {', '.join(map(str, sorted(failed)[:20]))}", file=sys.stderr)
        code = EXIT_NOT_CONVERGED
    skipped = sorted({r["output"] for r in rows if str(r["status"]).startswith("not analysed")})
    if skipped:
        print(f"not analysed: {', '.join(skipped)} (see the status column of indices.csv)", file=sys.stderr)
        code = EXIT_NOT_CONVERGED
    return code


def _count_done(out, n_angles):
    import csv
    try:
        with (out / "results.csv").open() as fh:
            samples = [r["sample"] for r in csv.DictReader(fh)]
    except OSError:
        return 0
    from collections import Counter
    return sum(1 for c in Counter(samples).values() if c == n_angles)


def _print_top(rows, key, label, k=3):
    by = {}
    for r in rows:
        by.setdefault(r["output"], []).append(r)
    for name, rs in by.items():
        vals = [(abs(r[key]), r) for r in rs if isinstance(r[key], float) and np.isfinite(r[key])]
        if not vals:
            print(f"  {name}: {rs[0]['status']}")
            continue
        top = sorted(vals, key=lambda t: -t[0])[:k]
        print(f"  {name}: " + ", ".join(f"{r['parameter']} ({label} {r[key]:.3g})" for _, r in top))
