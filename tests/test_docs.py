"""The docs stand alone: every page a reader gets with the repository (README, docs/, the packaged data
notes) points only at files in the repository or at published sources, its links to repository
files resolve, it reads as a description of the model (no issue numbers or "before this rule"), and
the numbers it quotes from the packaged data agree with the data."""

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md"), *(ROOT / "docs" / "validation-data").glob("*.md"),
                *(ROOT / "knee3d" / "data").glob("*.md")])
TOP = ("docs/", "knee3d/", "tests/", "benchmarks/")

# references to files a reader of the repository does not have: the project's shared folder and the
# specification and notes kept beside the repository
OUTSIDE = re.compile(r"\.\./shared|/work/|\bDESIGN\b|STYLE\.md|knee-parameters\.(md|json)")
# a page describes the model as it is; its history lives in git
DIARY = re.compile(r"\b[Ii]ssue \d+|before this rule|earlier versions|the previous calibration|\bthe old\b|\bthe brief\b"
                   r"|[Rr]esearch notes|\bmy (choice|inference)\b")


def _rel(page):
    return page.relative_to(ROOT).as_posix()


def _lines(page):
    return page.read_text(encoding="utf-8").splitlines()


def test_the_pages_are_found():
    names = {_rel(p) for p in PAGES}
    assert {"README.md", "docs/model.md", "docs/status.md", "knee3d/data/isometric-torque-data.md"} <= names


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_no_reference_to_files_outside_the_repository(page):
    bad = [f"{_rel(page)}:{i}: {m.group(0)!r}" for i, line in enumerate(_lines(page), 1)
           for m in [OUTSIDE.search(line)] if m]
    assert not bad, "references outside the repository:\n" + "\n".join(bad)


def _targets(page):
    """(line number, path) of every link to a repository file: markdown links with a relative target,
    and code spans naming a path under docs/, knee3d/, tests/ or benchmarks/."""
    for i, line in enumerate(_lines(page), 1):
        for m in re.finditer(r"\]\(([^)\s]+)\)", line):
            target = m.group(1).split("#")[0]
            if target and not re.match(r"[a-z][a-z0-9+.-]*:", target):
                yield i, (page.parent / target).resolve()
        for m in re.finditer(r"`([^`\s]+)`", line):
            span = m.group(1).rstrip(".,;:")
            if span.startswith(TOP) and not re.search(r"[*<>{}|]", span) and "::" not in span:
                yield i, ROOT / span.split(":")[0]


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_links_to_repository_files_resolve(page):
    missing = [f"{_rel(page)}:{i}: {p}" for i, p in _targets(page) if not p.exists()]
    assert not missing, "links to files that do not exist:\n" + "\n".join(missing)


def test_the_link_check_sees_links(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("[a](missing.md) and `docs/model.md` and `docs/none.md` and [w](https://example.org)\n")
    found = [p for _, p in _targets(page)]
    assert found == [tmp_path / "missing.md", ROOT / "docs/model.md", ROOT / "docs/none.md"]
    assert OUTSIDE.search("see DESIGN section 4") and OUTSIDE.search("`knee-parameters.md` 4.2")
    assert OUTSIDE.search("../shared/data") and not OUTSIDE.search("a shared CLI vocabulary")


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_pages_describe_the_model_not_its_history(page):
    bad = [f"{_rel(page)}:{i}: {m.group(0)!r}" for i, line in enumerate(_lines(page), 1)
           for m in [DIARY.search(line)] if m]
    assert not bad, "diary in a page:\n" + "\n".join(bad)


def test_the_shank_the_docs_quote_is_the_packaged_one(params):
    mass = params.shank.mass_kg
    model = (ROOT / "docs" / "model.md").read_text()
    muscles = (ROOT / "docs" / "muscles.md").read_text()
    assert f"({mass:.2f} kg" in model
    assert f"{mass:.3f} kg" in muscles and f"mass_kg = {mass:g}" in muscles
    com_mm = 1e3 * np.asarray(params.shank.com_m)
    assert "(" + ", ".join(f"{v:.1f}" for v in com_mm) + ") mm" in muscles
    diag = np.asarray(params.shank.inertia_kg_m2)[:3]
    assert ", ".join(f"{v:.4f}" for v in diag) + "\nkg m^2" in muscles or \
        ", ".join(f"{v:.4f}" for v in diag) + " kg m^2" in muscles.replace("\n", " ")


def test_the_torque_targets_are_the_fit_the_data_page_describes():
    """isometric-torque-targets.csv = the Anderson et al. (2007) fit with the coefficients, subject and
    SD that knee3d/data/isometric-torque-data.md states."""
    from knee3d.experiments.isometric import load_torque_targets
    t = load_torque_targets()
    mgh = 68.0 * 9.81 * 1.77
    page = (ROOT / "knee3d" / "data" / "isometric-torque-data.md").read_text()
    for task, (c1, sd, c2, c3) in {"extension": (0.163, 0.040, 1.258, 1.133),
                                   "flexion": (0.087, 0.015, 0.869, 0.522)}.items():
        assert f"| {task} | {c1} +- {sd:.3f} | {c2} | {c3} |" in page
        shape = np.cos(c2 * (np.radians(t[task]["flexion_deg"]) - c3))
        np.testing.assert_allclose(t[task]["mean"], c1 * mgh * shape, atol=0.051)  # the file's 0.1 N m rounding
        np.testing.assert_allclose(t[task]["sd"], sd * mgh * shape, atol=0.051)
