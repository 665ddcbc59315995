"""`sopra experiment all` (webapp/experiments/report.py): every experiment at reduced sizes
(`--quick`), one report beside the paper's numbers, with the plant mismatch stated."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from hw.sim.config import PlantConfig
from webapp.experiments.report import render_markdown

REPO = Path(__file__).resolve().parents[3]
ALL_QUICK = [sys.executable, "-m", "webapp.cli", "experiment", "all", "--quick", "--json"]


def test_report_names_missing_and_failed_experiments(tmp_path: Path) -> None:
    """A missing workspace module and a failed experiment are said so, not silently left out."""
    results = {
        "plant": dataclasses.asdict(PlantConfig()),
        "workspace": {"missing": "webapp.experiments.workspace is not importable"},
        "tracking": {"error": "RuntimeError('boom')"},
        "errors": {"tracking": "Traceback …\nRuntimeError: boom"},
        "seconds": {"tracking": 1.0},
    }
    text = render_markdown(results, tmp_path)
    assert "Not run: webapp.experiments.workspace is not importable" in text
    assert "Failed: RuntimeError('boom')" in text
    assert "RuntimeError: boom" in text
    assert "masses ×1.10" in text


@pytest.mark.slow
@pytest.mark.timeout(620)  # every experiment, quick, on a machine that may be slow
def test_all_quick_writes_the_report(tmp_path: Path) -> None:
    """`all --quick --json`: exit 0, one JSON document on stdout, report.md with the paper's
    numbers beside ours, the plant mismatch, and every PNG it links."""
    out = tmp_path / "report"
    proc = subprocess.run(
        [*ALL_QUICK, "--out", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    assert result["errors"] == {}
    for key in ("tracking", "payload", "tasks", "lateral"):
        assert key in result
        assert f"{key}_rod" in result or key == "lateral"
    assert result["tracking_rod"]["plant"]["arm_model"] == "rod"
    for tasks in (result["tasks"], result["tasks_rod"]):
        for name in ("pick_place_table", "pick_from_container"):
            assert tasks[name]["runs"] == 1
            assert tasks["without_prismatic"][name]["successes"] == 0
    text = (out / "report.md").read_text()
    assert "SIMULATION" in text
    assert "plant mismatch: masses ×1.10" in text
    assert "| 10/10 |" in text
    assert "200 g (SoPrA alone: 75 g)" in text
    assert "| circle | pcc plant | 2.50 cm |" in text
    assert "| circle | rod plant | 2.50 cm |" in text
    assert "| pick_place_table: " in text and "| rod plant | 10/10 |" in text
    assert "rod plant" in text and "constant-curvature fit" in text
    assert (out / "lateral.png").is_file()
    assert (out / "tracking_circle.png").is_file()
    assert (out / "tracking_circle_rod.png").is_file()
    for line in text.splitlines():
        if line.startswith("!["):
            assert (out / line.split("(")[1].rstrip(")")).is_file()
    if importlib.util.find_spec("webapp.experiments.workspace") is None:
        assert "Not run: webapp.experiments.workspace is not importable" in text
    else:
        assert "## Workspace" in text
    assert "[tasks]" in proc.stderr and "[lateral]" in proc.stderr
