"""The one-call Python API: load a knee, solve one task at one angle or over a sweep (degrees at this
edge), and get results whose values are named, with their units in the names, and the signs of the
CSV tables (``docs/api.md``).

* :func:`load_knee` (passive: bones, ligaments, tibiofemoral contact) and :func:`load_isometric_knee`
  (with muscles, the patella and its contact, the dynamometer pad);
* :func:`solve` ``(knee, task, flexion_deg, ...)``: ``task`` is ``"passive"`` (the unloaded path under
  the preload), a laxity test (``"anterior"``, ``"posterior"``, ``"varus"``, ``"valgus"``,
  ``"internal"``, ``"external"``, with its ``load``) or a maximum isometric task (``"extension"``,
  ``"flexion"``). One angle gives a :class:`TaskResult`, a sequence of angles a :class:`TaskSweep`;
* :func:`read_csv`: a table written by :meth:`TaskSweep.to_csv` (or the command line), typed.

Every input is checked before any solve (the task, the knee, the angles against the knee's range, the
loads against what any knee carries, ``knee3d.limits``). A result's values come from the same row
builders as the command line's tables (``knee3d.experiments.columns``), so the two agree by construction.
"""

from __future__ import annotations

import math
import numbers
import re
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from types import MappingProxyType
from typing import Callable, Mapping

import numpy as np

from .equilibrium import PassiveKnee, SolverOptions, TibialLoad
from .errors import Knee3dError
from .experiments.columns import isometric_columns, laxity_columns, state_columns
from .experiments.isometric import isometric_sweep
from .experiments.passive import LAXITY_TESTS, PassiveConditions, check_laxity_load, laxity, passive_path
from .experiments.validity import validity_summary
from .isometric import TASKS as ISOMETRIC_TASKS
from .isometric import IsometricKnee, IsometricTask
from .limits import check_flexion_deg
from .muscle_parameters import MuscleSet, load_muscle_set
from .outputs.tables import write_csv
from .parameters import KneeParameters, load_parameters
from .patellar_facets import PatellofemoralGeometry, load_patellofemoral

TASK_NAMES = ("passive", *LAXITY_TESTS, *ISOMETRIC_TASKS)


# ----------------------------------------------------------------------------------------------
# knees

def load_knee(params: str | Path | KneeParameters | None = None) -> PassiveKnee:
    """The passive knee (femur, tibia, ligament bundles, tibiofemoral contact) of a parameter file
    (``None``: the packaged, calibrated knee; a bare name such as ``"default-13"``: a packaged file) or of
    loaded :class:`~knee3d.parameters.KneeParameters`. Returns a :class:`~knee3d.equilibrium.PassiveKnee`."""
    return PassiveKnee(params if isinstance(params, KneeParameters) else load_parameters(params))


def load_isometric_knee(params: str | Path | KneeParameters | None = None,
                        muscles: str | Path | MuscleSet | None = None,
                        patellofemoral: str | Path | PatellofemoralGeometry | None = None,
                        pad_distance_m: float = 0.35) -> IsometricKnee:
    """The knee of the maximum isometric tasks: the passive knee plus the patella (rigid patellofemoral
    contact, patellar ligament, stabilizers), the 13 muscles and the dynamometer pad ``pad_distance_m``
    below the knee (0.1-0.6 m). Each file argument is a path, a loaded object, or ``None`` for the packaged
    one (as the command line's ``--params``, ``--muscles``, ``--patellofemoral``, ``--pad-distance``).
    Returns an :class:`~knee3d.isometric.IsometricKnee`."""
    p = params if isinstance(params, KneeParameters) else load_parameters(params)
    m = muscles if isinstance(muscles, MuscleSet) else load_muscle_set(muscles)
    pf = patellofemoral if isinstance(patellofemoral, PatellofemoralGeometry) else load_patellofemoral(patellofemoral)
    return IsometricKnee(p, m, pf, pad_distance_m=pad_distance_m)


# ----------------------------------------------------------------------------------------------
# results

def _named(row: Mapping, prefix: str, suffix: str, exclude=("total",)) -> Mapping:
    """{name: value} of the row's ``<prefix><name><suffix>`` columns (read-only, in column order)."""
    pat = re.compile(rf"^{re.escape(prefix)}(.+){re.escape(suffix)}$")
    out = {}
    for k, v in row.items():
        m = pat.match(k)
        if m and m.group(1) not in exclude and "_" not in m.group(1):
            out[m.group(1)] = float(v)
    return MappingProxyType(out)


