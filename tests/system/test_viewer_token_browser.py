"""In headless Chromium (Debian's package), the viewer's "Operator token" field of a server
with a token draws its characters as dots, and no other input of the page does: checked
with the browser's own computed style over the DevTools protocol."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import httpx
import pytest
import websockets.sync.client
from sopra_test_support import ServeProcess

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
TOKEN = "browser-test-token"
# The token field (found by its label), and every other input of the page.
PROBE = """(() => {
  const label = [...document.querySelectorAll("label")]
    .find((l) => l.textContent.trim() === "Operator token");
  if (!label) return null;
  const field = label.closest("p").parentElement.parentElement.querySelector("input");
  const others = [...document.querySelectorAll("input")].filter((i) => i !== field);
  const security = (i) => getComputedStyle(i).webkitTextSecurity;
  return {field: security(field), others: others.map(security), type: field.type};
})()"""


def evaluate(ws: websockets.sync.client.ClientConnection, expression: str, n: int) -> object:
    ws.send(
        json.dumps(
            {
                "id": n,
                "method": "Runtime.evaluate",
                "params": {"expression": expression, "returnByValue": True},
            }
        )
    )
    while True:
        reply = json.loads(ws.recv(timeout=30))
        if reply.get("id") == n:
            return reply["result"]["result"].get("value")


@pytest.mark.browser
@pytest.mark.timeout(600)
@pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run installs it)"
)
def test_the_viewers_token_field_does_not_show_the_token(tmp_path: Path) -> None:
    served = ServeProcess(tmp_path / "data", "tokentest", tmp_path / "serve.log", "--token", TOKEN)
    profile = tempfile.mkdtemp()
    browser = None
    try:
        served.wait_live()
        browser = subprocess.Popen(
            [
                *[CHROMIUM, "--headless", "--no-sandbox", "--use-gl=swiftshader"],
                *["--enable-unsafe-swiftshader", "--disable-background-networking"],
                *["--no-first-run", f"--user-data-dir={profile}", "--remote-debugging-port=0"],
                f"http://127.0.0.1:{served.viser_port}/",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env={**os.environ, "HOME": profile},
        )
        port_file = Path(profile) / "DevToolsActivePort"
        deadline = time.monotonic() + 120
        while not port_file.exists() or not port_file.read_text().strip():
            assert browser.poll() is None and time.monotonic() < deadline, "no DevTools port"
            time.sleep(0.2)
        port = int(port_file.read_text().split()[0])
        pages = []
        while not pages:
            targets = httpx.get(f"http://127.0.0.1:{port}/json", timeout=10).json()
            pages = [t for t in targets if t["type"] == "page"]
            assert time.monotonic() < deadline, "no page target"
        with websockets.sync.client.connect(pages[0]["webSocketDebuggerUrl"], max_size=None) as ws:
            result = None
            n = 0
            while result is None:  # until the viewer's panel has rendered the field
                n += 1
                result = evaluate(ws, PROBE, n)
                if result is None:
                    assert time.monotonic() < deadline, "the token field never rendered"
                    time.sleep(0.5)
        print(
            f"\ntoken field: -webkit-text-security {result['field']}; "
            f"other inputs: {result['others']}"
        )
        assert result["field"] == "disc"
        assert result["others"] and all(s != "disc" for s in result["others"])
    finally:
        if browser is not None:
            browser.kill()
            browser.wait(10)
        served.stop()
        shutil.rmtree(profile, ignore_errors=True)
