"""In headless Chromium (Debian's package), the viewer's "Operator token" field of a server
with a token draws its characters as dots, and no other input of the page does: checked
with the browser's own computed style over the DevTools protocol."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from headless_chromium import CHROMIUM, NO_CHROMIUM, HeadlessChromium
from sopra_test_support import ServeProcess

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


@pytest.mark.browser
@pytest.mark.timeout(600)
@pytest.mark.skipif(CHROMIUM is None, reason=NO_CHROMIUM)
def test_the_viewers_token_field_does_not_show_the_token(tmp_path: Path) -> None:
    served = ServeProcess(tmp_path / "data", "tokentest", tmp_path / "serve.log", "--token", TOKEN)
    try:
        served.wait_live()
        url = f"http://127.0.0.1:{served.viser_port}/"
        with HeadlessChromium(url) as browser:
            deadline = time.monotonic() + 120
            # until the viewer's panel has rendered the field
            while (result := browser.evaluate(PROBE)) is None:
                assert time.monotonic() < deadline, "the token field never rendered"
                time.sleep(0.5)
        print(
            f"\ntoken field: -webkit-text-security {result['field']}; "
            f"other inputs: {result['others']}"
        )
        assert result["field"] == "disc"
        assert result["others"] and all(s != "disc" for s in result["others"])
    finally:
        served.stop()
