"""`[bridge.qualisys]` of the robot description: the lab's defaults and one-line errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from control.description import DescriptionError, load_description
from hw.qualisys.config import (
    LAB_BODIES,
    LAB_QTM_HOST,
    QualisysConfigError,
    QualisysSettings,
    load_qualisys_settings,
)

REPO = Path(__file__).resolve().parents[3]
ROBOT = (REPO / "urdf" / "sopra.toml").read_text()


def without_qualisys(text: str) -> str:
    """The shipped description with its [bridge.qualisys*] tables cut out."""
    out, skipping = [], False
    for line in text.splitlines():
        if line.startswith("["):
            skipping = line.startswith("[bridge.qualisys")
        if not skipping:
            out.append(line)
    return "\n".join(out) + "\n"


def write(tmp_path: Path, table: str) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(without_qualisys(ROBOT) + table)
    return path


def test_shipped_description_holds_the_labs_mapping() -> None:
    """urdf/sopra.toml holds the lab's QTM host and bodies 0…3; the description still loads."""
    settings = load_qualisys_settings()
    assert settings == QualisysSettings()
    assert settings.host == LAB_QTM_HOST == "192.168.0.101"
    assert (settings.port, settings.version) == (22223, "1.25")
    assert dict(settings.bodies) == {"0": "mount", "1": "stage", "2": "seg1", "3": "tip"}
    assert load_description().n_segments == 2


def test_absent_table_and_keys_take_the_defaults(tmp_path: Path) -> None:
    """Absent table or keys take the lab's defaults; a bodies table replaces the map whole."""
    assert load_qualisys_settings(write(tmp_path, "")) == QualisysSettings()
    path = write(
        tmp_path,
        '[bridge.qualisys]\nhost = "qtm.lab"\n[bridge.qualisys.bodies]\nbase = "mount"\n'
        'ball = "object"\n',
    )
    settings = load_qualisys_settings(path)
    assert settings.host == "qtm.lab" and settings.port == 22223
    assert dict(settings.bodies) == {"base": "mount", "ball": "object"}


def test_settings_are_frozen_and_their_map_read_only() -> None:
    """Settings cannot be changed in place (replace makes a checked copy)."""
    settings = QualisysSettings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.port = 1  # type: ignore[misc]
    with pytest.raises(TypeError):
        settings.bodies["9"] = "x"  # type: ignore[index]
    assert dataclasses.replace(settings, port=4000).port == 4000
    assert settings.bodies == LAB_BODIES


BAD = [
    ("port = 0", "bridge.qualisys.port: must be an integer in 1…65535, got 0"),
    ("port = true", "bridge.qualisys.port:"),
    ('port = "22223"', "bridge.qualisys.port:"),
    ('host = ""', "bridge.qualisys.host:"),
    ("host = 3", "bridge.qualisys.host:"),
    ('host = "qtm pc"', "bridge.qualisys.host: must be a host name or address"),
    ('version = "1"', "bridge.qualisys.version: must read MAJOR.MINOR"),
    ('version = "1.7"', "bridge.qualisys.version:"),
    ("timeout_s = 0", "bridge.qualisys.timeout_s: must be in (0, 600] s"),
    ("timeout_s = nan", "bridge.qualisys.timeout_s:"),
    ('timeout_s = "3"', "bridge.qualisys.timeout_s: must be a number of seconds"),
    ("reconnect_min_s = 2.0\nreconnect_max_s = 1.0", "bridge.qualisys.reconnect_max_s:"),
    ("hostname = 'x'", "bridge.qualisys.hostname: unknown key"),
    ("bodies = 3", "bridge.qualisys.bodies: must be a table"),
    ("bodies = {}", "bridge.qualisys.bodies: must map at least one QTM body"),
    ('bodies = {"0" = 1}', "bridge.qualisys.bodies.0: must be a wire body name"),
    ('bodies = {"0" = ""}', "bridge.qualisys.bodies.0:"),
    ('bodies = {"0" = "tip", "1" = "tip"}', "bridge.qualisys.bodies.1: wire name 'tip'"),
]


@pytest.mark.parametrize(("line", "message"), BAD, ids=[b[0] for b in BAD])
def test_bad_values_are_refused_with_one_line_naming_the_key(
    tmp_path: Path, line: str, message: str
) -> None:
    """Each bad value: QualisysConfigError (a DescriptionError), one line starting with the key."""
    with pytest.raises(QualisysConfigError) as caught:
        load_qualisys_settings(write(tmp_path, f"[bridge.qualisys]\n{line}\n"))
    text = str(caught.value)
    assert text.startswith(message), text
    assert "\n" not in text
    assert isinstance(caught.value, ValueError) and isinstance(caught.value, DescriptionError)


def test_unreadable_files_name_the_file(tmp_path: Path) -> None:
    """A missing file or broken TOML is one line naming the file; `bridge` must be a table."""
    missing = tmp_path / "nope.toml"
    with pytest.raises(QualisysConfigError, match=f"^{missing}: cannot read"):
        load_qualisys_settings(missing)
    broken = tmp_path / "broken.toml"
    broken.write_text("[bridge.qualisys\n")
    with pytest.raises(QualisysConfigError, match="not valid TOML"):
        load_qualisys_settings(broken)
    flat = tmp_path / "flat.toml"
    flat.write_text('bridge = "qualisys"\n')
    with pytest.raises(QualisysConfigError, match=r"^bridge: must be a table"):
        load_qualisys_settings(flat)


def test_direct_construction_names_the_field() -> None:
    """Settings built in code (e.g. from CLI flags) name the bare field."""
    with pytest.raises(QualisysConfigError, match=r"^port: ") as caught:
        QualisysSettings(port=70000)
    assert caught.value.key == "port"
