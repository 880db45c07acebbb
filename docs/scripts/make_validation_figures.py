"""Figures and numbers of docs/validation.md: knee3d's predictions beside published data.

    python docs/scripts/make_validation_figures.py [--quick]

Solves, with the packaged knees (Kim's 12 bundles, default; the 13-bundle knee with the
posterolateral corner, ``knee3d/data/default-13.toml``), the packaged muscles and both patellofemoral
geometries:

* the six laxity tests (0-90 deg) and each element's share of the restraint
  (``knee3d.experiments.restraints``), the cruciate forces under the drawer loads;
* the passive path (0-120 deg, 20 N preload);
* the maximum isometric extension and flexion sweeps (0-90 deg).

The published data are the CSVs of ``docs/validation-data/`` (sources in its README) and the
packaged laxity data. Writes ``docs/figures/validation-*.png`` and prints the numbers quoted in
``docs/validation.md`` (``--quick``: 15 deg steps, for a check run).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from knee3d.equilibrium import PassiveKnee
from knee3d.experiments.calibration import load_laxity_targets
from knee3d.experiments.isometric import isometric_sweep, load_torque_targets
from knee3d.experiments.passive import laxity, passive_path
from knee3d.experiments.restraints import restraint_table
from knee3d.isometric import IsometricKnee, IsometricTask
from knee3d.muscle_parameters import EXTENSORS, load_muscle_set
from knee3d.outputs.plots import ANDERSON_2007_BAND, ANDERSON_2007_NOTE, POOLED_LAXITY_NOTE, pyplot, save_figure
from knee3d.outputs.style import add_source_note, long_name, series_style
from knee3d.parameters import default_parameter_path, load_parameters
from knee3d.patellofemoral import load_patellofemoral

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "docs" / "validation-data"
OUT = ROOT / "docs" / "figures"
LOADS = {"anterior": 100.0, "posterior": 100.0, "varus": 10.0, "valgus": 10.0, "internal": 5.0, "external": 5.0}
KNEES = {"12 bundles (default)": default_parameter_path(),
         "13 bundles (+PFL)": default_parameter_path().with_name("default-13.toml")}
PF_FILES = {"curved facets": None, "flat facets (Kim)": "patellofemoral-flat.toml"}
STYLE = {"12 bundles (default)": ("C0", "-"), "13 bundles (+PFL)": ("C1", "--"),
         "curved facets": ("C0", "-"), "flat facets (Kim)": ("C3", ":")}


def read(name):
    with (DATA / name).open() as fh:
        return list(csv.DictReader(fh))


def rows_of(name, quantity, condition_has=None, kind=None):
    out = []
    for r in read(name):
        if r["quantity"] != quantity or (condition_has and condition_has not in r["condition"]):
            continue
        if kind and r["kind"] != kind:
            continue
        out.append(r)
    return out


def xy(rows):
    x = np.array([float(r["flexion_deg"]) for r in rows if r["flexion_deg"]])
    y = np.array([float(r["value"]) for r in rows if r["flexion_deg"]])
    o = np.argsort(x)
    return x[o], y[o]


def span(values, fmt="{:.0f}") -> str:
    """'lo-hi' of the finite values (or the one value)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    lo, hi = fmt.format(v.min()), fmt.format(v.max())
    return lo if lo == hi else f"{lo} to {hi}" if v.min() < 0 else f"{lo}-{hi}"


def style(ax, title=None, xlabel="flexion (deg)", ylabel=None, legend=7, ncol=1):
    """The axes' common dress: title, labels, light grid, legend (fontsize ``legend``; None: none)."""
    if title:
        ax.set_title(title)
    ax.set_xlabel(xlabel)
    if ylabel:
        ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize=legend, ncol=ncol)


