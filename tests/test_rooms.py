"""The rooms' import rules: control/ is pure math, hw/ never reaches into webapp/, and nothing
on the hardware path loads the simulator (docs/architecture.md, "Rooms")."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# The packages and modules a server driving real hardware imports: they must run without hw.sim.
HARDWARE_PATH = ["webapp.core", "webapp.api", "webapp.viewer", "webapp.serve", "hw.link"]
HARDWARE_PATH += ["hw.frames", "hw.scene", "hw.festo", "hw.qualisys"]


def _imported_modules(path: Path) -> set[str]:
    """Every absolute module a file imports, at any depth (function-local imports too)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize(
    ("room", "forbidden"), [("control", ("hw", "webapp")), ("hw", ("webapp",))]
)
def test_a_room_never_imports_the_rooms_above_it(room: str, forbidden: tuple[str, ...]) -> None:
    """control/ imports neither hw/ nor webapp/; hw/ never imports webapp/."""
    offenders = [
        f"{path.relative_to(REPO)} imports {name}"
        for path in sorted((REPO / room).rglob("*.py"))
        for name in _imported_modules(path)
        if name.split(".")[0] in forbidden
    ]
    assert not offenders


def test_the_hardware_path_never_loads_the_simulator() -> None:
    """Importing every module of the hardware path (recursively) loads no hw.sim module."""
    script = f"""
import importlib, json, pkgutil, sys
for name in {HARDWARE_PATH!r}:
    module = importlib.import_module(name)
    for info in pkgutil.walk_packages(getattr(module, "__path__", []), name + "."):
        importlib.import_module(info.name)
loaded = sorted(sys.modules)
print(json.dumps({{"sim": [m for m in loaded if m.startswith("hw.sim")], "n": len(loaded)}}))
"""
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["n"] > 100  # the walk really imported the served system
    assert report["sim"] == []