@dataclass(frozen=True)
class TaskResult:
    """One solved angle of a task. ``converged``: the equations hold to tolerance; ``valid``: converged
    and no ``validity_reasons`` (short strings naming what left the model's range: a contact layer past
    half its thickness, a ligament strain past failure, a tibial pose or a load beyond the data, an agonist
    off its active range; ``docs/api.md``). ``row`` is the result's CSV row (column names with units, as
    the command line writes them); the properties name its values. ``result`` is the solver's own result
    (SI units, radians), ``unloaded`` the unloaded solve a laxity is measured from (else None)."""

    task: str
    flexion_deg: float
    converged: bool
    valid: bool
    validity_reasons: tuple
    status: str
    message: str
    row: Mapping = field(repr=False)
    result: object = field(repr=False)
    unloaded: object = field(default=None, repr=False)

    # --- scalars ----------------------------------------------------------------------------
    def _get(self, key: str) -> float:
        return float(self.row.get(key, math.nan))

    @property
    def torque_Nm(self) -> float:
        """Isometric tasks: the dynamometer torque in the task's direction (N m, positive = the task's
        sense, after the gravity correction); NaN for passive tasks."""
        return self._get("torque_Nm")

    @property
    def pad_force_N(self) -> float:
        """Isometric tasks: the pad's push against the contraction (N, positive in both tasks, as the
        CSV's ``pad_force_N``); NaN for passive tasks."""
        return self._get("pad_force_N")

    @property
    def flexion_moment_Nm(self) -> float:
        """Passive tasks: the generalized force on the flexion coordinate, minus the moment the rig applies
        to hold the angle (N m, positive = toward flexion); NaN for isometric tasks."""
        return self._get("flexion_moment_Nm")

    @property
    def patellar_ligament_N(self) -> float:
        """Isometric tasks: the patellar-ligament tension (N); NaN for passive tasks."""
        return self._get("patellar_ligament_N")

    @property
    def quadriceps_N(self) -> float:
        """Isometric tasks: the summed tendon force of the four quadriceps heads (N)."""
        return self._get("quadriceps_N")

    def _laxity(self, unit: str) -> float:
        if self.task not in LAXITY_TESTS:
            raise Knee3dError(f"task {self.task!r} is not a laxity test: it has no displacement")
        have = LAXITY_TESTS[self.task].displacement_unit
        if have != unit:
            raise Knee3dError(f"the {self.task} laxity is in {have}: use displacement_{have}")
        return self._get("displacement")

    @property
    def displacement_mm(self) -> float:
        """Drawer tests (anterior, posterior): the tibial origin's translation along the floating axis from
        the unloaded pose at the same angle, positive along the load (mm)."""
        return self._laxity("mm")

    @property
    def displacement_deg(self) -> float:
        """Rotation tests (varus, valgus, internal, external): the change of adduction or internal rotation
        from the unloaded pose at the same angle, positive along the load (deg)."""
        return self._laxity("deg")

    # --- named mappings (read-only, keyed by bundle, compartment, facet or muscle name) ---------
    @property
    def ligament_forces_N(self) -> Mapping:
        """{bundle: tension (N)} of the 12 (or 13) ligament bundles."""
        return _named(self.row, "lig_", "_N")

    @property
    def ligament_strains(self) -> Mapping:
        """{bundle: strain (dimensionless, (L - L0)/L0)}."""
        return _named(self.row, "lig_", "_strain")

    @property
    def contact_forces_N(self) -> Mapping:
        """{"medial", "lateral": tibiofemoral contact force (N)}."""
        return _named(self.row, "tf_", "_N")

    @property
    def contact_depth_ratios(self) -> Mapping:
        """{"medial", "lateral": cartilage layer overlap / layer thickness (0.5 is the validity limit)}."""
        return _named(self.row, "tf_", "_depth_ratio")

    @property
    def patellofemoral_forces_N(self) -> Mapping:
        """Isometric tasks: {"medial", "lateral": patellofemoral facet force (N)} (empty for passive tasks)."""
        return _named(self.row, "pf_", "_N")

    @property
    def stabilizer_forces_N(self) -> Mapping:
        """Isometric tasks: {"mPFL", "lPFL": patellar stabilizer tension (N)}."""
        return _named(self.row, "pfl_", "_N")

    @property
    def muscle_forces_N(self) -> Mapping:
        """Isometric tasks: {muscle: tendon force (N)}, OpenSim's names (e.g. "VLAT"); empty for passive tasks."""
        return _named(self.row, "mus_", "_N")

    @property
    def muscle_activations(self) -> Mapping:
        """Isometric tasks: {muscle: activation (0-1)}."""
        return _named(self.row, "mus_", "_activation")

    @property
    def muscle_lengths_mm(self) -> Mapping:
        """Isometric tasks: {muscle: musculotendon length (mm)}."""
        return _named(self.row, "mus_", "_length_mm")

    @property
    def muscle_flexion_moment_arms_mm(self) -> Mapping:
        """Isometric tasks: {muscle: flexion moment arm -dL/dphi (mm), positive = flexor}, the derivative of
        the path length with respect to the tibial flexion coordinate with the patella held. It is 0 for
        the quadriceps (RF, VMED, VINT, VLAT): they insert on the patella, so their length does not depend
        on the tibial flexion with the patella's pose fixed; their moment reaches the tibia through the
        patellar ligament (``patellar_ligament_N``)."""
        return _named(self.row, "mus_", "_flexion_moment_arm_mm")

    @property
    def tibia_pose(self) -> Mapping:
        """{"tibia_ap_mm", "tibia_pd_mm", "tibia_ml_mm", "tibia_adduction_deg", "tibia_internal_rotation_deg"}:
        the tibial origin on the flexed clinical axes (anterior, proximal, lateral +) and its angles."""
        keys = ("tibia_ap_mm", "tibia_pd_mm", "tibia_ml_mm", "tibia_adduction_deg", "tibia_internal_rotation_deg")
        return MappingProxyType({k: float(self.row[k]) for k in keys if k in self.row})

    def to_dict(self) -> dict:
        """The CSV row (a new dict)."""
        return dict(self.row)


