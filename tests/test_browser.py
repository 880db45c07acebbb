"""The exported static page rendered by a real browser (headless Chromium, software WebGL).

Skipped only when no Chromium is installed (``.ci/run`` installs Debian's ``chromium``). The scene is
exported without its legend (whose colour swatches would otherwise pass the colour checks), and the
checks are calibrated against an empty page: a blank canvas must fail them.
"""

import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image

from knee3d.experiments.isometric import isometric_sweep
from knee3d.isometric import IsometricKnee, IsometricTask
from knee3d.muscle_parameters import load_muscle_set
from knee3d.outputs import viewer as V
from knee3d.parameters import load_parameters
from knee3d.patellofemoral import load_patellofemoral

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium browser installed (apt-get install chromium)")
SIZE = (900, 700)
GUI_BAR_PX = 24


def screenshot(page, out, tmp_path, fragment=""):
    """PNG of ``page`` as headless Chromium renders it (fresh profile, no background networking)."""
    profile = tmp_path / f"profile-{out.stem}"
    cmd = [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
           "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", "--no-first-run", "--disable-quic", "--hide-scrollbars", f"--user-data-dir={profile}",
           f"--window-size={SIZE[0]},{SIZE[1]}", "--virtual-time-budget=6000", f"--screenshot={out}",
           page.resolve().as_uri() + fragment]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and out.exists(), proc.stderr[-2000:]
    img = np.asarray(Image.open(out).convert("RGB"), dtype=float)
    assert img.shape[:2] == (SIZE[1], SIZE[0])
    return img[GUI_BAR_PX:]  # below meshcat's "Open Controls" bar


def color_pixels(img, rgb, tol=0.18):
    """Pixels whose chromaticity (colour direction) is within ``tol`` of ``rgb``'s and which are not
    near-white: robust to the Lambert shading, which scales the colour."""
    c = np.asarray(rgb, float) + 1e-3
    c /= np.linalg.norm(c)
    norm = np.linalg.norm(img, axis=2) + 1e-9
    cos = (img @ c) / norm
    return int(np.count_nonzero((cos > 1 - tol * tol / 2) & (img.min(axis=2) < 200)))


@pytest.fixture(scope="module")
def knee():
    return IsometricKnee(load_parameters(), load_muscle_set(), load_patellofemoral())


@pytest.fixture(scope="module")
def sweep(knee):
    results = isometric_sweep(knee, IsometricTask("extension"), [60.0, 90.0]).results
    assert all(r.converged for r in results)
    return results


def test_static_page_renders_the_scene(knee, sweep, tmp_path):
    scene = V.KneeScene(knee, camera="joint").show(sweep[0])
    page = scene.save_html(tmp_path / "scene.html", legend=False)
    empty = V.KneeScene(knee, meshes=[])  # the same page, its only body (the schematic shank) deleted
    empty.viewer["knee3d/bodies"].delete()
    blank = empty.save_html(tmp_path / "empty.html", legend=False)

    img = screenshot(page, tmp_path / "scene.png", tmp_path)
    ref = screenshot(blank, tmp_path / "empty.png", tmp_path)
    drawn = np.any(np.abs(img - 255.0) > 12, axis=2).mean()
    drawn_ref = np.any(np.abs(ref - 255.0) > 12, axis=2).mean()
    assert drawn_ref < 0.02, "the empty page is not a white canvas: the check below would mean nothing"
    assert drawn > 0.10, f"only {100 * drawn:.1f} % of the canvas is drawn"
    # the objects' own colours are on screen (and not on the empty page): contact force arrows, active
    # muscles, the patellar ligament (the most loaded band); the bones are the bulk of the drawn area
    for name, rgb in (("TF force", V.TF_FORCE_COLOR), ("PF force", V.PF_FORCE_COLOR),
                      ("active muscle", V.MUSCLE_COLORS[-1]), ("patellar ligament", V.LIGAMENT_COLORS[-1])):
        n, n_ref = color_pixels(img, rgb), color_pixels(ref, rgb)
        assert n >= 40 and n_ref < 5, f"{name}: {n} pixels (empty page: {n_ref})"  # 40 px: a short arrow


def test_animation_steps_in_the_browser(knee, sweep, tmp_path):
    """The page of a sweep opens on its first angle; ``#frame=1`` steps the animation to the second
    (bodies moved by the recorded tracks, the other angle's forces hidden)."""
    page = V.KneeScene(knee, camera="lateral").animate(sweep).save_html(tmp_path / "sweep.html", legend=False)
    first = screenshot(page, tmp_path / "f0.png", tmp_path)
    second = screenshot(page, tmp_path / "f1.png", tmp_path, "#frame=1")
    changed = np.any(np.abs(first - second) > 30, axis=2).mean()
    assert changed > 0.02, f"stepping changed only {100 * changed:.2f} % of the pixels"
