"""`sopra workspace`: the JSON document, the figures, and one-line errors for bad flags."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
KEYS = ("volume_without_m3", "volume_with_m3", "ratio", "increase_pct", "method", "samples")


def sopra(*args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "webapp.cli", "workspace", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def test_json_document_is_consistent() -> None:
    """--json prints one document whose ratio and increase follow from the two volumes."""
    result = sopra("--samples", "20000", "--json")
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    for key in (*KEYS, "seconds"):
        assert key in doc
    assert doc["samples"] == 20000 and doc["segments"] == 2
    # The paper's method by default: fk samples, hemispherical shells; statics beside it.
    assert doc["method"] == "fk" and doc["paper_method"] == "fk"
    assert doc["estimator"] == "hemispherical_shell"
    assert 0 < doc["volume_without_m3"] < doc["volume_with_m3"]
    assert doc["ratio"] == pytest.approx(doc["volume_with_m3"] / doc["volume_without_m3"])
    assert doc["increase_pct"] == pytest.approx(100.0 * (doc["ratio"] - 1.0))
    assert doc["paper"]["increase_pct"] == 116.0
    for name in ("voxel", "shell_fit", "hemispherical_shell"):
        v = doc["volumes"][name]
        assert v["ratio"] == pytest.approx(v["with_m3"] / v["without_m3"])
        assert v["increase_pct"] == pytest.approx(100.0 * (v["ratio"] - 1.0))
    assert doc["volumes"]["hemispherical_shell"]["with_m3"] == doc["volume_with_m3"]
    assert doc["methods"]["fk"]["ratio"] == doc["ratio"]
    statics = doc["methods"]["statics"]
    assert statics["estimator"] == "voxel" and statics["ratio"] > 1.0
    assert len(doc["bend_ranges_rad"]) == 2 and all(b > 0 for b in doc["bend_ranges_rad"])
    assert doc["seconds"] > 0


def test_statics_method_makes_the_statics_figure_the_ratio() -> None:
    """--method statics: the same two sets, the statics voxel figure as the ratio."""
    result = sopra("--samples", "5000", "--method", "statics", "--json")
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert doc["method"] == "statics" and doc["estimator"] == "voxel"
    assert doc["ratio"] == doc["methods"]["statics"]["ratio"]
    assert doc["volume_with_m3"] == doc["volumes"]["voxel"]["with_m3"]
    assert doc["methods"]["fk"]["ratio"] is not None


def test_table_names_the_paper_method_and_its_figure() -> None:
    """The printed table says which volume is the paper's method and shows ×2.2 / +116 %."""
    result = sopra("--samples", "5000", "--segments", "1")
    assert result.returncode == 0, result.stderr
    assert "hemispherical shell (paper's)" in result.stdout and "method fk" in result.stdout
    assert "bend ranges (derived" in result.stdout and "beside it, statics" in result.stdout
    assert "×2.2" in result.stdout and "+116 %" in result.stdout
    assert "1 segments" in result.stdout or "1 segment" in result.stdout


def test_no_prismatic_reports_the_locked_set_only() -> None:
    """--no-prismatic: the locked volume, and null for what needs the prismatic joint."""
    result = sopra("--samples", "5000", "--no-prismatic", "--json")
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert doc["prismatic"] is False
    assert doc["volume_without_m3"] > 0
    assert doc["volume_with_m3"] is None and doc["ratio"] is None and doc["increase_pct"] is None


def test_out_writes_the_cross_sections(tmp_path: Path) -> None:
    """--out writes the x–z cross-sections (with/without, and 1–4 segments) as PNG files."""
    out = tmp_path / "figs"
    result = sopra("--samples", "3000", "--out", str(out), "--json", timeout=300)
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    for name in ("workspace_xz.png", "workspace_xz_statics.png", "workspace_segments_xz.png"):
        path = out / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert str(path) in doc["figures"]
    assert sorted(doc["by_segments"]) == ["1", "2", "3", "4"]


@pytest.mark.parametrize(
    "args",
    [
        ("--samples", "0"),
        ("--samples", "-5"),
        ("--samples", "many"),
        ("--segments", "0"),
        ("--segments", "5"),
        ("--workers", "0"),
        ("--method", "voxel"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(args: tuple[str, ...]) -> None:
    """Bad --samples, --segments out of 1–4, bad --workers or --method: exit 2, one error
    line, no JSON."""
    result = sopra(*args, "--json")
    assert result.returncode == 2
    assert result.stdout == ""
    errors = [line for line in result.stderr.splitlines() if "error" in line]
    assert len(errors) == 1, result.stderr
