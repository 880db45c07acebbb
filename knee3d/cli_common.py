"""The command line's shared vocabulary, below every command module (``cli``, ``cli_view``,
``cli_sensitivity`` import it; it imports none of them).

* exit codes: :data:`EXIT_OK` 0 success; :data:`EXIT_ERROR` 1 input that parses but is refused (a
  bad or missing file, an angle or load out of range, an output that exists), with one line on
  stderr; :data:`EXIT_USAGE` 2 a command line that does not parse (unknown option, missing value,
  invalid choice: :class:`Parser`); :data:`EXIT_NOT_CONVERGED` 3 the command finished but some angle
  (sample, fit) did not converge; :data:`EXIT_INTERRUPTED` 130 Ctrl-C;
* flexion angles: :func:`parse_angles` (``start:stop[:step]``, a list or one angle), the ``--flexion``
  option of every command (:func:`add_flexion`, with its old spellings as deprecated aliases) and the
  check of a command's range (:func:`flexion_angles`);
* checks before any work: output folders and files (:func:`check_out_folder`,
  :func:`check_out_file`), input files (:func:`load_input`), numeric options (:func:`check_number`);
* how a command reports its work (:class:`Reporter`: progress bars on a terminal, one line per phase
  off one, nothing with ``--quiet``; the note that numba is compiling the kernels on a cold cache);
* the options that several sub-commands share, each defined once (:class:`Option`), and the groups
  of them (:func:`add_passive_options`, :func:`add_isometric_options`, :func:`add_run_options`);
* the knees the options describe (:func:`passive_conditions`, :func:`passive_knee`,
  :func:`isometric_knee`).

Everything here is cheap to import: the model is imported inside the functions that build knees.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import Knee3dError

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_NOT_CONVERGED = 3
EXIT_INTERRUPTED = 130


# ----------------------------------------------------------------------------------------------
# the parser

class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line on stderr (exit status 2): the message,
    naming the option, and where the help is; argparse's default prints the whole usage first."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# A value that starts with '-' and a digit (``-10:30:10``, ``-5``) is a number, not an option: argparse
# only knows plain negative numbers (``-10``), so ``--flexion -10:30:10`` would be "expected one
# argument". Joined to its option (``--flexion=-10:30:10``), argparse reads it as the option's value.
_NEGATIVE_VALUE = re.compile(r"^-\.?\d")


def attach_negative_values(argv: list[str]) -> list[str]:
    """``argv`` with every value that starts with a minus sign and a digit joined to the long option
    before it (``["--flexion", "-10:30:10"]`` -> ``["--flexion=-10:30:10"]``)."""
    out: list[str] = []
    for tok in argv:
        prev = out[-1] if out else ""
        if _NEGATIVE_VALUE.match(tok) and prev.startswith("--") and "=" not in prev and prev != "--":
            out[-1] = f"{prev}={tok}"
        else:
            out.append(tok)
    return out


# ----------------------------------------------------------------------------------------------
# flexion angles

ANGLE_STEP_DEG = 5.0  # the step of a range given as start:stop
ANGLES_HELP = ("start:stop[:step] (step default 5 deg; stop always included, the last step shorter when the step "
               "does not divide the range), a list 0,30,60 or one angle")


def parse_angles(text: str, option: str = "--flexion") -> np.ndarray:
    """Flexion angles, deg, of ``start:stop[:step]`` (step :data:`ANGLE_STEP_DEG` if omitted; ``stop``
    always included, so the last step is shorter when ``step`` does not divide the range: ``0:90:7`` is
    0, 7, ..., 84, 90), a comma list (``0,30,60``) or one angle; ``option`` names the option in errors."""
    text = str(text).strip()
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) == 2:
                parts.append(ANGLE_STEP_DEG)
            if len(parts) != 3:
                raise ValueError
            start, stop, step = parts
            if not np.all(np.isfinite(parts)):
                raise ValueError
            if step <= 0 or stop < start:
                raise Knee3dError(f"{option} {text}: a range start:stop:step needs start <= stop and a step > 0")
            n = int(np.floor((stop - start) / step + 1e-9))
            angles = start + step * np.arange(n + 1)
            if abs(stop - angles[-1]) <= 1e-9 * max(1.0, abs(stop)):
                angles[-1] = stop  # the rounding of start + n step
            else:
                angles = np.append(angles, stop)
            return angles
        angles = np.array([float(p) for p in text.split(",") if p.strip()])
        if angles.size == 0 or not np.all(np.isfinite(angles)):
            raise ValueError
        return angles
    except ValueError:
        raise Knee3dError(f"cannot read angles {text!r} of {option}: use start:stop[:step] (e.g. 0:90:15), a list "
                          "0,30,60 or one angle, in deg") from None


def describe_angles(angles) -> str:
    """A short text of flexion angles (deg): ``"30 deg"``, ``"0-90 deg, step 5 (19 angles)"``,
    ``"0-90 deg, step 7, last step 6 (15 angles)"`` or ``"0, 30, 60 deg"``."""
    a = np.asarray(angles, float)
    if a.size == 1:
        return f"{a[0]:g} deg"
    d = np.diff(a)
    span = f"{a[0]:g}-{a[-1]:g} deg"
    if a.size >= 3 and d[0] > 0 and np.allclose(d, d[0]):
        return f"{span}, step {d[0]:g} ({a.size} angles)"
    if a.size >= 4 and d[0] > 0 and np.allclose(d[:-1], d[0]) and 0 < d[-1] < d[0]:  # a range's shorter last step
        return f"{span}, step {d[0]:g}, last step {d[-1]:g} ({a.size} angles)"
    if a.size <= 6:
        return ", ".join(f"{x:g}" for x in a) + " deg"
    return f"{a.size} angles from {a[0]:g} to {a[-1]:g} deg"


class _Flexion(argparse.Action):
    """Stores the angle text under ``flexion`` and remembers the spelling used; an alias prints a
    one-line deprecation note; two different spellings on one command line are a usage error."""

    def __init__(self, option_strings, dest, canonical=None, **kwargs):
        super().__init__(option_strings, dest, **kwargs)
        self.canonical = canonical

    def __call__(self, parser, namespace, values, option_string=None):
        used = getattr(namespace, "flexion_option", None)
        if used is not None and used != option_string:
            parser.error(f"argument {option_string}: the angles are given twice (also as {used}); give them "
                         f"once, as --flexion")
        if self.canonical is not None:
            print(f"knee3d: note: {option_string} is deprecated and will be removed in the next release; "
                  f"use {self.canonical} (same meaning)", file=sys.stderr)
        namespace.flexion = values
        namespace.flexion_option = option_string


# Why --flexion and not --angles: it names the quantity (the knee's flexion angle, the flexion_deg
# column of every table), and a laxity test measures other angles (rotations, deg) at each flexion.
FLEXION_WHY = "--flexion names the knee flexion angle (the flexion_deg column); --angles is its old name"


def flexion_limits(model: str) -> tuple[float, float, str]:
    """(lowest, highest flexion in deg, what covers them) of a command's ``model``: ``"passive"`` (the
    passive path and laxity solves, 0-120 deg) or ``"isometric"`` (the sweeps, 0-100 deg, the fitted
    patellar track)."""
    from .experiments.passive import MAX_FLEXION_DEG, MIN_FLEXION_DEG
    if model == "passive":
        return MIN_FLEXION_DEG, MAX_FLEXION_DEG, "passive and laxity solves"
    from .experiments.isometric import MAX_FLEXION_DEG as ISOMETRIC_MAX_DEG
    return MIN_FLEXION_DEG, ISOMETRIC_MAX_DEG, "isometric sweeps"


def add_flexion(parser, default: str, model: str, what: str = "flexion angles, deg", aliases=("--angles",)):
    """``--flexion``: the flexion angles of a command on ``model`` (:func:`flexion_limits`), as text
    (:func:`parse_angles`; checked by :func:`flexion_angles` when the command runs), with ``aliases``
    (hidden, deprecated spellings)."""
    low, high, _ = flexion_limits(model)
    parser.set_defaults(flexion=default, flexion_option=None)
    parser.add_argument("--flexion", action=_Flexion, default=default, metavar="ANGLES",
                        help=f"{what}, within {low:g}-{high:g}: {ANGLES_HELP} (default %(default)s). {FLEXION_WHY}")
    for alias in aliases:
        parser.add_argument(alias, action=_Flexion, canonical="--flexion", dest="flexion", default=default,
                            help=argparse.SUPPRESS)


def flexion_angles(args, model: str) -> np.ndarray:
    """The angles of ``args.flexion`` (deg), refused unless within the range the command's ``model``
    covers (:func:`flexion_limits`)."""
    low, high, covers = flexion_limits(model)
    option = getattr(args, "flexion_option", None) or "--flexion"
    angles = parse_angles(args.flexion, option)
    bad = angles[(angles < low) | (angles > high)]
    if bad.size:
        worst = bad.max() if bad.max() > high else bad.min()
        raise Knee3dError(f"{option} {args.flexion}: {worst:g} deg is outside the model's range: {covers} cover "
                          f"{low:g}-{high:g} deg of flexion")
    return angles


def passive_range(args) -> np.ndarray:
    """``--flexion`` of a passive-knee command (passive path, laxity), deg, within its 0-120 deg."""
    return flexion_angles(args, "passive")


def isometric_range(args) -> np.ndarray:
    """``--flexion`` of an isometric command, deg, within the 0-100 deg of the fitted patellar track."""
    return flexion_angles(args, "isometric")


# ----------------------------------------------------------------------------------------------
# checks before any work

def check_number(option: str, value, low=None, high=None, low_open=False, integer=False):
    """``value`` of ``option``, refused unless finite and within [``low``, ``high``] (``low_open``:
    above ``low``); returns it."""
    if value is None:
        return value
    ok = np.isfinite(value) and (low is None or (value > low if low_open else value >= low)) \
        and (high is None or value <= high)
    if not ok:
        lo = "" if low is None else (f"> {low:g}" if low_open else f">= {low:g}")
        hi = "" if high is None else f"<= {high:g}"
        need = " and ".join(t for t in (lo, hi) if t) or "finite"
        kind = "an integer " if integer else ""
        raise Knee3dError(f"{option} must be {kind}{need}, got {value:g}")
    return value


def load_input(option: str, path, loader, *args, **kwargs):
    """``loader(path, ...)``, its error prefixed by ``option``: every input file is read (and
    validated) before the command solves anything."""
    try:
        return loader(path, *args, **kwargs)
    except Knee3dError as exc:
        raise type(exc)(f"{option}: {exc}") from None


def _check_writable(option: str, target: Path, folder: Path) -> None:
    """The nearest existing ancestor of ``folder`` must be a folder we may write in."""
    p = folder.absolute()
    while not p.exists():
        p = p.parent
    if not p.is_dir():
        raise Knee3dError(f"{option} {target}: {p} is a file, not a folder")
    if not os.access(p, os.W_OK | os.X_OK):
        raise Knee3dError(f"{option} {target}: cannot write in {p} (permission denied)")


def check_out_folder(option: str, path, names, force: bool = False) -> Path:
    """The output folder ``path`` of a command that writes the files ``names`` there: refused if it is
    a file, if one of the files is a folder, or if one exists and ``force`` is off. Returns the folder
    (created later, by the command, once its inputs are read)."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise Knee3dError(f"{option} {out}: is a file; name a folder (it receives {', '.join(names)})")
    folders = [n for n in names if (out / n).is_dir()]
    if folders:
        raise Knee3dError(f"{option} {out}: {out / folders[0]} is a folder where a file will be written")
    there = [n for n in names if (out / n).exists()]
    if there and not force:
        raise Knee3dError(f"{option} {out}: {', '.join(there)} already there; pass --force to overwrite, or choose "
                          f"another {option}")
    _check_writable(option, out, out)
    return out


