"""Figures a researcher can read: one style per bundle, muscle and contact series in every figure,
legend names in the field's words, a unit on every axis, the series left out named on the figure,
and the source of any human or cadaver data plotted.

The figures are inspected as matplotlib Figure objects (Agg backend), built from two solved angles
of the packaged knee and from small synthetic tables with the CSV's column names."""

import re
from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.colors import to_hex

from knee3d.experiments.calibration import LaxityTarget, load_laxity_targets
from knee3d.experiments.columns import state_columns
from knee3d.experiments.isometric import load_torque_targets
from knee3d.experiments.passive import laxity, passive_path
from knee3d.muscle_parameters import MUSCLE_NAMES
from knee3d.outputs import plots, sensitivity_plots
from knee3d.outputs.style import BUNDLE_LABELS, CONTACT_LABELS, MUSCLE_LABELS, long_name, omitted_note, series_style
from knee3d.parameters import LIGAMENT_NAMES

ANGLES = np.array([0.0, 60.0])
CONTACTS = ("tf_medial", "tf_lateral", "tf_total", "pf_medial", "pf_lateral", "pf_total", "patellar_ligament")


# ------------------------------------------------------------------ helpers

def _visible_axes(fig):
    return [ax for ax in fig.axes if ax.get_visible() and ax.axison]


def _named_lines(fig) -> dict:
    """{series name: [(colour, linestyle), ...]} of every line whose label is a known series' legend name."""
    by_label = {long_name(n): n for n in (*BUNDLE_LABELS, *MUSCLE_LABELS, *CONTACT_LABELS)}
    out = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            n = by_label.get(line.get_label())
            if n is not None:
                out.setdefault(n, []).append((to_hex(line.get_color()), line.get_linestyle()))
    return out


def _notes(fig, gid) -> list:
    texts = list(fig.texts) + [t for ax in fig.axes for t in ax.texts]
    return [t.get_text().replace("\n", " ") for t in texts if t.get_gid() == gid]


def _is_categorical(axis) -> bool:
    """An axis whose tick labels are words (the parameter names of a bar chart)."""
    labels = [t.get_text() for t in axis.get_ticklabels() if t.get_text()]
    return bool(labels) and not all(re.fullmatch(r"[\-\u2212+0-9.e ]+", s) for s in labels)


def _assert_units(fig, name):
    fig.canvas.draw()  # tick labels exist once drawn
    for ax in _visible_axes(fig):
        for axis, label in ((ax.xaxis, ax.get_xlabel()), (ax.yaxis, ax.get_ylabel())):
            assert label.strip(), f"{name}: an axis of {ax.get_title()!r} has no label"
            if not _is_categorical(axis):
                assert re.search(r"\([^()]+\)", label), f"{name}: {label!r} ({ax.get_title()!r}) has no unit"


# ------------------------------------------------------------------ figures from the packaged knee

def _sweep_rows(names_zero=()):
    """Two synthetic rows of a sweep table (the CSV's columns), with the series ``names_zero`` at 0 N."""
    rows = []
    for i, f in enumerate(ANGLES):
        r = {"flexion_deg": f, "converged": "True", "torque_Nm": 50.0 + i}
        for j, m in enumerate(MUSCLE_NAMES):
            r[f"mus_{m}_N"] = 0.0 if m in names_zero else 10.0 + j + i
        for c in CONTACTS:
            r[f"{c}_N"] = 0.0 if c in names_zero else 200.0 + i
        for b in (*LIGAMENT_NAMES, "PFL"):
            r[f"lig_{b}_N"] = 0.0 if b in names_zero else 5.0 + i
        rows.append(r)
    return rows


@pytest.fixture(scope="module")
def figures(knee):
    """{figure name: Figure} of every figure the package draws, from tiny inputs."""
    unloaded = passive_path(knee, ANGLES)
    lax = laxity(knee, "anterior", 100.0, ANGLES, unloaded=unloaded)
    targets = load_laxity_targets()
    rows = [state_columns(knee, r) for r in unloaded.results]
    torque = load_torque_targets()
    tables = {"extension": _sweep_rows(("LCL", "BFSH", "pf_lateral")), "flexion": _sweep_rows(("RF", "aAC"))}
    cal = SimpleNamespace(targets=[t for t in targets if t.test == "anterior"])
    lax_all = [t for t in targets if t.test in ("anterior", "varus")]
    mcal = SimpleNamespace(targets=torque, angles=ANGLES, before={"extension": [20.0, 150.0], "flexion": [90, 80]},
                           after={"extension": [25.0, 160.0], "flexion": [92, 85]})
    return {
        "laxity": plots.laxity_figure(lax, targets, knee.ligaments.names),
        "passive": plots.passive_figure(rows),
        "calibration": plots.calibration_figure(cal, lax_all, np.ones(len(lax_all)), np.ones(len(lax_all))),
        "torque-angle": plots.torque_figure(tables, torque),
        "forces": plots.sweep_forces_figure(tables),
        "muscle-calibration": plots.muscle_calibration_figure(mcal),
        **_sensitivity_figures(),
    }