@dataclass(frozen=True)
class TaskSweep:
    """A task solved at several angles: ``results[i]`` belongs to ``flexion_deg[i]``."""

    task: str
    flexion_deg: tuple
    results: tuple = field(repr=False)

    def __len__(self) -> int:
        return len(self.results)

    def __iter__(self):
        return iter(self.results)

    def __getitem__(self, i) -> TaskResult:
        return self.results[i]

    @property
    def converged(self) -> bool:
        """Every angle converged."""
        return all(r.converged for r in self.results)

    @property
    def valid(self) -> bool:
        """Every angle converged with no validity reason."""
        return all(r.valid for r in self.results)

    def rows(self) -> list:
        """The CSV rows, one dict per angle (new dicts)."""
        return [r.to_dict() for r in self.results]

    def validity_summary(self) -> list:
        """One line per kind of validity reason with the angles (deg) it occurs at (what the command line
        prints as warnings)."""
        return validity_summary(self.rows())

    def to_dataframe(self):
        """The rows as a ``pandas.DataFrame`` (one row per angle, the CSV's columns)."""
        import pandas as pd
        return pd.DataFrame(self.rows())

    def to_csv(self, path: str | Path, overwrite: bool = False) -> Path:
        """Write the rows to the CSV file ``path`` (the command line's format: 9 significant digits,
        ``true``/``false``); an existing file is refused unless ``overwrite``. Returns the path."""
        path = Path(path)
        if path.is_dir():
            raise Knee3dError(f"{path}: is a folder; name the CSV file to write")
        if path.exists() and not overwrite:
            raise Knee3dError(f"{path}: exists; pass overwrite=True to replace it")
        return write_csv(self.rows(), path)


def _cell(text: str):
    if text in ("true", "false"):
        return text == "true"
    try:
        return float(text)
    except ValueError:
        return text


def read_csv(path: str | Path) -> list:
    """The rows of a CSV table written by :meth:`TaskSweep.to_csv` or the command line, one dict per row:
    ``true``/``false`` as bools, numbers (and ``nan``) as floats, the rest as text. Equal to the rows
    written, to the 9 significant digits of the file."""
    import csv
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            return [{k: _cell(v) for k, v in r.items()} for r in csv.DictReader(fh)]
    except OSError as exc:
        raise Knee3dError(f"{path}: cannot read ({exc.strerror})") from None


# ----------------------------------------------------------------------------------------------
# solving

def _plain(v):
    """A table cell as a plain Python value (bool, int, float, str), as :func:`read_csv` gives it back."""
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, Enum):
        return v.value
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


def _result(task, angle, row, result, unloaded=None) -> TaskResult:
    row = {k: _plain(v) for k, v in row.items()}
    converged = bool(row["converged"])
    return TaskResult(task, float(angle), converged, bool(converged and result.valid),
                      tuple(result.validity_reasons), _plain(result.status), str(result.message),
                      MappingProxyType(row), result, unloaded)