def check_out_file(option: str, path, suffixes=(), force: bool = False) -> Path:
    """The output file ``path`` (and its companions ``path.with_suffix(s)`` for ``s`` in ``suffixes``):
    refused if it names a folder or if one of them exists and ``force`` is off. Returns the path."""
    out = Path(path)
    if out.is_dir() or str(path).endswith(("/", os.sep)):
        raise Knee3dError(f"{option} {path}: is a folder; name the file to write")
    files = [out] + [out.with_suffix(s) for s in suffixes]
    folders = [f for f in files[1:] if f.is_dir()]
    if folders:
        raise Knee3dError(f"{option} {out}: {folders[0]} is a folder where a file will be written")
    there = [str(f) for f in files if f.exists()]
    if there and not force:
        raise Knee3dError(f"{option} {out}: {', '.join(there)} already there; pass --force to overwrite, or choose "
                          f"another {option}")
    _check_writable(option, out, out.parent)
    return out


def make_folder(option: str, folder: Path) -> Path:
    """Create ``folder`` (after the checks), its failure one line naming ``option``."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise Knee3dError(f"{option} {folder}: cannot create the folder ({exc.strerror})") from None
    return folder


# ----------------------------------------------------------------------------------------------
# reporting progress

# The kernel modules whose numba cache tells whether a command compiles on its first solve: the
# passive knee's element kernels, and in addition the muscles' and the patellofemoral joint's.
PASSIVE_KERNELS = ("elements", "contact", "ligaments", "kinematics")
ISOMETRIC_KERNELS = PASSIVE_KERNELS + ("hill", "patellofemoral", "trochlea")
COMPILING = "compiling numerical kernels (first run only, 1-3 min)"


def _numba_cache_dirs(package: Path) -> list[Path]:
    """Where numba keeps the cache of the modules in ``package``, in its own order of preference: the
    NUMBA_CACHE_DIR folder if set, else the package's __pycache__ and the user-wide numba cache."""
    sub = f"{package.name}_{hashlib.sha1(str(package).encode()).hexdigest()}"  # numba's sub-folder name
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        return [Path(env) / sub]
    dirs = [package / "__pycache__"]
    try:
        from numba.misc.appdirs import AppDirs
        dirs.append(Path(AppDirs(appname="numba", appauthor=False).user_cache_dir) / sub)
    except ImportError:  # pragma: no cover
        pass
    return dirs


