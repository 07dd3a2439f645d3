"""The HTML 3D view opens in a real headless browser (Debian's chromium) and draws the map."""

import shutil
import subprocess

import numpy as np
import pytest

from jaxloc.geometry import se3_exp
from jaxloc.viewer import frustum_lines, write_viewer

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _page(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-1, 1, size=(500, 3))
    rgb = rng.uniform(0, 1, size=(500, 3))
    cams = [{"T_world_cam_gt": np.asarray(se3_exp(np.r_[0, 0, -3.0, 0, 0, 0]), float),
             "T_world_cam_est": np.asarray(se3_exp(np.r_[0.01, 0, -3.0, 0, 0.01, 0]), float), "t_err_m": 0.01},
            {"T_world_cam_gt": np.asarray(se3_exp(np.r_[1, 0, -3.0, 0, 0.3, 0]), float),
             "T_world_cam_est": None, "t_err_m": None}]
    path = tmp_path / "viewer.html"
    write_viewer(path, xyz, rgb, cams, title="test scene")
    return path


def test_frustum_apex_is_camera_centre():
    T = np.asarray(se3_exp(np.r_[1.0, 2.0, 3.0, 0.1, 0.2, 0.3]), float)
    lines = np.array(frustum_lines(T, 0.1)).reshape(-1, 2, 3)
    np.testing.assert_allclose(lines[:4, 0], np.broadcast_to(T[:3, 3], (4, 3)), atol=1e-4)
    assert len(lines) == 8


def test_viewer_is_self_contained(tmp_path):
    html = _page(tmp_path).read_text()
    assert "http://" not in html and "https://" not in html  # opens without network
    assert "test scene" in html


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
def test_viewer_draws_in_headless_chromium(tmp_path):
    path = _page(tmp_path)
    profile = tmp_path / "profile"
    dom = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", "--dump-dom", path.as_uri()],
                         capture_output=True, text=True, timeout=120).stdout
    assert "ready: 500 points, 3 cameras" in dom
    shot = tmp_path / "shot.png"
    subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", f"--screenshot={shot}",
                    "--window-size=800,600", path.as_uri()], capture_output=True, timeout=120)
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (600, 800)
    # the background is #111; drawn points and frusta make many brighter pixels
    assert (img.max(axis=2) > 60).mean() > 0.002
