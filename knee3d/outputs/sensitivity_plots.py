"""Figures of sensitivity studies: Morris mu*-sigma, Sobol S1/ST bars, tornado of local elasticities.

Each takes the index rows (``output``, ``parameter``, metrics, ``status``) as written to the CSV
reports and draws up to six outputs per figure (``<stem>.png``, ``<stem>-2.png``, ...).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from .plots import pyplot, save_figure

PANELS_PER_FIGURE = 6
TOP = 14  # parameters shown per bar panel (the rest are smaller)
_ABBREV = (("ligaments.", ""), ("muscles.", ""), ("contact.", ""), (".reference_strain", " eps_ref"),
           (".stiffness", " k"), (".youngs_modulus", " E"), (".max_isometric_force", " F0"),
           (".tendon_slack_length", " l_Ts"), (".optimal_fiber_length", " l0_M"),
           (".pennation_angle_at_optimal", " alpha0"))


def short_label(name: str) -> str:
    for a, b in _ABBREV:
        name = name.replace(a, b)
    return name


def _unit(output: str) -> str:
    """The unit of an output named by its column (``max(lig_aAC_N)`` -> "N"); "" for a dimensionless
    one (strain, ratio) or one of unknown unit."""
    m = re.search(r"_(N|Nm|mm|deg|mm2|strain|ratio)\b", output)
    return {"N": "N", "Nm": "N m", "mm": "mm", "deg": "deg", "mm2": "mm^2"}.get(m.group(1), "") if m else ""


def _unit_label(output: str) -> str:
    """The unit of an output as an axis label shows it: "N", ..., or "dimensionless"."""
    return _unit(output) or "dimensionless"


def _by_output(rows):
    out = {}
    for r in rows:
        out.setdefault(r["output"], []).append(r)
    return out


def _figures(groups, stem, draw, width=5.6, height=4.4):
    plt = pyplot()
    names = list(groups)
    paths = []
    for f in range(math.ceil(len(names) / PANELS_PER_FIGURE)):
        chunk = names[f * PANELS_PER_FIGURE:(f + 1) * PANELS_PER_FIGURE]
        ncol = min(3, len(chunk))
        nrow = math.ceil(len(chunk) / ncol)
        fig, axs = plt.subplots(nrow, ncol, figsize=(width * ncol, height * nrow), squeeze=False)
        for ax in axs.ravel()[len(chunk):]:
            ax.axis("off")
        for ax, name in zip(axs.ravel(), chunk):
            rows = groups[name]
            status = rows[0].get("status", "ok")
            if str(status).startswith("not analysed"):
                ax.set_title(name, fontsize=10)
                ax.text(0.5, 0.5, _wrap(status), ha="center", va="center", fontsize=8, transform=ax.transAxes)
                ax.axis("off")
                continue
            draw(ax, name, rows)
            if status != "ok" and not str(status).startswith("ok"):
                ax.text(0.01, -0.16, _wrap(status, 90), fontsize=6.5, transform=ax.transAxes, va="top")
        path = Path(f"{stem}.png" if f == 0 else f"{stem}-{f + 1}.png")
        paths.append(save_figure(fig, path))
    return paths


def _wrap(text, n=60):
    words, lines, cur = str(text).split(), [], ""
    for w in words:
        if len(cur) + len(w) + 1 > n:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    return "\n".join(lines + [cur])


def plot_morris(rows, stem):
    """mu* (mean |elementary effect|) against sigma per output; the top parameters labelled."""
    def draw(ax, name, rs):
        mu = np.array([r["mu_star"] for r in rs], float)
        sd = np.array([r["sigma"] for r in rs], float)
        conf = np.array([r["mu_star_conf"] for r in rs], float)
        ax.errorbar(mu, sd, xerr=conf, fmt="o", ms=4, color="C0", ecolor="0.7", elinewidth=1, capsize=0)
        top = max(float(np.nanmax(np.r_[mu, sd])), 1e-12) * 1.08
        ax.plot([0, top], [0, top], "k:", lw=0.8, label="sigma = mu*")
        ax.plot([0, top], [0, 0.1 * top], color="0.6", ls="--", lw=0.8, label="sigma = 0.1 mu*")
        order = np.argsort(-np.nan_to_num(mu))[:8]
        for j in order:
            if mu[j] > 0.02 * top:
                ax.annotate(short_label(rs[j]["parameter"]), (mu[j], sd[j]), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
        u = _unit(name)
        ax.set_xlim(0, top)
        ax.set_ylim(0, top)
        ax.set_xlabel(f"mu* ({u} per unit parameter range)" if u else "mu* (per unit parameter range)")
        ax.set_ylabel(f"sigma ({_unit_label(name)})")
        ax.set_title(f"Morris: {name}  (r = {rs[0]['groups_used']})", fontsize=10)
        ax.legend(fontsize=7, loc="upper left")
        ax.grid(alpha=0.3)
    return _figures(_by_output(rows), stem, draw)


def plot_sobol(rows, stem):
    """First-order S1 and total ST per parameter (largest ST first), with bootstrap intervals."""
    def draw(ax, name, rs):
        st = np.array([r["ST"] for r in rs], float)
        order = np.argsort(-np.nan_to_num(st))[:TOP][::-1]
        y = np.arange(len(order))
        s1 = np.array([rs[j]["S1"] for j in order], float)
        s1c = np.array([rs[j]["S1_conf"] for j in order], float)
        stc = np.array([rs[j]["ST_conf"] for j in order], float)
        ax.barh(y + 0.2, st[order], 0.4, xerr=stc, color="C1", label="total ST", error_kw={"lw": 0.8})
        ax.barh(y - 0.2, s1, 0.4, xerr=s1c, color="C0", label="first order S1", error_kw={"lw": 0.8})
        ax.set_yticks(y, [short_label(rs[j]["parameter"]) for j in order], fontsize=7)
        ax.set_xlabel("fraction of output variance (dimensionless)")
        ax.set_ylabel("parameter")
        ax.set_title(f"Sobol: {name}  (N = {rs[0]['groups_used']})", fontsize=10)
        ax.axvline(0, color="k", lw=0.6)
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(alpha=0.3, axis="x")
    return _figures(_by_output(rows), stem, draw, height=max(4.4, 0.28 * min(TOP, _n(rows)) + 1.2))


def _n(rows):
    return len({r["parameter"] for r in rows})


def plot_tornado(rows, stem):
    """Local elasticities (relative change of the output per relative change of the parameter),
    largest |e| on top; outputs that are 0 at the nominal point show the linearized change over
    each parameter's range instead (said on the axis)."""
    def draw(ax, name, rs):
        e = np.array([r["elasticity"] for r in rs], float)
        label = "elasticity (dy/y) / (dp/p) (dimensionless)"
        if not np.any(np.isfinite(e)):
            e = np.array([r["range_effect"] for r in rs], float)
            label = (f"change over the parameter's range ({_unit_label(name)}), linearized:\n"
                     "the output is 0 at the nominal point")
        order = np.argsort(-np.abs(np.nan_to_num(e)))[:TOP][::-1]
        y = np.arange(len(order))
        vals = e[order]
        ax.barh(y, vals, 0.7, color=["C3" if v < 0 else "C0" for v in vals])
        neg = [float(rs[j].get("nominal_value", np.nan)) < 0 for j in order]
        ax.set_yticks(y, [short_label(rs[j]["parameter"]) + (" (p0<0)" if n else "") for j, n in zip(order, neg)],
                      fontsize=7)
        ax.axvline(0, color="k", lw=0.6)
        if any(neg):
            label += "\n(p0<0: a negative nominal value flips the sign against dy/dp)"
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel("parameter")
        y0 = rs[0]["nominal_output"]
        ax.set_title(f"local: {name} = {y0:.4g} {_unit(name)}".rstrip(), fontsize=10)
        ax.grid(alpha=0.3, axis="x")
    return _figures(_by_output(rows), stem, draw, height=max(4.4, 0.28 * min(TOP, _n(rows)) + 1.2))
