"""Debian's chromium, headless with software GL, driven over the DevTools protocol (a real
browser loading the viewer, for the system tests)."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any, Self

import httpx
import websockets.sync.client

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
NO_CHROMIUM = "Debian's chromium is not installed (.ci/run installs it)"


class HeadlessChromium:
    """One headless Chromium showing `url`; `evaluate` and `screenshot_png` ask its page."""

    def __init__(self, url: str, start_timeout_s: float = 120.0) -> None:
        self.url = url
        self.start_timeout_s = start_timeout_s
        self._profile = tempfile.mkdtemp(prefix="sopra-chromium-")
        self._proc: subprocess.Popen[bytes] | None = None
        self._ws: websockets.sync.client.ClientConnection | None = None
        self._n = 0

    def __enter__(self) -> Self:
        assert CHROMIUM is not None, NO_CHROMIUM
        self._proc = subprocess.Popen(
            [
                *[CHROMIUM, "--headless", "--no-sandbox", "--use-gl=swiftshader"],
                *["--enable-unsafe-swiftshader", "--disable-background-networking"],
                *["--disable-component-update", "--disable-sync", "--no-first-run"],
                *[f"--user-data-dir={self._profile}", "--window-size=1280,800"],
                *["--remote-debugging-port=0", self.url],
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env={**os.environ, "HOME": self._profile},
        )
        try:
            self._ws = websockets.sync.client.connect(self._page_socket(), max_size=None)
        except BaseException:
            self.__exit__()
            raise
        return self

    def _page_socket(self) -> str:
        """The DevTools socket of the page, once Chromium has opened it."""
        assert self._proc is not None
        port_file = Path(self._profile) / "DevToolsActivePort"
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            assert self._proc.poll() is None, f"chromium exited ({self._proc.returncode})"
            assert time.monotonic() < deadline, f"no DevTools page in {self.start_timeout_s} s"
            if port_file.exists() and port_file.read_text().strip():
                port = int(port_file.read_text().split()[0])
                targets = httpx.get(f"http://127.0.0.1:{port}/json", timeout=10).json()
                pages = [t for t in targets if t["type"] == "page"]
                if pages:
                    return str(pages[0]["webSocketDebuggerUrl"])
            time.sleep(0.2)

    def call(self, method: str, params: dict[str, Any], timeout_s: float = 60.0) -> Any:
        """One DevTools command; its result (AssertionError on a protocol error)."""
        assert self._ws is not None, "use HeadlessChromium as a context manager"
        self._n += 1
        self._ws.send(json.dumps({"id": self._n, "method": method, "params": params}))
        deadline = time.monotonic() + timeout_s
        while True:
            reply = json.loads(self._ws.recv(timeout=max(deadline - time.monotonic(), 0.01)))
            if reply.get("id") == self._n:
                assert "error" not in reply, f"{method}: {reply['error']}"
                return reply["result"]

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page."""
        result = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        return result["result"].get("value")

    def screenshot_png(self, timeout_s: float = 120.0) -> bytes:
        """What the page shows now, drawn for this screenshot (software GL: may be slow)."""
        result = self.call("Page.captureScreenshot", {"format": "png"}, timeout_s)
        return base64.b64decode(result["data"])

    def __exit__(self, *_exc: object) -> None:
        if self._ws is not None:
            self._ws.close()
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait(10)
        shutil.rmtree(self._profile, ignore_errors=True)
