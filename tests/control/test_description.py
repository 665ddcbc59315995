"""Loading and validating the robot description TOML (control/description.py)."""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from control import DescriptionError, load_description, load_robot
from control.description import DEFAULT_DESCRIPTION_PATH, parse_description

Edit = Callable[[dict[str, Any]], None]


def test_default_file_loads() -> None:
    """urdf/sopra.toml loads: 2 segments, nq = 5, 8 channels, the documented values."""
    desc = load_description()
    assert DEFAULT_DESCRIPTION_PATH.name == "sopra.toml"
    assert desc.name == "sopra"
    assert desc.n_segments == 2
    assert desc.nq == 5
    assert desc.n_channels == 8
    assert desc.gravity_m_s2 == 9.81
    assert desc.prismatic.stroke_m == 0.08
    assert [s.length_m for s in desc.segments] == [0.125, 0.125]
    assert len(desc.pressure_limits_pa) == 8
    assert desc.pressure_limits_pa[:6] == (60000.0,) * 6
    assert desc.moving_mass_kg == pytest.approx(0.1 + 0.160 + 0.020 + 0.082 + 0.023)
    # Chamber moments reproduce the lab's actuation per unit pressure.
    assert desc.segments[0].chamber_moment_m3 == pytest.approx(3.88e-6, rel=1e-3)
    assert desc.segments[1].chamber_moment_m3 == pytest.approx(1.42e-6, rel=1e-3)
    robot = load_robot()
    assert robot.nq == 5 and robot.n_channels == 8
    assert load_description(DEFAULT_DESCRIPTION_PATH) == desc


@pytest.mark.parametrize("n_segments", [1, 2, 3, 4])
def test_segment_count_sets_sizes(toml_data: dict[str, Any], n_segments: int) -> None:
    """nq = 1 + 2·segments and n_channels = 3·segments + 2."""
    toml_data["segments"] = [copy.deepcopy(toml_data["segments"][0]) for _ in range(n_segments)]
    desc = parse_description(toml_data)
    assert desc.nq == 1 + 2 * n_segments
    assert desc.n_channels == 3 * n_segments + 2


def _set(path: tuple[Any, ...], value: Any) -> Edit:
    def edit(data: dict[str, Any]) -> None:
        target = data
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return edit


def _delete(path: tuple[Any, ...]) -> Edit:
    def edit(data: dict[str, Any]) -> None:
        target = data
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]

    return edit


def _segments(count: int) -> Edit:
    def edit(data: dict[str, Any]) -> None:
        data["segments"] = [copy.deepcopy(data["segments"][0]) for _ in range(count)]

    return edit


def _relaxation_above_contraction(data: dict[str, Any]) -> None:
    data["prismatic"]["pam_relaxation_pa"][3] = data["prismatic"]["pam_contraction_pa"][3] + 1.0


def _curve_short_of_stroke(data: dict[str, Any]) -> None:
    xs = data["prismatic"]["pam_curve_position_m"]
    data["prismatic"]["pam_curve_position_m"] = [x * 0.9 for x in xs]


def _curve_beyond_stroke(data: dict[str, Any]) -> None:
    data["prismatic"]["stroke_m"] = 0.07


