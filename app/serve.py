"""``mtled serve``: the operating-room loop over OpenIGTLink. The case opens once (api.open_case); then each update of
intraoperative surface points is solved from the last equilibrium and answered with the displacement and the warped
image as IMAGE messages and a STRING status. One client at a time, on 127.0.0.1; the message classes are pyigtl's,
the socket loop is this module's (a client that disconnects mid-solve leaves the server ready for the next).

Messages in: POINT or POLYDATA named ``preop`` (surface points of the preoperative image, world mm) and, with the
same number of points, ``intraop`` (where they are now); each ``intraop`` is an update. A TRANSFORM named ``blade``
(the retractor's pose from its start in the case, a translation) is an update of the case's retraction stage
(api.OpenCase.solve's ``blade``). Out: IMAGE ``displacement``
(components x, y, z in world mm, on the input's grid and affine), IMAGE ``warped`` and STRING ``status``:
``converged steps=N seconds=S`` or ``error: ...``.
"""
from __future__ import annotations

import socket
import struct
import sys
import time

import numpy as np

from fuzzy_mtled.preprocessing import InputError
from fuzzy_mtled.taichi_kernels.relax import SolveFailed


HEADER_BYTES = 58  # an OpenIGTLink header
POLL_S = 0.5  # how often a waiting server looks up from accept (Ctrl-C)


def _receive(conn: socket.socket, n: int) -> bytes | None:
    """Exactly n bytes, or None when the client has gone."""
    buf = b""
    while len(buf) < n:
        try:
            chunk = conn.recv(n - len(buf))
        except (ConnectionError, OSError):
            return None
        if not chunk:
            return None
        buf += chunk
    return buf


def read_message(conn: socket.socket):
    """The next message from ``conn`` (a pyigtl message; None for a type pyigtl does not know), or raise EOFError
    when the client has gone."""
    import pyigtl

    head = _receive(conn, HEADER_BYTES)
    if head is None:
        raise EOFError
    fields = pyigtl.MessageBase.parse_header(head)
    body = _receive(conn, fields["body_size"])
    if body is None:
        raise EOFError
    msg = pyigtl.MessageBase.create_message(fields["message_type"])
    if not msg:
        return None
    msg.unpack(fields, body)
    return msg


def points_of(msg) -> np.ndarray:
    """(n, 3) mm: a POINT message's positions or a POLYDATA message's points."""
    pts = msg.positions if msg.message_type == "POINT" else msg.points
    return np.atleast_2d(np.asarray(pts, np.float64)).reshape(-1, 3)


def image_message(name: str, volume: np.ndarray, affine: np.ndarray):
    """An IMAGE message of ``volume`` (i, j, k[, components]) on ``affine`` (4 x 4, voxel index -> world mm, RAS)."""
    import pyigtl

    kji = np.swapaxes(np.asarray(volume, np.float32), 0, 2)  # pyigtl's axes: (k, j, i[, components])
    return pyigtl.ImageMessage(np.ascontiguousarray(kji), ijk_to_world_matrix=np.asarray(affine, np.float64),
                               world_coordinate_system="ras", device_name=name)


def _affine4(a: np.ndarray) -> np.ndarray:
    """A 2D case's 3 x 3 affine as the 4 x 4 of its one-slice volume (z unchanged); a 4 x 4 as it is."""
    a = np.asarray(a, np.float64)
    if a.shape == (4, 4):
        return a
    out = np.eye(4)
    out[:2, :2], out[:2, 3] = a[:2, :2], a[:2, 2]
    return out


class Server:
    """The opened case and its update loop (:meth:`handle` one client; :func:`serve` the sockets)."""

    def __init__(self, opened, recorder=None, log=None):
        self.opened = opened
        self.preop = None
        self.updates = 0
        self.recorder = recorder
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))

    def answer(self, msg) -> list:
        """The messages that answer ``msg`` (none for one that is not an update)."""
        import pyigtl

        kind, name = msg.message_type, msg.device_name
        if kind in ("POINT", "POLYDATA") and name == "preop":
            self.preop = points_of(msg)
            return []
        if kind in ("POINT", "POLYDATA") and name == "intraop":
            return self.update(points_of(msg))
        if kind == "TRANSFORM" and name == "blade":
            return self.solved(lambda: self.opened.solve(blade=np.asarray(msg.matrix, np.float64)))
        return [self.status(f"error: {kind} {name!r}: send POINT or POLYDATA messages named preop and intraop, "
                            "or a TRANSFORM named blade")]

    def status(self, text: str):
        import pyigtl

        return pyigtl.StringMessage(text, device_name="status")

    def update(self, now: np.ndarray) -> list:
        d = self.opened.image.dim
        if self.preop is None:
            return [self.status("error: intraop points before any preop points")]
        if len(now) != len(self.preop):
            return [self.status(f"error: intraop has {len(now)} points, preop {len(self.preop)}: they must pair up")]
        return self.solved(lambda: self.opened.solve(surface_displacements=(self.preop[:, :d], (now - self.preop)[:, :d])))

    def solved(self, solve) -> list:
        """The answer to an update: ``solve()``'s displacement, warped image and status, or its error."""
        d = self.opened.image.dim
        t0 = time.perf_counter()
        try:
            sol = solve()
        except (InputError, SolveFailed) as exc:
            return [self.status(f"error: {exc}")]
        seconds = time.perf_counter() - t0
        self.updates += 1
        from .run import as_volume

        image = self.opened.image
        field = as_volume(np.nan_to_num(image.to_input(sol.field)), d)
        if d == 2:  # x, y and a zero z: one vector image for 2D and 3D cases
            field = np.concatenate([field, np.zeros(field.shape[:-1] + (1,))], axis=-1)
        affine = _affine4(image.output_affine)
        text = f"converged steps={sol.steps} seconds={seconds:.3f}"
        if self.recorder is not None:
            self.recorder.update(self.updates, sol.field, sol.warped, text)
        self.log(f"update {self.updates}: {text}")
        warped = as_volume(image.to_input(sol.warped), d)
        return [image_message("displacement", field, affine), image_message("warped", warped, affine), self.status(text)]

    def handle(self, conn: socket.socket) -> None:
        """Answer one client's messages until it goes."""
        while True:
            try:
                msg = read_message(conn)
            except EOFError:
                return
            except (ValueError, struct.error) as exc:  # a malformed message: the stream cannot be trusted after it
                self._send(conn, [self.status(f"error: unreadable message ({exc})")])
                return
            replies = [self.status("error: a message type this server does not read")] if msg is None else self.answer(msg)
            if not self._send(conn, replies):
                return

    def _send(self, conn, messages) -> bool:
        try:
            for m in messages:
                conn.sendall(m.pack())
        except (ConnectionError, OSError):
            return False  # gone mid-solve: the next client gets the server ready
        return True


def serve(opened, port: int, recorder=None, ready=None) -> None:
    """Listen on 127.0.0.1:``port`` and answer clients one after another until interrupted (KeyboardInterrupt
    propagates). ``ready``: called once listening."""
    server = Server(opened, recorder)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", port))
        sock.listen(1)
        sock.settimeout(POLL_S)
        if ready is not None:
            ready()
        while True:
            try:
                conn, _ = sock.accept()
            except socket.timeout:
                continue
            with conn:
                conn.settimeout(None)
                server.handle(conn)
