"""Figures (matplotlib, imported lazily; rendered off-screen with the Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def pyplot():
    """matplotlib.pyplot on the off-screen Agg backend (imported on first use)."""
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - matplotlib is a dependency
        raise ImportError("knee3d figures need matplotlib: pip install matplotlib") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _bundle_names(rows) -> list:
    """Ligament bundle names from the ``lig_<name>_N`` columns of table rows, in column order."""
    return [k[4:-2] for k in rows[0] if k.startswith("lig_") and k.endswith("_N")] if rows else []


def plot_laxity(result, path, targets=None, names=None):
    """Laxity against flexion, the bundles that carry the load, and experimental targets; ``names``:
    the knee's bundle names (default Kim's 12)."""
    plt = pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    t = result.test
    ax.plot(result.flexion_deg, result.displacement, "o-", color="C0", label="knee3d")
    if targets:
        sel = [x for x in targets if x.test == t.name and x.load == result.load]
        if sel:
            ax.errorbar([x.flexion_deg for x in sel], [x.value for x in sel], yerr=[x.spread for x in sel],
                        fmt="s", color="k", capsize=3, label="cadaver data (pooled means, half-range)")
    ax.set_xlabel("flexion (deg)")
    ax.set_ylabel(f"{t.name} laxity ({t.displacement_unit})")
    ax.set_title(f"{t.name} laxity under {result.load:g} {t.load_unit}")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if names is None:
        from ..parameters import LIGAMENT_NAMES as names
    arr = np.array([r.state.ligaments.tensions if (r.state is not None and r.converged)
                    else np.full(len(names), np.nan) for r in result.loaded])
    for i, n in enumerate(names):
        if np.nanmax(arr[:, i], initial=0.0) > 1.0:
            ax2.plot(result.flexion_deg, arr[:, i], "o-", ms=3, label=n)
    ax2.set_xlabel("flexion (deg)")
    ax2.set_ylabel("bundle force (N)")
    ax2.set_title("ligament forces under the load")
    ax2.legend(fontsize=7, ncol=2)
    ax2.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_passive(rows, path):
    """Passive path: coupled tibial motions, ligament and contact forces against flexion."""
    plt = pyplot()
    f = np.array([r["flexion_deg"] for r in rows], float)
    fig, axs = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axs[0]
    for k, lab in (("tibia_ap_mm", "AP (mm)"), ("tibia_pd_mm", "PD (mm)"), ("tibia_ml_mm", "ML (mm)"),
                   ("tibia_adduction_deg", "adduction (deg)"), ("tibia_internal_rotation_deg", "internal rot. (deg)")):
        ax.plot(f, [r[k] for r in rows], label=lab)
    ax.set_title("tibial pose along the passive path")
    ax.set_xlabel("flexion (deg)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axs[1]
    for n in _bundle_names(rows):
        v = np.array([r[f"lig_{n}_N"] for r in rows], float)
        if np.nanmax(v, initial=0) > 0.5:
            ax.plot(f, v, label=n)
    ax.set_title("ligament forces")
    ax.set_xlabel("flexion (deg)")
    ax.set_ylabel("N")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    ax = axs[2]
    for k in ("tf_medial_N", "tf_lateral_N"):
        ax.plot(f, [r.get(k, np.nan) for r in rows], label=k)
    ax.set_title("tibiofemoral contact forces")
    ax.set_xlabel("flexion (deg)")
    ax.set_ylabel("N")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_calibration(res, path, targets=None, before=None, after=None):
    """Model laxity before and after calibration against every target (fitted tests in black,
    predicted-only tests in grey)."""
    plt = pyplot()
    from ..experiments.passive import LAXITY_TESTS
    if targets is None:
        targets, before, after = res.targets, res.model_before, res.model_after
    fitted = {t.test for t in res.targets}
    fig, axs = plt.subplots(2, 3, figsize=(14, 7.5))
    for ax, test in zip(axs.ravel(), LAXITY_TESTS):
        idx = [i for i, t in enumerate(targets) if t.test == test]
        if not idx:
            ax.set_visible(False)
            continue
        a = [targets[i].flexion_deg for i in idx]
        colour = "k" if test in fitted else "0.55"
        ax.errorbar(a, [targets[i].value for i in idx], yerr=[targets[i].spread for i in idx], fmt="s",
                    color=colour, capsize=3, label="data (fitted)" if test in fitted else "data (not fitted)")
        ax.plot(a, np.asarray(before)[idx], "o--", color="C1", label="start (Lenhart 2015)")
        ax.plot(a, np.asarray(after)[idx], "o-", color="C0", label="calibrated")
        ax.set_title(f"{test} ({targets[idx[0]].load:g} {LAXITY_TESTS[test].load_unit})"
                     + ("" if test in fitted else ": prediction"))
        ax.set_xlabel("flexion (deg)")
        ax.set_ylabel(LAXITY_TESTS[test].displacement_unit)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return save_figure(fig, path, dpi=110)


def _col(rows, key):
    return np.array([float(r.get(key, np.nan)) if r.get(key, "") not in ("", None) else np.nan for r in rows])


def _torque_axes(ax, task):
    ax.set_title(f"maximum isometric {task}")
    ax.set_xlabel("flexion (deg)")
    ax.set_ylabel("knee torque (N m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def save_figure(fig, path, dpi=120) -> Path:
    """Lay out ``fig``, write it to ``path`` and close it; returns the path."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return Path(path)


