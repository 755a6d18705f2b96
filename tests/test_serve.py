"""`mtled serve`: OpenIGTLink over loopback with a pyigtl client."""
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _status(client, timeout=300.0) -> str:
    msg = client.wait_for_message("status", timeout=timeout)
    assert msg is not None, "no status"
    return msg.string


def _points(a):
    return np.concatenate([a, np.zeros((len(a), 1))], axis=1) if a.shape[1] == 2 else a


@pytest.mark.slow
def test_serve_answers_updates_warm_and_survives_errors_and_disconnects(tmp_path, taichi_f64):
    """The 2D demo served: its craniotomy's surface as preop / intraop points, sent twice. The second answer is
    warm (fewer steps) and equals a fresh solve of the same loading within 0.01 mm; a bad update gets an error
    STRING and the server stays up; a client that leaves mid-solve leaves it ready for the next; SIGINT ends it,
    and --record has logged every update."""
    from fuzzy_mtled.app.api import demo_case, open_case

    m = open_case(demo_case())
    ref = m.solve()
    loaded = ref.model.loading.loaded
    pre = ref.model.nodes[loaded]
    now = pre + ref.node_displacement[loaded]
    fresh = m.solve(surface_displacements=(pre, now - pre), from_rest=True)
    expect = np.nan_to_num(m.image.to_input(fresh.field))

    port = _free_port()
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", ENABLE_TAICHI_HEADER_PRINT="0")
    proc = subprocess.Popen([sys.executable, "-m", "fuzzy_mtled.app", "serve", demo_case(), "--port", str(port),
                             "--record", str(tmp_path / "serve.rrd")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env,
                            # Ctrl-C's default action, whatever this process inherited (a background job starts with
                            # SIGINT ignored, and so would the server)
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert proc.stdout.readline().startswith("ready"), proc.stderr.read()
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
        client.send_message(pyigtl.PointMessage(_points(pre), device_name="preop"))
        steps = []
        for _ in range(2):
            client.send_message(pyigtl.PointMessage(_points(now), device_name="intraop"))
            text = _status(client)
            assert text.startswith("converged"), text
            steps.append(int(text.split("steps=")[1].split()[0]))
        assert steps[1] < steps[0], steps
        image = client.wait_for_message("displacement", timeout=10)
        got = np.swapaxes(image.image, 0, 2)[:, :, 0, :2]  # (k, j, i, c) -> the input's (i, j) slice, x and y
        assert np.abs(got - expect.reshape(got.shape)).max() <= 0.01
        assert client.wait_for_message("warped", timeout=10) is not None
        # an update that does not pair up: an error, and the server still answers
        client.send_message(pyigtl.PointMessage(_points(now[:3]), device_name="intraop"))
        assert _status(client).startswith("error: intraop has 3 points")
        # a blade's TRANSFORM, and this case has no retraction stage
        client.send_message(pyigtl.TransformMessage(np.eye(4), device_name="blade"))
        assert _status(client) == "error: blade: this case has no retraction stage"
        # a client that leaves mid-solve
        client.send_message(pyigtl.PointMessage(_points(now + [0.5, 0.0]), device_name="intraop"))
        time.sleep(0.5)
        client.stop()
        again = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
        again.send_message(pyigtl.PointMessage(_points(pre), device_name="preop"))
        again.send_message(pyigtl.PointMessage(_points(now), device_name="intraop"))
        assert _status(again).startswith("converged")
        again.stop()
    finally:
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=60)
    assert rc == 130
    import rerun as rr

    rec = rr.chunk.RrdReader(str(tmp_path / "serve.rrd"))
    assert rec.stream().filter(content="/update").to_chunks()
