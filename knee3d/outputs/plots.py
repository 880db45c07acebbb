"""Figures (matplotlib, imported lazily; rendered off-screen with the Agg backend).

Every figure draws bundles, muscles and contact forces in the styles of :mod:`knee3d.outputs.style`
(one colour and line style per name, in every figure), labels every axis with its unit, names in a note
the force series it leaves out (those under 1 N), and names the source of any human or cadaver data it
plots. Each ``*_figure`` function returns the matplotlib Figure; each ``plot_*`` function draws that
figure, writes it to a PNG and returns the path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .style import OMIT_BELOW_N, add_omitted_note, add_source_note, series_style

# The packaged torque targets (knee3d/data/isometric-torque-targets.csv): what the band is.
ANDERSON_2007_NOTE = ("human data: Anderson, Madigan & Nussbaum 2007 (J Biomech 40:3105) parametric fit of "
                      "maximum voluntary isometric torque, men 18-25 y, scaled to 68 kg and 1.77 m; "
                      "band: +-1 SD of the fit's peak-torque coefficient C1 (other coefficients at their means)")
ANDERSON_2007_BAND = "human data: Anderson 2007 fit, +-1 SD of its C1"
# The packaged laxity data (knee3d/data/laxity-data.csv, pooled rows): what the points and bars are.
POOLED_LAXITY_NOTE = ("cadaver data: unweighted means of the study means compiled by Schmitz & Piovesan 2016 "
                      "(IEEE Trans Biomed Eng 63:2056); bars: half the between-study range (at least 1 mm or 2 deg)")


def pyplot():
    """matplotlib.pyplot on the off-screen Agg backend (imported on first use)."""
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - matplotlib is a dependency
        raise ImportError("knee3d figures need matplotlib: pip install matplotlib") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path, dpi=120) -> Path:
    """Lay out ``fig`` (keeping room for a source note along the bottom), write it to ``path`` and close
    it; returns the path."""
    notes = [t for t in fig.texts if t.get_gid() == "source-note"]
    lines = sum(t.get_text().count("\n") + 1 for t in notes)
    height = fig.get_figheight()
    fig.tight_layout(rect=(0, min(0.3, lines * 0.16 / height + (0.01 if lines else 0)), 1, 1))
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return Path(path)


def laxity_data_note(targets) -> str:
    """The source note of plotted laxity targets: the packaged pooled data's description, or the
    distinct ``source`` texts of a user's file."""
    sources = sorted({t.source for t in targets})
    if sources and all("Schmitz & Piovesan 2016" in s and "unweighted mean" in s for s in sources):
        return POOLED_LAXITY_NOTE
    return "cadaver data: " + "; ".join(s[:120] for s in sources[:3]) + ("; ..." if len(sources) > 3 else "")


def torque_data_note(target) -> tuple:
    """(band label, source note) of one task's torque targets (``load_torque_targets``)."""
    from ..experiments.isometric import default_torque_targets_path
    source = target.get("source")
    if source is None or Path(source).resolve() == default_torque_targets_path().resolve():
        return ANDERSON_2007_BAND, ANDERSON_2007_NOTE
    return "human data, mean +-1 SD", f"human data: {Path(source).name} (mean +-1 SD as given in the file)"


def _plot_forces(ax, x, series: dict, threshold_N=OMIT_BELOW_N, **kw) -> list:
    """Draw each named force series of ``series`` ({name: values (N)}) in its fixed style, leaving out
    those whose largest magnitude is under ``threshold_N`` and naming them in a note; returns the names
    left out."""
    omitted = []
    for name, v in series.items():
        v = np.asarray(v, float)
        if np.nanmax(np.abs(v), initial=0.0) < threshold_N:
            omitted.append(name)
            continue
        ax.plot(x, v, **series_style(name).kwargs(), **kw)
    add_omitted_note(ax, omitted, threshold_N)
    return omitted


def _bundle_names(rows) -> list:
    """Ligament bundle names from the ``lig_<name>_N`` columns of table rows, in column order."""
    return [k[4:-2] for k in rows[0] if k.startswith("lig_") and k.endswith("_N")] if rows else []