def _human_band(ax, t):
    ax.fill_between(t["flexion_deg"], t["mean"] - t["sd"], t["mean"] + t["sd"], color="0.85",
                    label="human mean +- 1 SD")
    ax.plot(t["flexion_deg"], t["mean"], "k--", lw=1)


def plot_torque(tables: dict, targets, path):
    """Torque-angle curves of the sweeps against the human mean +- 1 SD (Anderson et al. 2007)."""
    plt = pyplot()
    fig, axs = plt.subplots(1, len(tables), figsize=(5.5 * len(tables), 4.2), squeeze=False)
    for ax, (task, rows) in zip(axs[0], tables.items()):
        f = _col(rows, "flexion_deg")
        ok = np.array([str(r["converged"]).lower() == "true" for r in rows])
        _human_band(ax, targets[task])
        ax.plot(f[ok], _col(rows, "torque_Nm")[ok], "o-", color="C0", ms=3, label="knee3d")
        if (~ok).any():
            ax.plot(f[~ok], np.zeros((~ok).sum()), "x", color="C3", label="not converged")
        _torque_axes(ax, task)
    return save_figure(fig, path)


def plot_sweep_forces(tables: dict, path):
    """Per task: muscle forces, contact forces, cruciate bundles, collateral/capsule bundles."""
    plt = pyplot()
    groups = [
        ("muscle forces (N)", [k for k in tables[next(iter(tables))][0] if k.startswith("mus_") and k.endswith("_N")]),
        ("contact and patellar ligament forces (N)", ["tf_medial_N", "tf_lateral_N", "tf_total_N", "pf_medial_N",
                                                      "pf_lateral_N", "pf_total_N", "patellar_ligament_N"]),
        ("cruciate bundle forces (N)", ["lig_aAC_N", "lig_pAC_N", "lig_aPC_N", "lig_pPC_N"]),
        ("collateral and capsule forces (N)", ["lig_aMC_N", "lig_cMC_N", "lig_pMC_N", "lig_aCM_N", "lig_pCM_N",
                                               "lig_LCL_N", "lig_mCAP_N", "lig_lCAP_N"]),
    ]
    fig, axs = plt.subplots(len(tables), 4, figsize=(20, 4.2 * len(tables)), squeeze=False)
    for row_axes, (task, rows) in zip(axs, tables.items()):
        f = _col(rows, "flexion_deg")
        ok = np.array([str(r["converged"]).lower() == "true" for r in rows])
        for ax, (title, keys) in zip(row_axes, groups):
            for k in keys:
                v = _col(rows, k)
                if np.nanmax(np.abs(v[ok]), initial=0.0) > 1.0:
                    ax.plot(f[ok], v[ok], "-", label=k.replace("mus_", "").replace("lig_", "").replace("_N", ""))
            ax.set_title(f"{task}: {title}")
            ax.set_xlabel("flexion (deg)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, ncol=2)
    return save_figure(fig, path, dpi=110)


def plot_muscle_calibration(res, path):
    """Torque-angle curves before and after the muscle calibration, against the human data."""
    plt = pyplot()
    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, task in zip(axs, ("extension", "flexion")):
        _human_band(ax, res.targets[task])
        ax.plot(res.angles, res.before[task], "o--", color="C1", label="start (Lenhart 2015)")
        ax.plot(res.angles, res.after[task], "o-", color="C0", label="calibrated")
        _torque_axes(ax, task)
    return save_figure(fig, path)