def kernels_cached(modules, package: Path | None = None) -> bool:
    """Has numba cached a compiled kernel (an index ``<module>.<function>-<line>.pyXY.nbi``) of every
    module in ``modules`` for this Python? A module missing from every cache folder compiles on its
    first call."""
    package = Path(__file__).parent if package is None else package
    tag = f"py{sys.version_info.major}{sys.version_info.minor}.nbi"
    dirs = [d for d in _numba_cache_dirs(package) if d.is_dir()]
    return all(any(next(d.glob(f"{m}.*.{tag}"), None) is not None for d in dirs) for m in modules)


class Reporter:
    """How a command reports its work on stderr: a progress bar per phase on a terminal, one line when
    a phase starts and one when it ends otherwise (logs, CI), nothing with ``quiet`` (errors, warnings
    and the final summary only); :meth:`info` lines (what was written) are dropped when ``quiet``."""

    def __init__(self, command: str, quiet: bool = False, stream=None):
        self.command = command
        self.quiet = quiet
        self.stream = sys.stderr if stream is None else stream
        self.compile_noted = False

    @property
    def terminal(self) -> bool:
        isatty = getattr(self.stream, "isatty", None)
        return bool(isatty and isatty())

    def info(self, text: str) -> None:
        """A line of stdout that ``--quiet`` drops (what was written, what a study will do)."""
        if not self.quiet:
            print(text)

    def note(self, text: str) -> None:
        """A line on stderr that ``--quiet`` drops."""
        if not self.quiet:
            print(f"{self.command}: {text}", file=self.stream, flush=True)

    def kernels(self, modules=PASSIVE_KERNELS) -> None:
        """Before the first numerically heavy call: say once that numba compiles, if its cache of
        ``modules`` is cold."""
        if not self.quiet and not self.compile_noted and not kernels_cached(modules):
            self.note(COMPILING)
            self.compile_noted = True

    @contextmanager
    def phase(self, desc: str, total: int | None = None, unit: str | None = None, bar: bool = True):
        """A phase of ``total`` steps (``None``: open-ended, one tick per call of the callback, each one
        ``unit``, default "evaluation"); yields the callback to pass as ``progress=`` (``cb(n)``
        advances by ``n``), or None. ``bar=False``: the phase draws its own bar on a terminal (only the
        start and end lines are ours)."""
        unit = unit or ("angle" if total else "evaluation")
        if self.quiet:
            yield None
            return
        if self.terminal:
            if not bar:
                yield None
                return
            from tqdm import tqdm
            b = tqdm(total=total, desc=desc, unit=unit, file=self.stream, leave=False)
            try:
                yield b.update if total else (lambda n=1: b.update(1))
            finally:
                b.close()
            return
        count = [0]

        def tick(n=1):
            count[0] += n if total else 1

        self.note(f"{desc} ...")
        t0 = time.perf_counter()
        yield tick
        n = count[0]
        steps = f", {n} {unit}{'' if n == 1 else 's'}" if total is None and n else ""
        self.note(f"{desc} done in {time.perf_counter() - t0:.1f} s{steps}")


