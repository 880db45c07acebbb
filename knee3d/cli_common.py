"""The command line's shared vocabulary, below every command module (``cli``, ``cli_view``,
``cli_sensitivity`` import it; it imports none of them).

* exit codes: :data:`EXIT_OK` 0 success; :data:`EXIT_ERROR` 1 a knee3d error (bad parameter file,
  angle out of range, ...), with the message on stderr; :data:`EXIT_NOT_CONVERGED` 3 the command
  finished but some angle (sample, fit) did not converge; :data:`EXIT_INTERRUPTED` 130 Ctrl-C during a
  resumable study;
* :func:`parse_angles` (``start:stop:step`` or a list) and the progress bars (:func:`progress`,
  :func:`counter`);
* the options that several sub-commands share, each defined once (:class:`Option`: name, type,
  default and help; a command that words its help differently passes ``help=``), and the groups of
  them (:func:`add_passive_options`, :func:`add_isometric_options`);
* the knees the options describe (:func:`passive_conditions`, :func:`passive_knee`,
  :func:`isometric_knee`).

Everything here is cheap to import: the model is imported inside the functions that build knees.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from .errors import Knee3dError

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_NOT_CONVERGED = 3
EXIT_INTERRUPTED = 130


# ----------------------------------------------------------------------------------------------
# angles and progress

def parse_angles(text: str) -> np.ndarray:
    """``start:stop:step`` (inclusive of stop) or a comma list, in degrees."""
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) == 2:
                parts.append(5.0)
            if len(parts) != 3:
                raise ValueError
            start, stop, step = parts
            if step <= 0 or stop < start:
                raise Knee3dError(f"angle range {text!r}: need start <= stop and a positive step")
            n = int(np.floor((stop - start) / step + 1e-9)) + 1
            return start + step * np.arange(n)
        return np.array([float(p) for p in text.split(",") if p.strip()])
    except ValueError:
        raise Knee3dError(f"cannot read angles {text!r}: use start:stop:step (e.g. 0:90:15) or a list 0,30,60") from None


@contextmanager
def progress(total, desc):
    """A progress bar on stderr for ``total`` angles (``None``: open-ended, counted in evaluations),
    closed on leaving the block; yields the callback to pass as ``progress=`` (``cb(n)`` advances the
    bar by ``n``), or None without tqdm or a terminal-less run that disables it."""
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        yield None
        return
    bar = tqdm(total=total, desc=desc, unit="angle" if total else "eval", file=sys.stderr, disable=None,
               leave=False)
    try:
        yield bar.update
    finally:
        bar.close()


@contextmanager
def counter(desc):
    """An open-ended progress bar for calibrations: yields a callback that ticks once per call,
    whatever its argument (one evaluation)."""
    with progress(None, desc) as update:
        yield (lambda n: update(1)) if update is not None else None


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


PARAMS = _option("--params", default=None, help="knee parameter TOML file (default: the packaged knee)")
PRELOAD = _option("--preload", type=float, default=20.0,
                  help="compressive preload along the tibia, N (default 20)")
GRAVITY = _option("--gravity", action="store_true",
                  help="gravity on the shank (seated posture); off by default")
MUSCLES = _option("--muscles", default=None, help="muscle TOML file (default: the packaged muscles)")
PATELLOFEMORAL = _option("--patellofemoral", default=None, help="patellofemoral TOML file (default: packaged)")
PAD_DISTANCE = _option("--pad-distance", type=float, default=0.35,
                       help="pad distance below the knee, m (default 0.35)")
COCONTRACTION = _option("--cocontraction", type=float, default=0.0,
                        help="antagonist activation (default 0; never below the muscle file's minimum_activation, "
                             "0.01 for the packaged muscles)")
TORQUE_TARGETS = _option("--targets", default=None, help="torque targets CSV (default: the packaged human data)")


def add_out(parser, help: str, default: str | None = None):
    """``--out``: required unless the command has a ``default``; ``help`` says what is written there."""
    if default is None:
        return parser.add_argument("--out", required=True, help=help)
    return parser.add_argument("--out", default=default, help=help)


def add_angles(parser, default: str, help: str | None = None, flag: str = "--angles"):
    """An angle list option (``start:stop:step`` or a list, deg; :func:`parse_angles`)."""
    return parser.add_argument(flag, default=default, help=help or f"angles in deg (default {default})")


def add_task(parser, **kwargs):
    """``--task``: an isometric task (required unless a ``default`` is given)."""
    from .isometric import TASKS
    if "default" not in kwargs:
        kwargs["required"] = True
    return parser.add_argument("--task", choices=list(TASKS), **kwargs)


def add_passive_options(parser) -> None:
    """The knee file and the passive conditions: ``--params``, ``--preload``, ``--gravity``."""
    PARAMS.add(parser)
    PRELOAD.add(parser)
    GRAVITY.add(parser)


def add_isometric_options(parser, muscles_default: str = "the packaged muscles") -> None:
    """The files and pad of an isometric knee: ``--params``, ``--muscles``, ``--patellofemoral``,
    ``--pad-distance`` (:func:`isometric_knee`)."""
    PARAMS.add(parser)
    MUSCLES.add(parser, help=f"muscle TOML file (default: {muscles_default})")
    PATELLOFEMORAL.add(parser)
    PAD_DISTANCE.add(parser)


# ----------------------------------------------------------------------------------------------
# the knees the options describe

def passive_conditions(args):
    """``PassiveConditions`` of ``--preload`` and ``--gravity``."""
    from .experiments.passive import PassiveConditions
    if not np.isfinite(args.preload) or args.preload < 0:
        raise Knee3dError(f"--preload must be a finite force >= 0 N, got {args.preload}")
    return PassiveConditions(preload_N=args.preload, gravity=args.gravity)


def passive_knee(args):
    """The ``PassiveKnee`` of ``--params``."""
    from .equilibrium import PassiveKnee
    from .parameters import load_parameters
    return PassiveKnee(load_parameters(args.params))


def isometric_knee(args):
    """The ``IsometricKnee`` of :func:`add_isometric_options`' options."""
    from .isometric import IsometricKnee
    from .muscle_parameters import load_muscle_set
    from .parameters import load_parameters
    from .patellofemoral import load_patellofemoral
    return IsometricKnee(load_parameters(args.params), load_muscle_set(args.muscles),
                         load_patellofemoral(args.patellofemoral), pad_distance_m=args.pad_distance)
