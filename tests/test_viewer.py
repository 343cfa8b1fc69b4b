"""offboard/viewer.py (``lsg view``): the splats' covariances are the map's, and a real browser (headless Chromium)
opening the page shows the map, not an empty canvas."""
import shutil
import socket
import subprocess

import cv2
import numpy as np
import pytest

from offboard.viewer import serve_map, splat_arrays
from onboard.geometry.se3 import make_pose, quat_to_rot
from onboard.splat.gaussians import GaussianMap
from tools.cli import main

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_splat_covariances_are_the_maps_and_the_most_opaque_are_kept():
    q = np.array([[0.9, 0.1, -0.3, 0.2], [1.0, 0.0, 0.0, 0.0]])
    scales = np.array([[0.1, 0.02, 0.05], [0.3, 0.3, 0.3]])
    g = GaussianMap.create(np.zeros((2, 3)), scales, np.full((2, 3), 0.5), np.array([0.3, 0.8]), quats=q)
    a = splat_arrays(g, max_gaussians=2)
    R = quat_to_rot(q[0] / np.linalg.norm(q[0]))
    np.testing.assert_allclose(a["covariances"][0], R @ np.diag(scales[0] ** 2) @ R.T, atol=1e-7)
    np.testing.assert_allclose(a["covariances"][1], np.eye(3) * 0.09, atol=1e-7)
    only = splat_arrays(g, max_gaussians=1)
    assert len(only["centers"]) == 1 and only["opacities"][0, 0] == pytest.approx(0.8)


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (./setup.sh --dev installs it)")
def test_a_headless_browser_shows_the_map(tmp_path):
    n = 4000
    rng = np.random.default_rng(0)
    means = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), np.full(n, 4.0)]
    red = GaussianMap.create(means, np.full(n, 0.08), np.tile([1.0, 0.0, 0.0], (n, 1)), np.full(n, 0.9))
    poses = np.stack([make_pose(np.eye(3), [0.1 * i, 0, 0]) for i in range(5)])
    port = _free_port()
    server = serve_map(red, poses, "127.0.0.1", port, verbose=False)
    red_share = 0.0
    try:
        # A busy machine can spend a short virtual-time budget before the page's scripts and the splats have
        # arrived (the screenshot is then the blank page): try again with a longer budget before failing.
        for attempt, budget_ms in enumerate((15000, 40000, 90000)):
            shot = tmp_path / f"view{attempt}.png"
            subprocess.run([CHROMIUM, "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
                            "--enable-unsafe-swiftshader", "--window-size=800,600",
                            f"--user-data-dir={tmp_path / 'profile'}", f"--virtual-time-budget={budget_ms}",
                            f"--screenshot={shot}", f"http://127.0.0.1:{port}"], capture_output=True, timeout=240)
            image = cv2.imread(str(shot))
            assert image is not None, "no screenshot"
            b, g, r = (image[..., i].astype(int) for i in range(3))
            red_share = ((r > 150) & (g < 90) & (b < 90)).mean()
            if red_share > 0.05:
                break
    finally:
        server.stop()
    assert red_share > 0.05  # the red map fills a good part of the page

def test_view_refuses_a_folder_without_a_map(tmp_path):
    with pytest.raises(SystemExit, match="map.ply does not exist"):
        main(["view", str(tmp_path)])
