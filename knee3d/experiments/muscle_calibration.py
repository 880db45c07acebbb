"""Muscle calibration as Kim (1998) did it: maximum isometric force scales and tendon slack lengths
chosen so that the maximum isometric torque-angle curves match human data.

Targets: the packaged ``isometric-torque-targets.csv`` (Anderson, Madigan & Nussbaum 2007 fit for
young men, evaluated at 68 kg and 1.77 m), extension and flexion, 0-90 deg. Residuals are
(model - mean) / SD at the sweep angles. Fitted (``GROUPS``): one scale of max isometric force for
the extensors and one for the flexors, and one scale of tendon slack length per group (quadriceps,
hamstrings, gastrocnemii, the others), plus a weak prior keeping each slack-length scale near 1
(0.02 per SD) since a slack length shifts the whole force-length curve. Only the human torque data
are fitted: ligament, contact and muscle force patterns are predictions.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.optimize import least_squares

from ..equilibrium import SolverOptions
from ..isometric import EXTENSORS, IsometricKnee, IsometricTask
from .isometric import isometric_sweep

FORCE_GROUPS = {"extensors": EXTENSORS,
                "flexors": ("BFSH", "BFLH", "TEN", "MEM", "GASLAT", "GASMED", "GRA", "SAR", "TFL")}
SLACK_GROUPS = {"quadriceps": EXTENSORS, "hamstrings": ("BFSH", "BFLH", "TEN", "MEM"),
                "gastrocnemii": ("GASLAT", "GASMED"), "others": ("GRA", "SAR", "TFL")}
FAILED_PENALTY = 10.0


@dataclass
class MuscleCalibrationResult:
    muscle_set: object
    initial: object
    names: list
    x0: np.ndarray
    x: np.ndarray
    angles: np.ndarray
    targets: dict
    before: dict
    after: dict
    evaluations: int
    failed_solves: int
    seconds: float
    success: bool
    message: str

    def rms_normalized(self, model: dict) -> float:
        r = []
        for task, v in model.items():
            t = self.targets[task]
            mean = np.interp(self.angles, t["flexion_deg"], t["mean"])
            sd = np.interp(self.angles, t["flexion_deg"], t["sd"])
            r += list(((v - mean) / sd)[np.isfinite(v)])
        return float(np.sqrt(np.mean(np.square(r))))


def apply_scales(muscle_set, x):
    """Muscle set with force scales x[0:2] (FORCE_GROUPS) and slack-length scales x[2:6] (SLACK_GROUPS)."""
    ms = muscle_set
    fs = dict(zip(FORCE_GROUPS, x[:2]))
    ss = dict(zip(SLACK_GROUPS, x[2:6]))
    new = []
    for m in ms.muscles:
        f = next(v for g, v in fs.items() if m.name in FORCE_GROUPS[g])
        s = next(v for g, v in ss.items() if m.name in SLACK_GROUPS[g])
        new.append(dataclasses.replace(m, max_isometric_force=m.max_isometric_force * float(f),
                                       tendon_slack_length=m.tendon_slack_length * float(s)))
    return dataclasses.replace(ms, muscles=tuple(new))


def model_torques(params, muscle_set, pf_geometry, angles, options=SolverOptions()):
    knee = IsometricKnee(params, muscle_set, pf_geometry)
    out, failed = {}, 0
    for task in ("extension", "flexion"):
        sw = isometric_sweep(knee, IsometricTask(task), angles, options)
        v = np.array([r.torque_Nm if r.converged else np.nan for r in sw.results])
        failed += int(np.sum(~np.isfinite(v)))
        out[task] = v
    return out, failed


def calibrate_muscles(params, muscle_set, pf_geometry, targets, angles=np.arange(0, 91, 10.0),
                      slack_prior_sd=0.02, max_evaluations=120, progress: Callable | None = None
                      ) -> MuscleCalibrationResult:
    names = [f"max_isometric_force_scale_{g}" for g in FORCE_GROUPS] + \
            [f"tendon_slack_length_scale_{g}" for g in SLACK_GROUPS]
    x0 = np.ones(len(names))
    lo = np.array([0.3, 0.3, 0.85, 0.85, 0.85, 0.85])
    hi = np.array([3.0, 3.0, 1.15, 1.15, 1.15, 1.15])
    angles = np.asarray(angles, float)
    mean = {t: np.interp(angles, targets[t]["flexion_deg"], targets[t]["mean"]) for t in targets}
    sd = {t: np.interp(angles, targets[t]["flexion_deg"], targets[t]["sd"]) for t in targets}
    counter = {"n": 0, "failed": 0}
    t0 = time.perf_counter()

    def fun(x):
        model, failed = model_torques(params, apply_scales(muscle_set, x), pf_geometry, angles)
        counter["n"] += 1
        counter["failed"] += failed
        if progress:
            progress(counter["n"])
        r = [np.where(np.isfinite(model[t]), (model[t] - mean[t]) / sd[t], FAILED_PENALTY) for t in ("extension", "flexion")]
        return np.concatenate(r + [(x[2:] - 1.0) / slack_prior_sd])

    before, _ = model_torques(params, muscle_set, pf_geometry, angles)
    sol = least_squares(fun, x0, bounds=(lo, hi), diff_step=1e-3, x_scale="jac", max_nfev=max_evaluations,
                        xtol=1e-5, ftol=1e-5)
    fitted = apply_scales(muscle_set, sol.x)
    after, failed_after = model_torques(params, fitted, pf_geometry, angles)
    return MuscleCalibrationResult(fitted, muscle_set, names, x0, sol.x, angles, targets, before, after,
                                   counter["n"], counter["failed"], time.perf_counter() - t0,
                                   bool(sol.success) and failed_after == 0,
                                   sol.message if failed_after == 0 else
                                   f"{sol.message}; {failed_after} angles fail at the fitted muscles")


def write_calibrated_muscles(res: MuscleCalibrationResult, template_path, out_path, targets_name: str):
    """Write the calibrated muscle file: the template's text with each muscle's max isometric
    force and tendon slack length replaced (its comment giving the source value and the scale),
    and a header saying it is this calibration's output."""
    import re
    from pathlib import Path
    text = Path(template_path).read_text()
    by_name = {m.name: m for m in res.muscle_set.muscles}
    start = {m.name: m for m in res.initial.muscles}
    out, table = [], None
    for line in text.splitlines():
        m = re.match(r"^\[muscles\.([A-Za-z0-9_]+)\]", line)
        if m:
            table = m.group(1)
        elif line.startswith("["):
            table = None
        if table in by_name:
            k = re.match(r"^(max_isometric_force|tendon_slack_length)\s*=", line)
            if k:
                key = k.group(1)
                new, old = getattr(by_name[table], key), getattr(start[table], key)
                unit = "N" if key == "max_isometric_force" else "m"
                line = (f"{key} = {new!r}  # {unit}; calibrated by knee3d calibrate-muscles "
                        f"(Lenhart 2015 value {old!r} x {new / old:.4f})")
        out.append(line)
    header = [
        "# knee3d default muscles: OUTPUT of `knee3d calibrate-muscles` (do not edit by hand).",
        f"# Max isometric force scales and tendon slack length scales fitted to the human maximum isometric",
        f"# torque data in {targets_name} (Anderson et al. 2007 fit, 68 kg, 1.77 m); normalized RMS",
        f"# {res.rms_normalized(res.before):.3f} -> {res.rms_normalized(res.after):.3f}. Start: the Lenhart 2015 values below.",
        "#",
    ]
    Path(out_path).write_text("\n".join(header + out) + "\n")
    return Path(out_path)


