"""The web viewer in a real browser: `mtled view --web` serves a run's recording, headless Chromium (Debian's
package; skipped where it is missing) opens the printed address, and its screenshot shows the blueprint's views
with the data drawn in them."""
import signal
import subprocess
import sys

import pytest

from tests.cdp import CHROMIUM, screenshot
from tests.runner import free_port, mtled, mtled_env, stop


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium (Debian: apt-get install chromium)")
def test_the_web_viewer_shows_the_run(tiny, tmp_path):
    out = tmp_path / "run"
    p = mtled("run", str(tiny / "case.toml"), "--out", str(out), "--quiet", "--set", "solver.tolerance=0.05")
    assert p.returncode == 0, p.stderr
    port = free_port()
    view = subprocess.Popen([sys.executable, "-m", "fuzzy_mtled.app", "view", str(out / "recording.rrd"), "--web", "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=mtled_env())
    try:
        url = view.stdout.readline().split(" at ", 1)[1].split()[0]
        shot = screenshot(url, 20.0, tmp_path / "viewer.png")
    finally:
        stop(view, signal.SIGTERM)
    rgb = shot.astype(int)
    # the viewer's own chrome is white and greys; the data are colours: |u| and the node cloud in turbo (its red
    # end at the craniotomy, blue over most of the brain), the convergence curves in their two colours
    saturation = rgb.max(axis=-1) - rgb.min(axis=-1)
    red = (rgb[..., 0] > 150) & (rgb[..., 1] < 90) & (rgb[..., 2] < 90)
    blue = (rgb[..., 2] > 150) & (rgb[..., 0] < 120)
    assert (saturation > 80).mean() > 0.03, f"no data drawn (see {tmp_path / 'viewer.png'})"
    assert red.sum() > 50 and blue.sum() > 2000, (red.sum(), blue.sum(), str(tmp_path / "viewer.png"))
    # the views are laid out side by side: colour in the left (convergence, model) and the right (images) halves
    h, w = saturation.shape
    assert (saturation[:, : w // 3] > 80).mean() > 0.01 and (saturation[:, w // 3:] > 80).mean() > 0.01
