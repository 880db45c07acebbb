"""Global sensitivities with SALib: Morris elementary effects and Sobol indices.

Designs are drawn in the unit hypercube (``ParameterSpace.salib_problem``: every variable on
[0, 1]) and mapped to the parameters by their quantile functions, so Morris's mu* and sigma are in
the output's unit per unit of normalized range (the change of the output as the parameter moves
across its whole range, for a uniform parameter) and Sobol indices are fractions of the output's
variance under the space's distributions.

* Morris (``SALib.sample.morris``): ``samples`` = r trajectories of D + 1 points on a ``levels``-level
  grid (r (D + 1) solves); mu* = mean |EE|, sigma = SD of EE (non-linearity / interactions).
* Sobol (``SALib.sample.sobol``, Saltelli's scheme on a scrambled Sobol' sequence): ``samples`` = N
  base points (a power of 2), N (D + 2) solves (N (2D + 2) with second-order indices); first-order
  S1 and total-order ST with bootstrap confidence intervals.

Failed samples (policy ``refuse``, the default): an output that is NaN for any sample (a solve it
needs did not converge) is not analysed; its rows say which samples failed. Policy ``drop``: the
whole groups containing a failed sample (Morris trajectories, Saltelli blocks of D + 2 rows) are
removed and the output is analysed on the rest (rows say how many groups were dropped); each group
is a self-contained estimate, so the indices stay unbiased under the assumption that failures are
unrelated to the output's value, which is exactly what one cannot check, hence not the default.
"""

from __future__ import annotations

import warnings

import numpy as np

from ...errors import Knee3dError

METHODS = ("morris", "sobol")
FAILURE_POLICIES = ("refuse", "drop")


def group_size(method: str, D: int, second_order: bool = False) -> int:
    if method == "morris":
        return D + 1
    return 2 * D + 2 if second_order else D + 2


def n_samples(method: str, D: int, samples: int, second_order: bool = False) -> int:
    return samples * group_size(method, D, second_order)


def check_design(method, D, samples, levels=4):
    if method not in METHODS:
        raise Knee3dError(f"unknown global method {method!r}; valid: {', '.join(METHODS)}")
    if samples < 2:
        raise Knee3dError(f"--samples must be >= 2 for {method} (got {samples})")
    if method == "morris" and (levels < 2 or levels % 2):
        raise Knee3dError(f"--levels must be an even number >= 2 (got {levels})")
    if method == "sobol" and samples & (samples - 1):
        raise Knee3dError(f"sobol --samples is the base sample N and must be a power of 2 (got {samples}): "
                          "Sobol' sequences keep their balance only there")


def design(space, method: str, samples: int, seed: int = 0, levels: int = 4, second_order: bool = False):
    """Unit-cube design (n, D): rows grouped by trajectory (Morris) or Saltelli block (Sobol)."""
    check_design(method, space.dimension, samples, levels)
    problem = space.salib_problem()
    if method == "morris":
        from SALib.sample import morris
        U = morris.sample(problem, samples, num_levels=levels, seed=seed)
    else:
        from SALib.sample import sobol
        U = sobol.sample(problem, samples, calc_second_order=second_order, scramble=True, seed=seed)
    return np.asarray(U, float)


def analyze(space, method: str, U, outputs: dict, levels: int = 4, second_order: bool = False,
            seed: int = 0, on_failure: str = "refuse", sample_status=None) -> list[dict]:
    """Rows (output, parameter, indices..., status) for every output in ``outputs`` {name: (n,)}."""
    if on_failure not in FAILURE_POLICIES:
        raise Knee3dError(f"unknown failure policy {on_failure!r}; valid: {', '.join(FAILURE_POLICIES)}")
    D = space.dimension
    g = group_size(method, D, second_order)
    n_groups = len(U) // g
    problem = space.salib_problem()
    rows = []
    for name, y in outputs.items():
        y = np.asarray(y, float)
        bad = np.flatnonzero(~np.isfinite(y))
        keep = np.ones(len(y), bool)
        status = "ok"
        if bad.size:
            listed = ", ".join(str(int(s)) for s in bad[:20]) + (" ..." if bad.size > 20 else "")
            if on_failure == "refuse":
                rows += _empty(name, space, method, f"not analysed: {bad.size} failed sample(s) "
                                                     f"({listed}); see results.csv, or --on-failure drop")
                continue
            groups = np.unique(bad // g)
            for grp in groups:
                keep[grp * g:(grp + 1) * g] = False
            if n_groups - groups.size < 2:
                rows += _empty(name, space, method, f"not analysed: only {n_groups - groups.size} complete "
                                                     f"group(s) left after dropping failed samples ({listed})")
                continue
            kind = "trajectories" if method == "morris" else "blocks"
            status = f"analysed without {groups.size} of {n_groups} {kind} holding failed samples ({listed})"
        used = int(keep.sum() // g)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # constant outputs: 0/0 in SALib's ratios
            if method == "morris":
                from SALib.analyze import morris
                res = morris.analyze(problem, U[keep], y[keep], num_levels=levels, seed=seed)
                for j, p in enumerate(space.parameters):
                    rows.append({"output": name, "parameter": p.name, "mu": float(res["mu"][j]),
                                 "mu_star": float(res["mu_star"][j]), "sigma": float(res["sigma"][j]),
                                 "mu_star_conf": float(res["mu_star_conf"][j]), "groups_used": used,
                                 "status": status})
            else:
                from SALib.analyze import sobol
                if np.ptp(y[keep]) == 0:
                    rows += _empty(name, space, method, "not analysed: the output is constant over the samples")
                    continue
                # SALib seeds the bootstrap only for a true-valued seed: 0 would leave the confidence
                # intervals unseeded (not reproducible), so seed + 1 is passed
                res = sobol.analyze(problem, y[keep], calc_second_order=second_order, seed=seed + 1)
                for j, p in enumerate(space.parameters):
                    rows.append({"output": name, "parameter": p.name, "S1": float(res["S1"][j]),
                                 "S1_conf": float(res["S1_conf"][j]), "ST": float(res["ST"][j]),
                                 "ST_conf": float(res["ST_conf"][j]), "groups_used": used, "status": status})
    return rows


def _empty(name, space, method, status):
    keys = ("mu", "mu_star", "sigma", "mu_star_conf") if method == "morris" else ("S1", "S1_conf", "ST", "ST_conf")
    return [{"output": name, "parameter": p.name, **{k: float("nan") for k in keys}, "groups_used": 0,
             "status": status} for p in space.parameters]