def muscle_calibration_report(res: MuscleCalibrationResult, out_name: str, targets_name: str) -> str:
    lines = ["# Muscle calibration report", "", f"- muscle file written: `{out_name}`",
             f"- torque data: `{targets_name}` (Anderson et al. 2007 fit, 68 kg, 1.77 m)",
             f"- optimizer: scipy least_squares (trf), {res.evaluations} sweep-pair evaluations, {res.seconds:.0f} s; "
             f"{res.message}", f"- failed solves during the fit (penalized, counted): {res.failed_solves}",
             f"- normalized RMS (model - mean)/SD: before {res.rms_normalized(res.before):.3f}, after "
             f"{res.rms_normalized(res.after):.3f}", "", "| parameter | start | fitted |", "|---|---:|---:|"]
    lines += [f"| {n} | {a:.4f} | {b:.4f} |" for n, a, b in zip(res.names, res.x0, res.x)]
    lines += ["", "| task | flexion (deg) | human mean (N m) | SD | model before | model after |",
              "|---|---:|---:|---:|---:|---:|"]
    for task in ("extension", "flexion"):
        t = res.targets[task]
        for i, a in enumerate(res.angles):
            lines.append(f"| {task} | {a:g} | {np.interp(a, t['flexion_deg'], t['mean']):.1f} | "
                         f"{np.interp(a, t['flexion_deg'], t['sd']):.1f} | {res.before[task][i]:.1f} | "
                         f"{res.after[task][i]:.1f} |")
    return "\n".join(lines) + "\n"