def pf_path(name):
    if name is None:
        return None
    from importlib import resources
    return Path(str(resources.files("knee3d") / "data" / name))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    step = 15 if args.quick else 5
    OUT.mkdir(parents=True, exist_ok=True)
    plt = pyplot()
    numbers = {}

    # ------------------------------------------------------------------ passive knees
    lax_angles = np.arange(0, 91, 15.0)
    path_angles = np.arange(0, 121, step, dtype=float)
    targets = load_laxity_targets()
    passive = {}
    for label, f in KNEES.items():
        knee = PassiveKnee(load_parameters(f))
        un = passive_path(knee, lax_angles)
        lax = {t: laxity(knee, t, LOADS[t], lax_angles, unloaded=un) for t in LOADS}
        rest = {t: restraint_table(knee, t, LOADS[t], lax_angles, unloaded=un) for t in LOADS}
        path = passive_path(knee, path_angles)
        passive[label] = (knee, lax, rest, path)

    # laxity
    fig, axs = plt.subplots(2, 3, figsize=(14, 7.5))
    for ax, t in zip(axs.ravel(), LOADS):
        sel = [x for x in targets if x.test == t]
        ax.errorbar([x.flexion_deg for x in sel], [x.value for x in sel], yerr=[x.spread for x in sel], fmt="s",
                    color="k", capsize=3, label="cadaver, pooled means")
        for label, (knee, lax, _, _) in passive.items():
            c, ls = STYLE[label]
            ax.plot(lax_angles, lax[t].displacement, ls, marker="o", ms=3, color=c, label=f"knee3d, {label}")
        ax.set_title(f"{t} laxity, {LOADS[t]:g} {'N' if t in ('anterior', 'posterior') else 'N m'}")
        ax.set_xlabel("flexion (deg)")
        ax.set_ylabel(f"{t} laxity ({'mm' if t in ('anterior', 'posterior') else 'deg'})")
        ax.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=7)
    add_source_note(fig, POOLED_LAXITY_NOTE)
    fig.suptitle("Laxity against the pooled cadaver data (fitted: all but external rotation for 12 bundles; "
                 "all six for 13)", fontsize=10)
    save_figure(fig, OUT / "validation-laxity.png")

    # restraint shares (of the applied load, as the sectioning studies report them)
    fig, axs = plt.subplots(2, 2, figsize=(12, 8))
    groups = {"ACL": ("aAC", "pAC"), "PCL": ("aPC", "pPC"), "sMCL": ("aMC", "cMC", "pMC"), "deep MCL": ("aCM",),
              "POL": ("pCM",), "LCL": ("LCL",), "capsule": ("mCAP", "lCAP"), "PFL": ("PFL",),
              "TF contacts": ("tf_medial", "tf_lateral")}
    colors = dict(zip(groups, [f"C{i}" for i in range(len(groups))]))
    ball = {}
    for r in read("ligament-restraint.csv"):
        if r["source"] != "Ball2020":
            continue
        q = r["quantity"].replace("restraint_share_", "")
        name, bound = q.rsplit("_", 1)
        test = r["condition"].split(";")[0]
        ball.setdefault((test, {"POL_PMC": "POL", "dMCL": "deep MCL"}.get(name, name)), {})[bound] = float(r["value"])
    for ax, t in zip(axs.ravel(), ("anterior", "posterior", "valgus", "external")):
        for label, ls in (("12 bundles (default)", "-"), ("13 bundles (+PFL)", "--")):
            tab = passive[label][2][t]
            share = tab.share_percent()
            for g, members in groups.items():
                idx = [tab.names.index(m) for m in members if m in tab.names]
                if idx and np.nanmax(np.abs(share[:, idx].sum(axis=1))) > 3:
                    ax.plot(tab.flexion_deg, share[:, idx].sum(axis=1), ls, marker="o", ms=3, color=colors[g],
                            label=f"{g}, {label}" if label.startswith("12") else None)
        for (test, g), rng in ball.items():
            if test == t and g in colors:
                ax.fill_between([0, 90], rng["min"], max(rng["max"], rng["min"] + 1), color=colors[g], alpha=0.2)
                ax.text(91, rng["max"], f"{g}\n(Ball 2020)", fontsize=6, color=colors[g], va="center")
        ax.set_title(f"share of the {t} load ({LOADS[t]:g} {'N' if t in ('anterior', 'posterior') else 'N m'}) "
                     "resisted; dashed: 13 bundles", fontsize=9)
        ax.set_xlabel("flexion (deg)")
        ax.set_ylabel("share of the applied load (%)")
        ax.set_xlim(-2, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    for r in rows_of("ligament-restraint.csv", "restraint_share_ACL"):
        if r["source"] == "Butler1980":
            axs[0, 0].plot([30, 90], [float(r["value"])] * 2, "k*", ms=10, label="ACL, Butler et al. 1980")
    for r in rows_of("ligament-restraint.csv", "restraint_share_PCL"):
        if r["source"] == "Butler1980":
            axs[0, 1].plot([30, 90], [float(r["value"])] * 2, "k*", ms=10, label="PCL, Butler et al. 1980")
    fig.suptitle("Which structure restrains the load: model (lines) and robotic / sectioning studies (bands: "
                 "Ball et al. 2020, range over 0-90 deg; stars: Butler et al. 1980)", fontsize=10)
    save_figure(fig, OUT / "validation-restraint.png")
    for label, tag in (("12 bundles (default)", "12"), ("13 bundles (+PFL)", "13")):
        rest = passive[label][2]

        def share(test, group, at=None):
            tab = rest[test]
            idx = [tab.names.index(m) for m in groups[group] if m in tab.names]
            v = tab.share_percent()[:, idx].sum(axis=1)
            keep = np.ones(len(v), bool) if at is None else np.isin(tab.flexion_deg, at)
            return span(v[keep]) + " %"
        numbers[f"ANT_ACL{tag}"] = share("anterior", "ACL")
        numbers[f"ANT_SMCL{tag}"] = share("anterior", "sMCL")
        numbers[f"POST_PCL{tag}"] = share("posterior", "PCL", at=[30, 45, 60, 75, 90])
        numbers[f"VAL_SMCL{tag}"] = share("valgus", "sMCL")
        numbers[f"VAL_DMCL{tag}"] = share("valgus", "deep MCL")
        tab = rest["valgus"]
        idx = [tab.names.index(m) for m in groups["POL"] + groups["capsule"]]
        numbers[f"VAL_POL{tag}"] = span(tab.share_percent()[tab.flexion_deg == 0][:, idx].sum(axis=1)) + " %"
        numbers[f"EXT_DMCL{tag}"] = share("external", "deep MCL")
        numbers[f"EXT_SMCL{tag}"] = share("external", "sMCL")

    fig, axs = plt.subplots(1, 2, figsize=(11, 4.3))
    for ax, t, members in ((axs[0], "anterior", ("aAC", "pAC")), (axs[1], "posterior", ("aPC", "pPC"))):
        for label, (knee, lax, _, _) in passive.items():
            c, ls = STYLE[label]
            names = knee.ligaments.names
            T = np.array([r.state.ligaments.tensions if r.converged else np.full(len(names), np.nan)
                          for r in lax[t].loaded])
            for m, mk in zip(members, ("o", "^")):
                ax.plot(lax_angles, T[:, names.index(m)], ls, marker=mk, ms=4, color=c,
                        label=f"{long_name(m)}, {label}")
            ax.plot(lax_angles, T[:, [names.index(m) for m in members]].sum(axis=1), ls, lw=2.5, color=c,
                    label=f"{'ACL' if t == 'anterior' else 'PCL'} total, {label}")
        style(ax, f"cruciate forces under a {LOADS[t]:g} N {t} drawer (+20 N preload)", ylabel="bundle force (N)",
              legend=6, ncol=1)
    save_figure(fig, OUT / "validation-cruciates.png")
    knee, lax, _, _ = passive["12 bundles (default)"]
    names = knee.ligaments.names
    T = {t: np.array([r.state.ligaments.tensions for r in lax[t].loaded]) for t in ("anterior", "posterior")}
    numbers["SMCL_ANT"] = span(T["anterior"][:, [names.index(m) for m in groups["sMCL"]]].sum(axis=1))
    for m in ("aAC", "pAC", "aPC", "pPC"):
        t = "anterior" if m.endswith("AC") else "posterior"
        numbers[f"cruciate {m} under the {t} drawer, 0-90 deg (N)"] = np.round(T[t][:, names.index(m)], 0)

    # passive path: tibial rotation and AP translation
    fig, axs = plt.subplots(1, 3, figsize=(15, 4.3))
    for label, (knee, _, _, path) in passive.items():
        c, ls = STYLE[label]
        q = np.array([r.q for r in path.results])
        phi = np.radians(path_angles)
        axs[0].plot(path_angles, np.degrees(q[:, 5]), ls, color=c, label=f"knee3d, {label}")
        axs[1].plot(path_angles, 1e3 * (np.cos(phi) * q[:, 0] - np.sin(phi) * q[:, 1]), ls, color=c,
                    label=f"knee3d, {label}")
        axs[2].plot(path_angles, np.degrees(q[:, 4]), ls, color=c, label=f"knee3d, {label}")
    x, y = xy(rows_of("tibial-kinematics.csv", "tibial_internal_rotation", "passive flexion path"))
    axs[0].plot(x, y, "k--", label="Walker et al. 1988 (regression of cadaver knees)")
    x, y = xy(rows_of("jam-dynamic-mri-kinematics.csv", "tibial_internal_rotation", "passive"))
    axs[0].plot(x, y, "k.", ms=5, label="in vivo, dynamic MRI, passive (OpenSim JAM)")
    x, y = xy(rows_of("tibial-kinematics.csv", "tibial_adduction", "passive flexion path"))
    axs[2].plot(x, y, "k--", label="Walker et al. 1988")
    for ax, t in zip(axs, ("internal rotation (deg)", "AP translation of the tibial origin (mm)", "adduction (deg)")):
        style(ax, f"passive path: {t.split(' (')[0]}", ylabel=t)
    save_figure(fig, OUT / "validation-passive-path.png")
    for label, tag in (("12 bundles (default)", ""), ("13 bundles (+PFL)", "_13")):
        q = np.array([r.q for r in passive[label][3].results])
        for a in (30, 90):
            numbers[f"IR{a}{tag}"] = f"{np.degrees(q[path_angles == a, 5][0]):+.1f}"
        numbers[f"passive adduction range{tag} (deg)"] = span(np.degrees(q[:, 4]), "{:.1f}")

    # ligament strains along the passive path
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.3), sharey=True)
    for ax, (label, (knee, _, _, path)) in zip(axs, passive.items()):
        e = np.array([r.state.ligaments.strains for r in path.results])
        for i, n in enumerate(knee.ligaments.names):
            ax.plot(path_angles, 100 * e[:, i], **series_style(n).kwargs())
        ax.axhline(0, color="k", lw=0.8)
        style(ax, f"bundle strain along the passive path, {label}", ylabel="strain (%)", legend=6, ncol=2)
    save_figure(fig, OUT / "validation-strains.png")
    for label, (knee, _, _, path) in passive.items():
        e = np.array([r.state.ligaments.strains for r in path.results])
        numbers[f"passive path, largest strain per bundle, {label} (%)"] = dict(
            zip(knee.ligaments.names, np.round(100 * e.max(axis=0), 1)))
        for m in ("mCAP", "lCAP", "aAC", "pAC"):
            taut = path_angles[e[:, knee.ligaments.names.index(m)] > 0]
            numbers[f"passive path, {m} taut at, {label} (deg)"] = taut

    # ------------------------------------------------------------------ isometric tasks
    iso_angles = np.arange(0, 91, step, dtype=float)
    muscles = load_muscle_set()
    iso = {}
    for pf_label, pf_file in PF_FILES.items():
        knee = IsometricKnee(load_parameters(), muscles, load_patellofemoral(pf_path(pf_file)))
        iso[pf_label] = {t: isometric_sweep(knee, IsometricTask(t), iso_angles) for t in ("extension", "flexion")}

    def ext_arrays(sw):
        ext = [n in EXTENSORS for n in sw.knee.muscle_names]
        Q, PL, PF, beta, tilt, shift, ir, ap = ([] for _ in range(8))
        for r in sw.results:
            st = r.state
            if not r.converged or st is None:
                for a in (Q, PL, PF, beta, tilt, shift, ir, ap):
                    a.append(np.nan)
                continue
            Q.append(st.muscle_forces[ext].sum())
            PL.append(st.patellar_ligament_N)
            PF.append(np.linalg.norm(st.pf_force @ st.patellofemoral.normals))
            beta.append(np.degrees(r.q[9]))
            tilt.append(-np.degrees(r.q[11]))
            shift.append(1e3 * r.q[8])
            ir.append(np.degrees(r.q[5]))
            phi = r.flexion_rad
            ap.append(1e3 * (np.cos(phi) * r.q[0] - np.sin(phi) * r.q[1]))
        return tuple(np.array(a) for a in (Q, PL, PF, beta, tilt, shift, ir, ap))

    fig, axs = plt.subplots(1, 2, figsize=(11, 4.3))
    for pf_label, sw in iso.items():
        c, ls = STYLE[pf_label]
        Q, PL, PF, *_ = ext_arrays(sw["extension"])
        axs[0].plot(iso_angles, PL / Q, ls, color=c, label=f"knee3d max extension, {pf_label}")
        axs[1].plot(iso_angles, PF / Q, ls, color=c, label=f"knee3d max extension, {pf_label}")
        numbers[f"PL/Q {pf_label}"] = dict(zip(iso_angles, np.round(PL / Q, 3)))
        numbers[f"PF/Q {pf_label}"] = dict(zip(iso_angles, np.round(PF / Q, 3)))
    x, y = xy(rows_of("patellar-ligament-quadriceps-ratio.csv", "patellar_ligament_over_quadriceps_force", kind="cadaver"))
    axs[0].plot(x, y, "ks", ms=7, label="cadaver, Buff et al. 1988")
    x, y = xy(rows_of("patellofemoral-contact-force.csv", "pf_contact_force_over_quadriceps_force", kind="model"))
    axs[1].plot(x, y, "k--", label="van Eijden et al. 1986 (model fitted to cadaver data)")
    axs[0].set_title("patellar-ligament / quadriceps force")
    axs[1].set_title("patellofemoral contact force / quadriceps force")
    for ax in axs:
        style(ax, ylabel="force ratio (dimensionless)")
    save_figure(fig, OUT / "validation-patellofemoral.png")
    for pf_label, tag in (("curved facets", "CURVED"), ("flat facets (Kim)", "FLAT")):
        Q, PL, PF, *_ = ext_arrays(iso[pf_label]["extension"])
        r = PL / Q
        numbers[f"PLQ_{tag}"] = (f"{r[iso_angles == 10][0]:.2f} at 10 deg, {r[iso_angles == 70][0]:.2f} at 70 deg "
                                 f"(least {np.nanmin(r):.2f}, at {iso_angles[np.nanargmin(r)]:.0f} deg)")
        numbers[f"PFQ_{tag}"] = (f"{(PF / Q)[0]:.2f} at 0 deg, rising to {np.nanmax(PF / Q):.2f} at "
                                 f"{iso_angles[np.nanargmax(PF / Q)]:.0f} deg")

    fig, axs = plt.subplots(1, 3, figsize=(15, 4.3))
    for pf_label, sw in iso.items():
        c, ls = STYLE[pf_label]
        _, _, _, beta, tilt, shift, _, _ = ext_arrays(sw["extension"])
        axs[0].plot(iso_angles, beta, ls, color=c, label=f"knee3d max extension, {pf_label}")
        axs[1].plot(iso_angles, tilt, ls, color=c, label=f"knee3d, {pf_label}")
        axs[2].plot(iso_angles, shift, ls, color=c, label=f"knee3d, {pf_label}")
        ok = np.isfinite(beta)
        tag = "CURVED" if pf_label.startswith("curved") else "FLAT"
        numbers[f"SLOPE_{tag}"] = f"{np.polyfit(iso_angles[ok], beta[ok], 1)[0]:.2f}"
        numbers[f"TILT_{tag}"] = span(tilt, "{:.1f}") + " deg"
        numbers[f"SHIFT_{tag}"] = span(shift, "{:.1f}") + " mm"
    axs[0].plot([0, 90], [0, 0.65 * 90], "k--", label="0.65 x knee flexion (dynamic CT, n = 97; review)")
    for cond, mk in (("passive", "k."), ("inertia", "kx")):
        for ax, qn in zip(axs, ("patellar_flexion", "patellar_tilt_lateral", "patellar_shift_lateral")):
            x, y = xy(rows_of("jam-dynamic-mri-kinematics.csv", qn, cond))
            if len(x):
                ax.plot(x, y, mk, ms=5, label=f"in vivo dynamic MRI, {cond} (OpenSim JAM)")
    for ax, t in zip(axs, ("patellar flexion (deg)", "patellar lateral tilt (deg)", "patellar lateral shift (mm)")):
        style(ax, t.split(" (")[0], xlabel="knee flexion (deg)", ylabel=t, legend=6)
    save_figure(fig, OUT / "validation-patellar-kinematics.png")

    fig, axs = plt.subplots(1, 3, figsize=(15, 4.3))
    for pf_label, sw in iso.items():
        c, ls = STYLE[pf_label]
        *_, ir, ap = ext_arrays(sw["extension"])
        axs[0].plot(iso_angles, ir, ls, color=c, label=f"knee3d max extension, {pf_label}")
        axs[1].plot(iso_angles, ap, ls, color=c, label=f"knee3d max extension, {pf_label}")
        for task, mk in (("extension", "o"), ("flexion", "^")):
            st = [r.state for r in sw[task].results]
            med = np.array([s.contact.force[0] / s.contact.force.sum() if s is not None else np.nan for s in st])
            axs[2].plot(iso_angles, 100 * med, ls, marker=mk, ms=3, color=c, label=f"max {task}, {pf_label}")
    knee, _, _, path = passive["12 bundles (default)"]
    q = np.array([r.q for r in path.results])
    axs[0].plot(path_angles, np.degrees(q[:, 5]), color="0.6", label="knee3d passive path")
    x, y = xy(rows_of("jam-dynamic-mri-kinematics.csv", "tibial_internal_rotation", "inertia"))
    axs[0].plot(x, y, "kx", ms=5, label="in vivo dynamic MRI, quadriceps against inertia (OpenSim JAM)")
    for r in rows_of("tibiofemoral-load-split.csv", "medial_share_of_tf_load_min"):
        axs[2].axhspan(float(r["value"]), 80.0, color="0.85", label="60-80 % medial (review, static/dynamic loads)")
    axs[0].set_title("tibial internal rotation under quadriceps load")
    axs[1].set_title("tibial AP translation under quadriceps load")
    axs[2].set_title("medial share of the tibiofemoral force")
    for ax, ylabel in zip(axs, ("internal rotation (deg)", "anterior translation of the tibial origin (mm)",
                                "medial share (% of the tibiofemoral force)")):
        style(ax, ylabel=ylabel, legend=6)
    save_figure(fig, OUT / "validation-tibial-loaded.png")
    *_, ir, ap = ext_arrays(iso["curved facets"]["extension"])
    numbers["IR_EXT0"], numbers["IR_EXT90"] = f"{ir[0]:+.1f}", f"{ir[-1]:+.1f}"
    numbers["AP_EXT0"], numbers["AP_EXT90"] = f"{ap[0]:+.1f}", f"{ap[-1]:+.1f}"
    for task, key in (("extension", "MED_EXT"), ("flexion", "MED_FLEX")):
        st = [r.state for r in iso["curved facets"][task].results]
        numbers[key] = span([100 * s.contact.force[0] / s.contact.force.sum() for s in st if s is not None]) + " %"
    ext_sw = iso["curved facets"]["flexion"]
    e = np.array([r.state.ligaments.strains for r in ext_sw.results])
    pac = ext_sw.knee.params.ligament_names.index("pAC")
    numbers["STRAIN_PAC_MAXFLEX"] = f"{100 * np.nanmax(e[:, pac]):.1f} % at {iso_angles[np.nanargmax(e[:, pac])]:.0f} deg"

    # torque curves (both facet models), for the record
    tq = load_torque_targets()
    fig, axs = plt.subplots(1, 2, figsize=(11, 4.3))
    for ax, task in zip(axs, ("extension", "flexion")):
        t = tq[task]
        ax.fill_between(t["flexion_deg"], t["mean"] - t["sd"], t["mean"] + t["sd"], color="0.85",
                        label=ANDERSON_2007_BAND)
        ax.plot(t["flexion_deg"], t["mean"], "k--", lw=1, label="human data: mean")
        for pf_label, sw in iso.items():
            c, ls = STYLE[pf_label]
            ax.plot(iso_angles, [r.torque_Nm for r in sw[task].results], ls, color=c, label=f"knee3d, {pf_label}")
        style(ax, f"maximum isometric {task}", ylabel=f"knee {task} torque (N m)")
    add_source_note(fig, ANDERSON_2007_NOTE)
    save_figure(fig, OUT / "validation-torque.png")

    for k, v in numbers.items():
        print(f"{k}: {v}")


if __name__ == "__main__":
    main()