def solve(knee: PassiveKnee | IsometricKnee, task: str, flexion_deg, *, load: float | TibialLoad | None = None,
          preload_N: float = 20.0, gravity: bool = False, cocontraction: float = 0.0,
          options: SolverOptions = SolverOptions(), progress: Callable | None = None) -> TaskResult | TaskSweep:
    """Solve ``task`` at ``flexion_deg`` (deg: one angle, or a sequence of them for a sweep).

    * ``"passive"``: the passive knee under the compressive ``preload_N`` (and ``load``, a
      :class:`~knee3d.equilibrium.TibialLoad` added to it, if given), muscles inactive, by continuation
      from full extension; 0-120 deg.
    * a laxity test (``"anterior"``, ``"posterior"``, ``"varus"``, ``"valgus"``, ``"internal"``,
      ``"external"``): ``load`` is the magnitude (N for the drawers, N m for the rotations; its direction
      comes from the test), applied on top of the preload; the displacement is measured from the passive
      pose at the same angle; 0-120 deg.
    * ``"extension"``, ``"flexion"``: maximum isometric extension or flexion (agonists fully activated,
      antagonists at ``cocontraction``), on an :func:`load_isometric_knee` knee; 0-100 deg, swept by
      continuation from 45 deg as the command line's ``sweep``.

    ``gravity``: gravity on the shank in the passive tasks (the isometric tasks always have it, seated).
    A passive task on an isometric knee uses its passive knee. ``progress``: called with 1 after each angle.
    Everything is checked before any solve; a :class:`~knee3d.errors.Knee3dError` names what is wrong.
    Returns a :class:`TaskResult` for one angle, a :class:`TaskSweep` for a sequence.
    """
    if task not in TASK_NAMES:
        raise Knee3dError(f"unknown task {task!r}; valid tasks: {', '.join(TASK_NAMES)}")
    if isinstance(flexion_deg, (str, bytes)):
        raise Knee3dError(f"flexion_deg must be a number or a sequence of numbers (deg), got {flexion_deg!r}")
    single = isinstance(flexion_deg, numbers.Real) or (isinstance(flexion_deg, np.ndarray) and flexion_deg.ndim == 0)
    isometric = task in ISOMETRIC_TASKS
    if isometric:
        if not isinstance(knee, IsometricKnee):
            raise Knee3dError(f"task {task!r} needs a knee with muscles: knee3d.load_isometric_knee()")
        if load is not None:
            raise Knee3dError(f"task {task!r} takes no external load (the muscles load the knee); got load={load!r}")
        angles = check_flexion_deg(flexion_deg, "isometric")
        it = IsometricTask(task, cocontraction)
    else:
        if isinstance(knee, IsometricKnee):
            knee = knee.passive
        if not isinstance(knee, PassiveKnee):
            raise Knee3dError(f"knee must be a PassiveKnee or IsometricKnee (knee3d.load_knee()), got "
                              f"{type(knee).__name__}")
        angles = check_flexion_deg(flexion_deg, "passive")
        conditions = PassiveConditions(preload_N=preload_N, gravity=bool(gravity))
        if task == "passive":
            if load is not None and not isinstance(load, TibialLoad):
                raise Knee3dError(f"the passive task's load must be a knee3d.TibialLoad (or None), got {load!r}")
            extra = TibialLoad() if load is None else load
            conditions.base_load() + extra  # the total load, checked (TibialLoad refuses one beyond any knee)
        else:
            if load is None or isinstance(load, TibialLoad):
                raise Knee3dError(f"the {task} laxity test needs load=<magnitude in "
                                  f"{LAXITY_TESTS[task].load_unit}>, got {load!r}")
            load = check_laxity_load(task, load)
    if isometric:
        sweep = isometric_sweep(knee, it, angles, options=options, progress=progress)
        results = [_result(task, a, isometric_columns(knee, r), r) for a, r in zip(angles, sweep.results)]
    elif task == "passive":
        sweep = passive_path(knee, angles, conditions, options, progress, load=extra)
        results = [_result(task, a, state_columns(knee, r), r) for a, r in zip(angles, sweep.results)]
    else:
        lax = laxity(knee, task, load, angles, conditions, options, progress)
        results = [_result(task, a, laxity_columns(knee, a, lax.load, d, r, u), r, u)
                   for a, d, r, u in zip(angles, lax.displacement, lax.loaded, lax.unloaded)]
    if single:
        return results[0]
    return TaskSweep(task, tuple(float(a) for a in angles), tuple(results))