# (edit, text the message must contain: the field path)
INVALID: dict[str, tuple[Edit, str]] = {
    "missing segment mass": (_delete(("segments", 1, "mass_kg")), "segments[1].mass_kg"),
    "missing top-level gravity": (_delete(("gravity_m_s2",)), "gravity_m_s2"),
    "missing prismatic stroke": (_delete(("prismatic", "stroke_m")), "prismatic.stroke_m"),
    "missing gripper table": (_delete(("gripper",)), "gripper"),
    "missing segments": (_delete(("segments",)), "segments"),
    "nan mass": (_set(("segments", 1, "mass_kg"), float("nan")), "segments[1].mass_kg"),
    "nan length": (_set(("segments", 0, "length_m"), float("nan")), "segments[0].length_m"),
    "inf gravity": (_set(("gravity_m_s2",), float("inf")), "gravity_m_s2"),
    "nan in curve": (
        _set(("prismatic", "pam_contraction_pa", 2), float("nan")),
        "prismatic.pam_contraction_pa[2]",
    ),
    "negative mass": (_set(("segments", 1, "mass_kg"), -0.1), "segments[1].mass_kg"),
    "zero stiffness": (
        _set(("segments", 0, "stiffness_nm_per_rad"), 0.0),
        "segments[0].stiffness_nm_per_rad",
    ),
    "negative damping": (
        _set(("segments", 0, "damping_nms_per_rad"), -1e-3),
        "segments[0].damping_nms_per_rad",
    ),
    "negative curve pressure": (
        _set(("prismatic", "pam_relaxation_pa", 8), -1.0),
        "prismatic.pam_relaxation_pa[8]",
    ),
    "string mass": (_set(("segments", 1, "mass_kg"), "0.08"), "segments[1].mass_kg"),
    "string stroke": (_set(("prismatic", "stroke_m"), "8 cm"), "prismatic.stroke_m"),
    "bool area": (_set(("prismatic", "piston_area_m2"), True), "prismatic.piston_area_m2"),
    "string in curve": (
        _set(("prismatic", "pam_curve_position_m", 1), "x"),
        "prismatic.pam_curve_position_m[1]",
    ),
    "float sections": (_set(("segments", 0, "sections"), 1.0), "segments[0].sections"),
    "zero sections": (_set(("segments", 1, "sections"), 0), "segments[1].sections"),
    "too many sections": (_set(("segments", 1, "sections"), 4), "segments[1].sections"),
    "zero pam count": (_set(("prismatic", "pam_count"), 0), "prismatic.pam_count"),
    "empty name": (_set(("name",), " "), "name"),
    "unknown field": (_set(("segments", 0, "colour"), "red"), "segments[0].colour"),
    "segment not a table": (_set(("segments", 1), 3.0), "segments[1]"),
    "prismatic not a table": (_set(("prismatic",), 5.0), "prismatic"),
    "relaxation above contraction": (
        _relaxation_above_contraction,
        "prismatic.pam_relaxation_pa[3]",
    ),
    "curve lengths differ": (
        _set(("prismatic", "pam_relaxation_pa"), [150000.0, 62000.0]),
        "prismatic.pam_contraction_pa/pam_relaxation_pa",
    ),
    "curve not increasing": (
        _set(
            ("prismatic", "pam_curve_position_m"),
            [0.0, 0.02, 0.01, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08],
        ),
        "prismatic.pam_curve_position_m",
    ),
    "curve short of stroke": (_curve_short_of_stroke, "prismatic.pam_curve_position_m"),
    "curve beyond stroke": (_curve_beyond_stroke, "prismatic.pam_curve_position_m"),
    "curve above pam limit": (
        _set(("prismatic", "pam_pressure_limit_pa"), 170000.0),
        "prismatic.pam_contraction_pa[0]",
    ),
    "thresholds wrong sign": (
        _set(("prismatic", "pam_contraction_threshold_m_s"), 0.001),
        "prismatic.pam_contraction_threshold_m_s",
    ),
    "zero segments": (_segments(0), "segments"),
    "five segments": (_segments(5), "segments"),
    "segments not a list": (_set(("segments",), {"length_m": 0.1}), "segments"),
    "centroid outside segment": (
        _set(("segments", 1, "chamber_centroid_m"), 0.014),
        "segments[1].chamber_centroid_m",
    ),
    "end wider than base": (
        _set(("segments", 0, "diameter_end_m"), 0.04),
        "segments[0].diameter_end_m",
    ),
}


@pytest.mark.parametrize("case", list(INVALID), ids=list(INVALID))
def test_invalid_description_is_refused_naming_the_field(
    toml_data: dict[str, Any], case: str
) -> None:
    """An invalid description raises DescriptionError, one line starting with the field path."""
    edit, field = INVALID[case]
    edit(toml_data)
    with pytest.raises(DescriptionError) as info:
        parse_description(toml_data)
    message = str(info.value)
    assert message.startswith(f"{field}: "), message
    assert "\n" not in message
    assert message.strip() == message and message


def test_description_error_is_a_value_error() -> None:
    """DescriptionError is a ValueError, so generic callers still catch it."""
    assert issubclass(DescriptionError, ValueError)


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    """A missing file or broken TOML raises DescriptionError naming the file, in one line."""
    missing = tmp_path / "nope.toml"
    with pytest.raises(DescriptionError, match=r"nope\.toml") as info:
        load_description(missing)
    assert "\n" not in str(info.value)
    broken = tmp_path / "broken.toml"
    broken.write_text("name = 'sopra'\n[prismatic\n")
    with pytest.raises(DescriptionError, match=r"broken\.toml") as info:
        load_description(broken)
    assert "\n" not in str(info.value)


def test_modified_file_roundtrip(tmp_path: Path) -> None:
    """A copy of the default file with one value changed loads with that value."""
    text = DEFAULT_DESCRIPTION_PATH.read_text().replace("stroke_m = 0.08", "stroke_m = 0.080")
    path = tmp_path / "arm.toml"
    path.write_text(text)
    assert load_description(path) == load_description()
