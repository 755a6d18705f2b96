"""The tiny 2D case every CLI test starts from, and ``mtled`` run as a user runs it: a fresh process."""
import os
import subprocess
import sys

CASE = """
[image]
path = "img.npy"
spacing = [1.0, 1.0]

[classes]
init = [0.5, 0.1, 0.9]

[discretisation]
node_spacing = 4.0
cell_size = 3.0

[loading]
type = "craniotomy"
centre = [64.0, 28.0]
radius = 15.0
depth = 3.0

[solver]
max_steps = 4000
log_every = 200
"""


def mtled_env(**extra):
    """The environment a test's ``mtled`` process runs in: Taichi's banner and version check off."""
    return dict(os.environ, TI_SKIP_VERSION_CHECK="ON", ENABLE_TAICHI_HEADER_PRINT="0", **extra)


def mtled(*args, cwd=None):
    """``python -m fuzzy_mtled.app ARGS`` in a fresh process: its CompletedProcess (text stdout/stderr)."""
    return subprocess.run([sys.executable, "-m", "fuzzy_mtled.app", *args], capture_output=True, text=True,
                          cwd=cwd, env=mtled_env(), timeout=300)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_listening(port: int, proc, seconds: float = 30) -> bool:
    """Whether something listens on 127.0.0.1:``port`` within ``seconds``, while ``proc`` runs."""
    import socket
    import time

    deadline = time.time() + seconds
    while time.time() < deadline and proc.poll() is None:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return True
        except OSError:
            time.sleep(0.2)
    return False


def stop(proc, sig) -> None:
    """Send ``sig`` to ``proc`` and wait for it (20 s, then SIGKILL): a test never leaves a server running."""
    proc.send_signal(sig)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