def laxity_figure(result, targets=None, names=None):
    """Laxity against flexion with the experimental targets, and the bundle forces under the load;
    ``names``: the knee's bundle names (default Kim's 12). Returns the Figure."""
    plt = pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.6))
    t = result.test
    ax.plot(result.flexion_deg, result.displacement, "o-", color="k", mfc="w", label="knee3d")
    sel = [x for x in targets or () if x.test == t.name and x.load == result.load]
    if sel:
        ax.errorbar([x.flexion_deg for x in sel], [x.value for x in sel], yerr=[x.spread for x in sel],
                    fmt="s", color="0.45", capsize=3, label="cadaver data (pooled mean, half-range)")
        add_source_note(fig, laxity_data_note(sel))
    ax.set_xlabel("flexion (deg)")
    ax.set_ylabel(f"{t.name} laxity ({t.displacement_unit})")
    ax.set_title(f"{t.name} laxity under {result.load:g} {t.load_unit}")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if names is None:
        from ..parameters import LIGAMENT_NAMES as names
    arr = np.array([r.state.ligaments.tensions if (r.state is not None and r.converged)
                    else np.full(len(names), np.nan) for r in result.loaded])
    _plot_forces(ax2, result.flexion_deg, {n: arr[:, i] for i, n in enumerate(names)}, marker="o", ms=3)
    ax2.set_xlabel("flexion (deg)")
    ax2.set_ylabel("bundle force (N)")
    ax2.set_title("ligament forces under the load")
    if ax2.get_legend_handles_labels()[0]:
        ax2.legend(fontsize=6.5, ncol=2)
    ax2.grid(alpha=0.3)
    return fig


def plot_laxity(result, path, targets=None, names=None) -> Path:
    """Write :func:`laxity_figure` to ``path``; returns the path."""
    return save_figure(laxity_figure(result, targets, names), path)


def passive_figure(rows):
    """Passive path: the coupled tibial translations (mm) and rotations (deg), ligament and contact
    forces (N) against flexion, one quantity per panel. Returns the Figure."""
    plt = pyplot()
    f = _col(rows, "flexion_deg")
    fig, axs = plt.subplots(2, 2, figsize=(12, 8.4))
    ax = axs[0, 0]
    for k, lab, c in (("tibia_ap_mm", "anterior (+) / posterior", "C0"),
                      ("tibia_pd_mm", "proximal (+) / distal", "C1"),
                      ("tibia_ml_mm", "lateral (+) / medial", "C2")):
        ax.plot(f, _col(rows, k), color=c, label=lab)
    ax.set_title("tibial translation of the origin along the passive path", fontsize=10)
    ax.set_ylabel("translation (mm)")
    ax = axs[0, 1]
    for k, lab, c in (("tibia_adduction_deg", "adduction (+) / abduction", "C4"),
                      ("tibia_internal_rotation_deg", "internal (+) / external rotation", "C5")):
        ax.plot(f, _col(rows, k), color=c, label=lab)
    ax.set_title("tibial rotation along the passive path", fontsize=10)
    ax.set_ylabel("rotation (deg)")
    ax = axs[1, 0]
    _plot_forces(ax, f, {n: _col(rows, f"lig_{n}_N") for n in _bundle_names(rows)})
    ax.set_title("ligament forces", fontsize=10)
    ax.set_ylabel("bundle force (N)")
    ax = axs[1, 1]
    _plot_forces(ax, f, {k: _col(rows, f"{k}_N") for k in ("tf_medial", "tf_lateral")})
    ax.set_title("tibiofemoral contact forces", fontsize=10)
    ax.set_ylabel("contact force (N)")
    for ax in axs.ravel():
        ax.set_xlabel("flexion (deg)")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, ncol=2 if ax is axs[1, 0] else 1)
    return fig


def plot_passive(rows, path) -> Path:
    """Write :func:`passive_figure` to ``path``; returns the path."""
    return save_figure(passive_figure(rows), path)