# ----------------------------------------------------------------------------------------------
# options shared by sub-commands

@dataclass(frozen=True)
class Option:
    """One command-line option: its flag and ``argparse.add_argument`` keywords, defined once.
    ``add(parser, help=...)`` adds it, with a command's own wording of the help where it differs."""

    flag: str
    kwargs: dict = field(default_factory=dict)

    def add(self, parser, **overrides):
        return parser.add_argument(self.flag, **{**self.kwargs, **overrides})


def _option(flag, **kwargs) -> Option:
    return Option(flag, kwargs)


PARAMS = _option("--params", default=None, metavar="TOML",
                 help="knee parameter TOML file (default: the packaged calibrated knee)")
PRELOAD = _option("--preload", type=float, default=20.0, metavar="N",
                  help="compressive preload along the tibia, N (default %(default)s)")
GRAVITY = _option("--gravity", action="store_true",
                  help="gravity on the shank (seated posture); off by default")
MUSCLES = _option("--muscles", default=None, metavar="TOML", help="muscle TOML file (default: the packaged muscles)")
PATELLOFEMORAL = _option("--patellofemoral", default=None, metavar="TOML",
                         help="patellofemoral TOML file (default: the packaged patellofemoral geometry)")
PAD_DISTANCE = _option("--pad-distance", type=float, default=0.35, metavar="M",
                       help="distance of the pad below the knee, m (default %(default)s)")
