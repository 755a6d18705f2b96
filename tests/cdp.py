"""A minimal Chrome DevTools Protocol client on the standard library: one WebSocket (RFC 6455, masked text
frames out, unmasked frames in), one call at a time, events skipped."""
import base64
import io
import json
import os
import shutil
import socket
import struct
import subprocess
import time
import urllib.request

import numpy as np

from tests.runner import free_port

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


class CDP:
    """``call(method, **params)`` -> the result of one DevTools method on the target at ``ws_url``."""

    def __init__(self, ws_url, timeout=30):
        host, rest = ws_url[len("ws://"):].split("/", 1)
        h, p = host.split(":")
        self.s = socket.create_connection((h, int(p)), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.s.sendall((f"GET /{rest} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        resp = b""
        while b"\r\n\r\n" not in resp:
            resp += self.s.recv(4096)
        assert b" 101 " in resp.split(b"\r\n")[0], resp
        self.buf = resp.split(b"\r\n\r\n", 1)[1]
        self.n = 0

    def _recv(self, k):
        while len(self.buf) < k:
            chunk = self.s.recv(1 << 16)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        out, self.buf = self.buf[:k], self.buf[k:]
        return out

    def _frame(self):
        b0, b1 = self._recv(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._recv(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._recv(8))[0]
        return b0 & 0x0F, self._recv(n)

    def call(self, method, **params):
        self.n += 1
        data = json.dumps({"id": self.n, "method": method, "params": params}).encode()
        head = bytes([0x81])
        if len(data) < 126:
            head += bytes([0x80 | len(data)])
        elif len(data) < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", len(data))
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", len(data))
        mask = os.urandom(4)
        self.s.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))
        msg = b""
        while True:
            op, payload = self._frame()
            msg += payload
            if op in (0x1, 0x0):
                try:
                    m = json.loads(msg)
                except ValueError:
                    continue  # a fragmented message: read on
                msg = b""
                if m.get("id") == self.n:
                    return m.get("result", m)


def screenshot(url: str, seconds: float, path) -> np.ndarray:
    """(H, W, 3) uint8: the page at ``url`` after ``seconds`` of real time (the viewer streams the recording in
    and draws it over several frames), also saved as PNG to ``path``."""
    from PIL import Image

    port = free_port()
    chrome = subprocess.Popen([CHROMIUM, "--headless=new", "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
                               "--enable-unsafe-swiftshader", f"--remote-debugging-port={port}", "--window-size=1400,900",
                               "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        tabs = None
        for _ in range(150):
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=2))
                break
            except OSError:
                time.sleep(0.2)
        assert tabs, "chromium's DevTools endpoint did not come up"
        page = CDP([t for t in tabs if t["type"] == "page"][0]["webSocketDebuggerUrl"])
        page.call("Page.enable")
        page.call("Page.navigate", url=url)
        time.sleep(seconds)
        png = base64.b64decode(page.call("Page.captureScreenshot", format="png")["data"])
    finally:
        chrome.kill()
        chrome.wait()
    path.write_bytes(png)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