def _sensitivity_figures():
    """The Morris, Sobol and tornado figures of two outputs and three parameters (synthetic indices),
    caught before they are written."""
    rows = []
    for out in ("max(lig_aAC_N)", "mean(lig_pAC_strain)"):
        for j, p in enumerate(("ligaments.aAC.reference_strain", "ligaments.pAC.stiffness", "muscles.RF.max_isometric_force")):
            rows.append({"output": out, "parameter": p, "mu_star": 1.0 + j, "sigma": 0.5 * j, "mu_star_conf": 0.1,
                         "groups_used": 4, "S1": 0.2 * j, "S1_conf": 0.05, "ST": 0.3 * j, "ST_conf": 0.05,
                         "elasticity": 0.4 - j, "range_effect": 1.0, "nominal_value": 1.0, "nominal_output": 3.0,
                         "status": "ok"})
    caught = {}
    save = sensitivity_plots.save_figure

    def keep(fig, path, **kw):
        caught[path.stem] = fig
        return path

    sensitivity_plots.save_figure = keep
    try:
        sensitivity_plots.plot_morris(rows, _stem("morris"))
        sensitivity_plots.plot_sobol(rows, _stem("sobol"))
        sensitivity_plots.plot_tornado(rows, _stem("tornado"))
    finally:
        sensitivity_plots.save_figure = save
    return caught


def _stem(name):
    from pathlib import Path
    return Path("/nonexistent") / name


# ------------------------------------------------------------------ the style map

def test_every_series_name_has_its_own_style_and_a_field_name():
    names = [*LIGAMENT_NAMES, "PFL", *MUSCLE_NAMES, *CONTACTS]
    styles = [(series_style(n).color, series_style(n).linestyle) for n in names]
    assert len(set(styles)) == len(names), "two series share a colour and line style"
    for family in (BUNDLE_LABELS, MUSCLE_LABELS):
        colours = [series_style(n).color for n in family]
        assert len(set(colours)) == len(colours), "two names of one family share a colour"
    assert set(MUSCLE_LABELS) == set(MUSCLE_NAMES) and set(LIGAMENT_NAMES) <= set(BUNDLE_LABELS)
    assert long_name("aAC") == "anteromedial ACL (aAC)"
    assert long_name("VLAT") == "vastus lateralis (VLAT)"
    assert long_name("tf_medial") == "medial tibiofemoral contact"
    # a bundle of a user's own file keeps one style too
    assert series_style("myLig") == series_style("myLig") and series_style("myLig").label == "myLig"


def test_each_name_is_drawn_in_its_one_style_in_every_figure(figures):
    seen = {}
    for name, fig in figures.items():
        for series, used in _named_lines(fig).items():
            want = (to_hex(series_style(series).color), series_style(series).linestyle)
            assert set(used) == {want}, f"{name}: {series} drawn as {used}, not {want}"
            seen.setdefault(series, set()).add(name)
    # the shared style is exercised across figures: bundles in laxity, passive and forces; muscles in forces
    assert {"laxity", "passive", "forces"} <= seen["aMC"]
    assert "forces" in seen["VLAT"] and "passive" in seen["tf_medial"] and "forces" in seen["tf_medial"]


def test_every_axis_has_a_label_with_its_unit(figures):
    for name, fig in figures.items():
        _assert_units(fig, name)


def test_legends_use_the_fields_names(figures):
    labels = {t.get_text() for ax in figures["forces"].axes if ax.get_legend() for t in ax.get_legend().get_texts()}
    assert "vastus lateralis (VLAT)" in labels and "posterolateral ACL (pAC)" in labels
    assert not any(re.fullmatch(r"(mus|lig)_\w+", s) or s.endswith("_N") for s in labels), labels


def test_series_under_1_N_are_left_out_and_named(figures):
    fig = figures["forces"]
    notes = _notes(fig, "omitted-note")
    assert any("not shown (< 1 N): BFSH" in n for n in notes), notes
    assert any("LCL" in n for n in notes) and any("RF" in n for n in notes) and any("aAC" in n for n in notes)
    assert any("pf_lateral" in n for n in notes)
    # left out means not drawn, in that row of panels only
    row_ext, row_flex = fig.axes[:4], fig.axes[4:]
    assert long_name("BFSH") not in {ln.get_label() for ax in row_ext for ln in ax.get_lines()}
    assert long_name("BFSH") in {ln.get_label() for ax in row_flex for ln in ax.get_lines()}
    assert omitted_note([]) == ""
    # every drawn series of the laxity panel carries 1 N or more, every other bundle is named
    lax = figures["laxity"].axes[1]
    drawn = {ln.get_label() for ln in lax.get_lines()}
    note = " ".join(_notes(figures["laxity"], "omitted-note"))
    for b in LIGAMENT_NAMES:
        assert (long_name(b) in drawn) != (re.search(rf"\b{b}\b", note) is not None), b


def test_data_sources_are_on_the_figures(figures):
    for name in ("torque-angle", "muscle-calibration"):
        note = " ".join(_notes(figures[name], "source-note"))
        assert "Anderson, Madigan & Nussbaum 2007" in note and "C1" in note and "68 kg" in note, note
        bands = [c.get_label() for ax in figures[name].axes for c in ax.collections]
        assert bands and all("C1" in b for b in bands), bands
    for name in ("laxity", "calibration"):
        assert "Schmitz & Piovesan 2016" in " ".join(_notes(figures[name], "source-note")), name


def test_a_users_data_are_named_by_their_own_file(tmp_path):
    path = tmp_path / "my-torques.csv"
    path.write_text("flexion_deg,extension_mean_Nm,extension_sd_Nm,flexion_mean_Nm,flexion_sd_Nm\n"
                    "0,30,5,90,10\n90,150,20,60,8\n")
    band, note = plots.torque_data_note(load_torque_targets(path)["extension"])
    assert "my-torques.csv" in note and "Anderson" not in band
    mine = [LaxityTarget("anterior", 30.0, 100.0, 5.0, 1.0, "mm", "my own rig, 2024")]
    assert plots.laxity_data_note(mine) == "cadaver data: my own rig, 2024"
