"""The wheel holds every package and the data the commands read, and works outside the checkout."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ["control", "hw", "webapp"]
PIP_WHEEL = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [*PIP_WHEEL, "-w", str(out), str(REPO)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (path,) = out.glob("sopra_teleop-*.whl")
    return path


def test_the_wheel_holds_every_package_and_the_data(wheel: Path) -> None:
    """Every Python package of the tree, the description, the URDF and the landing page."""
    names = set(zipfile.ZipFile(wheel).namelist())
    for package in PACKAGES:
        for init in (REPO / package).rglob("__init__.py"):
            assert init.relative_to(REPO).as_posix() in names
    for data in ["urdf/sopra.toml", "urdf/sopra.urdf", "static/index.html", "webapp/py.typed"]:
        assert data in names
    assert not any(name.startswith("tests/") for name in names)


@pytest.mark.slow
def test_a_fresh_venv_runs_the_installed_wheel_from_anywhere(wheel: Path, tmp_path: Path) -> None:
    """`pip install <wheel>` into a new venv, then `sopra workspace` from a temporary directory.

    The venv borrows this environment's third-party packages (a .pth that adds its
    site-packages after the venv's own), so the test needs no downloads; the import check
    shows the installed copy is the one that runs."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    borrowed = sysconfig.get_paths()["purelib"]
    Path(site, "borrowed.pth").write_text(f"import site; site.addsitedir({borrowed!r})\n")
    subprocess.run(
        [str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
        check=True,
        timeout=300,
    )
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = subprocess.run(
        [
            str(python),
            "-c",
            "import control, webapp.api.app as a; print(control.__file__, a.STATIC_DIR)",
        ],
        capture_output=True,
        text=True,
        cwd=work,
        env=env,
        check=True,
    ).stdout
    assert str(REPO) not in where and site in where
    result = subprocess.run(
        [str(venv / "bin" / "sopra"), "workspace", "--samples", "2000", "--json"],
        capture_output=True,
        text=True,
        cwd=work,
        env=env,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    assert figures["samples"] == 2000
    assert figures["ratio"] > 1.0
