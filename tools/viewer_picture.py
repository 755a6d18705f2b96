"""docs/web-viewer.png: the demo's recording in rerun's web viewer, as headless Chromium shows it (after
`make demo`; needs Chromium, e.g. Debian's `chromium` package)."""
import pathlib
import signal
import subprocess
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from tests.cdp import free_port, screenshot  # noqa: E402

port = free_port()
view = subprocess.Popen([sys.executable, "-m", "fuzzy_mtled.app", "view", "out/demo/recording.rrd", "--web", "--port", str(port)],
                        stdout=subprocess.PIPE, text=True)
try:
    url = view.stdout.readline().split(" at ", 1)[1].split()[0]
    screenshot(url, 25.0, pathlib.Path("docs/web-viewer.png"))
finally:
    view.send_signal(signal.SIGTERM)
    view.wait(timeout=20)
