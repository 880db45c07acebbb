"""One look for every figure: a fixed colour and line style per ligament bundle, muscle and contact
series, keyed by name, and the names a researcher reads in a legend.

A series keeps its style whatever else is drawn beside it: the style is looked up by name, never by
the position of the series among those shown, so a bundle has the same colour in every panel and
every figure, and dropping a series (one that carries no force) never shifts the others.

Within a family (bundles, muscles, contact forces) every name has its own colour (tab20, the ten
strong colours first, then the ten light ones); the families differ in line style (bundles solid,
muscles dashed, contact and patellar-ligament forces dash-dotted), so no two names of any family share
a (colour, line style) pair.
"""

from __future__ import annotations

from dataclasses import dataclass

# Kim (1998)'s twelve bundles and the popliteofibular ligament of the 13-bundle knee, with the strands
# of Lenhart et al. (2015) each one lumps (ACLam, ACLpl, PCLal, PCLpm, MCLs, MCLd, MCLp, LCL, pCAP, PFL).
BUNDLE_LABELS = {
    "aAC": "anteromedial ACL",
    "pAC": "posterolateral ACL",
    "aPC": "anterolateral PCL",
    "pPC": "posteromedial PCL",
    "aMC": "anterior superficial MCL",
    "cMC": "central superficial MCL",
    "pMC": "posterior superficial MCL",
    "aCM": "deep MCL",
    "pCM": "posterior oblique ligament",
    "LCL": "lateral collateral ligament",
    "mCAP": "medial posterior capsule",
    "lCAP": "lateral posterior capsule",
    "PFL": "popliteofibular ligament",
}

# The 13 muscles of Kim (1998) (OpenSim names of lenhart2015.osim: recfem_r, vasmed_r, ...).
MUSCLE_LABELS = {
    "RF": "rectus femoris",
    "VMED": "vastus medialis",
    "VINT": "vastus intermedius",
    "VLAT": "vastus lateralis",
    "BFSH": "biceps femoris short head",
    "BFLH": "biceps femoris long head",
    "TEN": "semitendinosus",
    "MEM": "semimembranosus",
    "GASLAT": "lateral gastrocnemius",
    "GASMED": "medial gastrocnemius",
    "GRA": "gracilis",
    "SAR": "sartorius",
    "TFL": "tensor fasciae latae",
}

# Contact and patellar-ligament forces, by their CSV column stems.
CONTACT_LABELS = {
    "tf_medial": "medial tibiofemoral contact",
    "tf_lateral": "lateral tibiofemoral contact",
    "tf_total": "tibiofemoral contact, total",
    "pf_medial": "medial patellar facet",
    "pf_lateral": "lateral patellar facet",
    "pf_total": "patellofemoral contact, resultant",
    "patellar_ligament": "patellar ligament",
}

# tab20: the ten strong colours, then their ten light partners
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
          "#bcbd22", "#17becf", "#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5", "#c49c94",
          "#f7b6d2", "#c7c7c7", "#dbdb8d", "#9edae5")
FAMILY_LINESTYLE = {"bundle": "-", "muscle": "--", "contact": "-."}
_FAMILIES = {"bundle": BUNDLE_LABELS, "muscle": MUSCLE_LABELS, "contact": CONTACT_LABELS}

# The force below which a series is left out of a figure and named in its note instead (N).
OMIT_BELOW_N = 1.0


@dataclass(frozen=True)
class SeriesStyle:
    """How one named series is drawn: ``color`` and ``linestyle`` (matplotlib) and its legend ``label``."""
    color: str
    linestyle: str
    label: str

    def kwargs(self) -> dict:
        """Keyword arguments for ``Axes.plot``: color, linestyle, label."""
        return {"color": self.color, "linestyle": self.linestyle, "label": self.label}


def family_of(name: str) -> str:
    """The family of a series name ("bundle", "muscle" or "contact"); a name of no known family is
    taken as a bundle (a user's knee may carry bundles of its own)."""
    for fam, labels in _FAMILIES.items():
        if name in labels:
            return fam
    return "bundle"


def long_name(name: str) -> str:
    """The legend text of a series: the field's words and the short name, e.g. "anteromedial ACL (aAC)",
    "vastus lateralis (VLAT)", "medial tibiofemoral contact"; an unknown name as it is."""
    for fam, labels in _FAMILIES.items():
        if name in labels:
            return labels[name] if fam == "contact" else f"{labels[name]} ({name})"
    return name


def series_style(name: str) -> SeriesStyle:
    """The fixed style of a named bundle, muscle or contact series.

    A known name's style depends on nothing but the name. A name the model does not know (a bundle of a
    user's own parameter file) takes the colours after its family's known names, by a stable hash of the
    name, so it too keeps one style in every figure."""
    fam = family_of(name)
    labels = list(_FAMILIES[fam])
    if name in labels:
        i = labels.index(name)
    else:
        i = len(labels) + sum(ord(c) for c in name) % (len(COLOURS) - len(labels))
    return SeriesStyle(COLOURS[i % len(COLOURS)], FAMILY_LINESTYLE[fam], long_name(name))


def omitted_note(names, threshold_N: float = OMIT_BELOW_N) -> str:
    """The note that names series left out of a panel, e.g. "not shown (< 1 N): LCL, mCAP"; "" for none."""
    names = list(names)
    return f"not shown (< {threshold_N:g} N): {', '.join(names)}" if names else ""


def add_omitted_note(ax, names, threshold_N: float = OMIT_BELOW_N):
    """Write :func:`omitted_note` under the legend area of ``ax`` (small text, lower left inside the
    axes); returns the Text artist, or None when nothing was left out."""
    text = omitted_note(names, threshold_N)
    if not text:
        return None
    return ax.text(0.01, 0.01, _wrap(text, 60), transform=ax.transAxes, fontsize=6.5, va="bottom", ha="left",
                   color="0.3", gid="omitted-note")


def add_source_note(fig, text: str):
    """Write the data source(s) of a figure along its bottom edge, wrapped to the figure's width;
    returns the Text artist."""
    width = max(40, int(17 * fig.get_figwidth()))  # characters of 7-pt text per line
    lines = "\n".join(_wrap(part, width) for part in text.split("\n"))
    return fig.text(0.005, 0.005, lines, fontsize=7, color="0.25", ha="left", va="bottom", gid="source-note")


def _wrap(text, n):
    words, lines, cur = str(text).split(), [], ""
    for w in words:
        if cur and len(cur) + len(w) + 1 > n:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    return "\n".join(lines + [cur])
