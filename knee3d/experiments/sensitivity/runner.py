"""Running a global study: serial in this process, on a local ``dask.distributed`` cluster started
here (``workers=N``), or on an existing one (``scheduler=ADDRESS``).

The driver solves the nominal sweep, draws the design, and hands batches of samples to
:func:`~knee3d.experiments.sensitivity.solve.run_batch`. Each worker process receives the study
(nominal model, nominal solutions, warm starts) once, through a dask worker plugin that the
scheduler also replays on workers that join or restart later; tasks carry only sample indices and
parameter values. Each finished batch is appended to ``results.csv`` at once; a rerun resumes (see
``store``). A worker that dies mid-run loses only its running batch, which the scheduler
reschedules on a live worker; because every sample is solved from the same nominal state, the
rows do not depend on where or in which order they were computed.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ...errors import Knee3dError
from . import global_
from .model import ModelParameters
from .solve import (SOLVERS, NominalSolution, StudyContext, nominal_solution, register_study, run_batch,
                    unregister_study)
from .space import ParameterSpace
from .store import ResultStore, check_or_create, read_design, write_design


@dataclass(frozen=True)
class StudySpec:
    method: str  # morris | sobol
    task: str = "extension"
    angles_deg: tuple = (0.0, 30.0, 60.0, 90.0)
    samples: int = 10
    seed: int = 0
    levels: int = 4
    second_order: bool = False
    solver: str = "newton"

    def check(self, D: int):
        global_.check_design(self.method, D, self.samples, self.levels)
        if self.solver not in SOLVERS:
            raise Knee3dError(f"unknown solver {self.solver!r}; valid: {', '.join(SOLVERS)}")


def study_description(spec: StudySpec, space: ParameterSpace, model: ModelParameters) -> dict:
    d = asdict(spec)
    d["angles_deg"] = [float(a) for a in spec.angles_deg]
    d["space"] = space.canonical()
    d["model"] = model.digest()
    return d


def study_key(description: dict) -> str:
    return hashlib.sha256(json.dumps(description, sort_keys=True).encode()).hexdigest()


@dataclass
class StudyRun:
    folder: Path
    key: str
    spec: StudySpec
    space: ParameterSpace
    nominal: NominalSolution
    unit: np.ndarray  # (n, D) design in the unit cube
    x: np.ndarray  # (n, D) parameter variables
    rows: dict  # sample -> rows (one per angle)
    reused: int = 0
    computed: int = 0
    seconds: float = 0.0
    notes: list = field(default_factory=list)

    @property
    def n_samples(self) -> int:
        return len(self.unit)

    @property
    def failed_samples(self) -> list[int]:
        return sorted(s for s, rows in self.rows.items() if not all(r["converged"] is True for r in rows))

    def column(self, name: str) -> np.ndarray:
        """(n_samples, n_angles) of one sweep column (NaN for missing samples or failed angles)."""
        out = np.full((self.n_samples, len(self.nominal.angles_deg)), np.nan)
        for s, rows in self.rows.items():
            for i, r in enumerate(rows):
                v = r.get(name, np.nan)
                ok = r["converged"] is True
                out[s, i] = float(v) if ok and isinstance(v, (int, float)) else np.nan
        return out

    def outputs(self, specs) -> dict:
        return {o.name: o.evaluate(self.column(o.column)) for o in specs}


def _batches(todo, values, size):
    items = [(int(s), values[s]) for s in todo]
    return [items[k:k + size] for k in range(0, len(items), size)]


def run_study(model: ModelParameters, space: ParameterSpace, spec: StudySpec, folder, workers: int | None = None,
              scheduler: str | None = None, client=None, batch_size: int = 1, progress: bool = True,
              on_batch=None, nominal: NominalSolution | None = None, log=print) -> StudyRun:
    """Solve every sample of the study into ``folder`` (resuming what is there); ``on_batch(run)``
    is called after each batch is written (tests use it to interrupt or to end a worker)."""
    t0 = time.perf_counter()
    spec.check(space.dimension)
    if batch_size < 1:
        raise Knee3dError(f"--batch-size must be >= 1 (got {batch_size})")
    if workers is not None and scheduler is not None:
        raise Knee3dError("give --workers or --scheduler, not both")
    if workers is not None and workers < 1:
        raise Knee3dError(f"--workers must be >= 1 (got {workers})")
    folder = Path(folder)
    desc = study_description(spec, space, model)
    key = study_key(desc)
    resumed = check_or_create(folder, key, desc)
    if nominal is None:
        bar, cb = _bar(len(spec.angles_deg), "nominal sweep", "angle", progress)
        try:
            nominal = nominal_solution(model, spec.task, spec.angles_deg, progress=cb)
        finally:
            if bar is not None:
                bar.close()
    unit = global_.design(space, spec.method, spec.samples, spec.seed, spec.levels, spec.second_order)
    stored = read_design(folder, space.names) if resumed else None
    design_note = None
    if stored is not None and not np.array_equal(stored, unit):
        # the same seed gave another design (another SALib version?): the stored rows belong to the
        # stored design, so it is the one that is finished
        if stored.shape != unit.shape:
            raise Knee3dError(f"{folder / 'design.csv'} holds {len(stored)} samples, this study {len(unit)}; "
                              "use another --out folder")
        unit = stored
        design_note = "the design was read from design.csv (this SALib draws another one for the same seed)"
    x = space.x_from_unit(unit)
    values = [space.model_values(row) for row in x]
    if stored is None:
        write_design(folder, space.names, unit, x)
    store = ResultStore(folder, nominal.columns, len(spec.angles_deg))
    done = store.load()
    run = StudyRun(folder, key, spec, space, nominal, unit, x, dict(done), reused=len(done))
    if store.discarded:
        run.notes.append(f"dropped {store.discarded} incomplete sample(s) left by an interrupted run")
    if resumed:
        run.notes.append(f"resumed: {len(done)} of {len(unit)} samples already in {store.path}")
    if design_note:
        run.notes.append(design_note)
    todo = [s for s in range(len(unit)) if s not in done]
    ctx = StudyContext(key, model, nominal, spec.solver)
    bar, _ = _bar(len(unit), f"{spec.method} samples", "sample", progress, initial=len(done))

    def finished(rows):
        by = {}
        for r in rows:
            by.setdefault(int(r["sample"]), []).append(r)
        store.append(rows)
        run.rows.update(by)
        run.computed += len(by)
        if bar is not None:
            bar.update(len(by))
        if on_batch is not None:
            on_batch(run)

    try:
        batches = _batches(todo, values, batch_size)
        if not batches:
            pass
        elif workers is None and scheduler is None and client is None:
            register_study(ctx)
            try:
                for b in batches:
                    finished(run_batch(key, b))
            finally:
                unregister_study(key)
        else:
            _run_dask(ctx, batches, finished, workers, scheduler, client)
    finally:
        if bar is not None:
            bar.close()
        run.seconds = time.perf_counter() - t0
    return run


def _bar(total, desc, unit, enabled, initial=0):
    if not enabled:
        return None, None
    import sys
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None, None
    bar = tqdm(total=total, desc=desc, unit=unit, initial=initial, file=sys.stderr, leave=False, disable=None)
    return bar, bar.update


# ----------------------------------------------------------------------------------------------
# dask

try:  # the plugin base class, when distributed is there (it is a dependency)
    from distributed.diagnostics.plugin import WorkerPlugin as _WorkerPlugin
except ImportError:  # pragma: no cover
    _WorkerPlugin = object


class StudyPlugin(_WorkerPlugin):
    """Puts the study into each worker process once (and into workers that join later)."""

    def __init__(self, ctx: StudyContext):
        self.ctx = ctx

    def setup(self, worker):
        register_study(self.ctx)

    def teardown(self, worker):
        unregister_study(self.ctx.key)


def local_cluster(workers: int):
    """A local cluster for this run: worker processes, one thread each, on loopback, no dashboard.

    The worker processes are started with SIGINT ignored (a disposition they inherit), so that
    Ctrl-C in a terminal, which signals the whole process group, interrupts only this driver: it
    then closes the cluster itself instead of every worker dying with a traceback."""
    import logging
    import signal
    import threading

    from dask.distributed import LocalCluster
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                            dashboard_address=None, silence_logs=logging.ERROR)
    finally:
        if main:
            signal.signal(signal.SIGINT, old)


def _run_dask(ctx, batches, finished, workers, scheduler, client):
    from dask.distributed import Client, as_completed
    cluster = own_client = None
    try:
        if client is None:
            if scheduler is not None:
                own_client = client = Client(scheduler)
            else:
                cluster = local_cluster(workers)
                own_client = client = Client(cluster)
        name = f"knee3d-study-{ctx.key[:16]}"
        client.register_plugin(StudyPlugin(ctx), name=name)
        futures = [client.submit(run_batch, ctx.key, b, key=f"knee3d-{ctx.key[:16]}-{b[0][0]}", pure=False)
                   for b in batches]
        try:
            for fut in as_completed(futures):
                finished(fut.result())
        finally:
            client.cancel([f for f in futures if not f.done()])
            if cluster is None:  # a cluster that outlives the study: free the workers' copy of it
                client.unregister_worker_plugin(name)
    finally:
        if own_client is not None:
            own_client.close()
        if cluster is not None:
            cluster.close()