COCONTRACTION = _option("--cocontraction", type=float, default=0.0, metavar="A",
                        help="antagonist activation in [0, 1] (default %(default)s; never below the muscle file's "
                             "minimum_activation, 0.01 for the packaged muscles)")
TORQUE_TARGETS = _option("--targets", default=None, metavar="CSV",
                         help="torque targets CSV (default: the packaged human data)")


def add_out(parser, help: str, default: str | None = None):
    """``--out``: required unless the command has a ``default``; ``help`` says what is written there."""
    if default is None:
        return parser.add_argument("--out", required=True, metavar="PATH", help=help)
    return parser.add_argument("--out", default=default, metavar="PATH", help=f"{help} (default %(default)s)")


def add_run_options(parser, force: bool = True) -> None:
    """``--quiet`` (every command) and ``--force`` (commands that write files)."""
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress, only errors, warnings and the final summary line")
    if force:
        parser.add_argument("--force", action="store_true",
                            help="overwrite output files that exist (refused otherwise)")


def add_task(parser, **kwargs):
    """``--task``: an isometric task (required unless a ``default`` is given)."""
    from .isometric import TASKS
    if "default" not in kwargs:
        kwargs["required"] = True
        help = "isometric task: maximum voluntary extension or flexion (required)"
    else:
        help = "isometric task: maximum voluntary extension or flexion (default %(default)s)"
    return parser.add_argument("--task", choices=list(TASKS), help=help, **kwargs)


def add_passive_options(parser) -> None:
    """The knee file and the passive conditions: ``--params``, ``--preload``, ``--gravity``."""
    PARAMS.add(parser)
    PRELOAD.add(parser)
    GRAVITY.add(parser)


def add_isometric_options(parser, muscles_default: str = "the packaged muscles", pad: bool = True) -> None:
    """The files and pad of an isometric knee: ``--params``, ``--muscles``, ``--patellofemoral``,
    ``--pad-distance`` (unless ``pad`` is off: a command that always uses the packaged pad distance)
    (:func:`isometric_knee`)."""
    PARAMS.add(parser)
    MUSCLES.add(parser, help=f"muscle TOML file (default: {muscles_default})")
    PATELLOFEMORAL.add(parser)
    if pad:
        PAD_DISTANCE.add(parser)


# ----------------------------------------------------------------------------------------------
# the knees the options describe

def passive_conditions(args):
    """``PassiveConditions`` of ``--preload`` and ``--gravity``."""
    from .experiments.passive import PassiveConditions
    check_number("--preload", args.preload, low=0.0)
    return PassiveConditions(preload_N=args.preload, gravity=args.gravity)


def passive_knee(args):
    """The ``PassiveKnee`` of ``--params``."""
    from .equilibrium import PassiveKnee
    from .parameters import load_parameters
    return PassiveKnee(load_input("--params", args.params, load_parameters))


def isometric_inputs(args):
    """(parameters, muscle set, patellofemoral geometry) of ``--params``, ``--muscles`` and
    ``--patellofemoral``, read and validated; ``--pad-distance`` and ``--cocontraction`` checked."""
    from .muscle_parameters import load_muscle_set
    from .parameters import load_parameters
    from .patellofemoral import load_patellofemoral
    check_number("--pad-distance", getattr(args, "pad_distance", None), low=0.0, low_open=True)
    check_number("--cocontraction", getattr(args, "cocontraction", 0.0), low=0.0, high=1.0)
    return (load_input("--params", args.params, load_parameters),
            load_input("--muscles", args.muscles, load_muscle_set),
            load_input("--patellofemoral", args.patellofemoral, load_patellofemoral))


def isometric_knee(args, inputs=None):
    """The ``IsometricKnee`` of :func:`add_isometric_options`' options (``inputs``: those of
    :func:`isometric_inputs`, read already)."""
    from .isometric import IsometricKnee
    params, muscles, pf = isometric_inputs(args) if inputs is None else inputs
    return IsometricKnee(params, muscles, pf, pad_distance_m=args.pad_distance)