def calibration_figure(res, targets=None, before=None, after=None):
    """Model laxity before and after calibration against every target (fitted tests in black,
    predicted-only tests in grey). Returns the Figure."""
    plt = pyplot()
    from ..experiments.passive import LAXITY_TESTS
    if targets is None:
        targets, before, after = res.targets, res.model_before, res.model_after
    fitted = {t.test for t in res.targets}
    fig, axs = plt.subplots(2, 3, figsize=(14, 7.9))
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
        ax.set_ylabel(f"{test} laxity ({LAXITY_TESTS[test].displacement_unit})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    add_source_note(fig, laxity_data_note(targets))
    return fig


def plot_calibration(res, path, targets=None, before=None, after=None) -> Path:
    """Write :func:`calibration_figure` to ``path``; returns the path."""
    return save_figure(calibration_figure(res, targets, before, after), path, dpi=110)


def _col(rows, key):
    return np.array([float(r.get(key, np.nan)) if r.get(key, "") not in ("", None) else np.nan for r in rows])


def _converged(rows):
    return np.array([str(r.get("converged", "")).lower() == "true" for r in rows])


def _torque_axes(ax, task):
    ax.set_title(f"maximum isometric {task}")
    ax.set_xlabel("flexion (deg)")
    ax.set_ylabel(f"knee {task} torque (N m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def _human_band(ax, t) -> str:
    """Draw the torque targets' mean and +-1 SD band; returns their source note."""
    band, note = torque_data_note(t)
    ax.fill_between(t["flexion_deg"], t["mean"] - t["sd"], t["mean"] + t["sd"], color="0.85", label=band)
    ax.plot(t["flexion_deg"], t["mean"], "k--", lw=1, label="human data: mean")
    return note


def torque_figure(tables: dict, targets):
    """Torque-angle curves of the sweeps ({task: table rows}) against the human torque targets
    (``load_torque_targets``). Returns the Figure."""
    plt = pyplot()
    fig, axs = plt.subplots(1, len(tables), figsize=(5.5 * len(tables), 4.7), squeeze=False)
    notes = []
    for ax, (task, rows) in zip(axs[0], tables.items()):
        f = _col(rows, "flexion_deg")
        ok = _converged(rows)
        notes.append(_human_band(ax, targets[task]))
        ax.plot(f[ok], _col(rows, "torque_Nm")[ok], "o-", color="C0", ms=3, label="knee3d")
        if (~ok).any():
            ax.plot(f[~ok], np.zeros((~ok).sum()), "x", color="C3", label="not converged")
        _torque_axes(ax, task)
    add_source_note(fig, "\n".join(dict.fromkeys(notes)))
    return fig


def plot_torque(tables: dict, targets, path) -> Path:
    """Write :func:`torque_figure` to ``path``; returns the path."""
    return save_figure(torque_figure(tables, targets), path)


def sweep_forces_figure(tables: dict):
    """Per task (a row of panels): muscle forces, contact and patellar-ligament forces, cruciate
    bundles, collateral and capsule bundles, all in N against flexion. Returns the Figure."""
    plt = pyplot()
    first = tables[next(iter(tables))][0]
    bundles = _bundle_names([first])
    cruciates = [n for n in bundles if n in ("aAC", "pAC", "aPC", "pPC")]
    groups = [
        ("muscle forces", "muscle force (N)",
         [k[4:-2] for k in first if k.startswith("mus_") and k.endswith("_N")], "mus_"),
        ("contact and patellar-ligament forces", "force (N)",
         ["tf_medial", "tf_lateral", "tf_total", "pf_medial", "pf_lateral", "pf_total", "patellar_ligament"], ""),
        ("cruciate bundles", "bundle force (N)", cruciates, "lig_"),
        ("collateral, capsule and other bundles", "bundle force (N)", [n for n in bundles if n not in cruciates],
         "lig_"),
    ]
    fig, axs = plt.subplots(len(tables), 4, figsize=(20, 4.6 * len(tables)), squeeze=False)
    for row_axes, (task, rows) in zip(axs, tables.items()):
        f = _col(rows, "flexion_deg")
        ok = _converged(rows)
        for ax, (title, ylabel, names, prefix) in zip(row_axes, groups):
            _plot_forces(ax, f[ok], {n: _col(rows, f"{prefix}{n}_N")[ok] for n in names})
            ax.set_title(f"maximum {task}: {title}", fontsize=10)
            ax.set_xlabel("flexion (deg)")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6.5, ncol=2)
    return fig


def plot_sweep_forces(tables: dict, path) -> Path:
    """Write :func:`sweep_forces_figure` to ``path``; returns the path."""
    return save_figure(sweep_forces_figure(tables), path, dpi=110)


def muscle_calibration_figure(res):
    """Torque-angle curves before and after the muscle calibration, against the human torque
    targets. Returns the Figure."""
    plt = pyplot()
    fig, axs = plt.subplots(1, 2, figsize=(11, 4.7))
    notes = []
    for ax, task in zip(axs, ("extension", "flexion")):
        notes.append(_human_band(ax, res.targets[task]))
        ax.plot(res.angles, res.before[task], "o--", color="C1", label="start (Lenhart 2015)")
        ax.plot(res.angles, res.after[task], "o-", color="C0", label="calibrated")
        _torque_axes(ax, task)
    add_source_note(fig, "\n".join(dict.fromkeys(notes)))
    return fig


def plot_muscle_calibration(res, path) -> Path:
    """Write :func:`muscle_calibration_figure` to ``path``; returns the path."""
    return save_figure(muscle_calibration_figure(res), path)
