"""Robot description: the TOML file that feeds URDF generation, the model and the plant.

Loaded into frozen dataclasses; every value is checked on load so that a wrong file is
refused with one message naming the field (``segments[1].mass_kg: must be > 0, got -0.1``).
"""

from __future__ import annotations

import itertools
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

# Shipped as package data of the `urdf` data package (a file on disk in any pip install).
DEFAULT_DESCRIPTION_PATH = Path(str(resources.files("urdf").joinpath("sopra.toml")))


class DescriptionError(ValueError):
    """A robot description is missing a value or holds an invalid one."""


@dataclass(frozen=True)
class SegmentDescription:
    """One soft segment (PCC, three chambers) and the rigid connector after it."""

    length_m: float
    mass_kg: float
    sections: int
    diameter_base_m: float
    diameter_end_m: float
    stiffness_nm_per_rad: float
    damping_nms_per_rad: float
    chamber_area_m2: float
    chamber_centroid_m: float
    chamber_pressure_limit_pa: float
    connector_length_m: float
    connector_mass_kg: float

    @property
    def chamber_moment_m3(self) -> float:
        """Bending moment per unit chamber pressure [N·m/Pa] = area × centroid distance."""
        return self.chamber_area_m2 * self.chamber_centroid_m


@dataclass(frozen=True)
class PrismaticDescription:
    """The soft prismatic base: piston pushing down, PAMs on lever arms pulling up."""

    stroke_m: float
    stage_mass_kg: float
    piston_area_m2: float
    piston_pressure_limit_pa: float
    pam_pressure_limit_pa: float
    pam_count: int
    lever_arm_count: int
    lever_force_ratio: float
    pam_area_m2: float
    damping_ns_per_m: float
    pam_curve_position_m: tuple[float, ...]
    pam_contraction_pa: tuple[float, ...]
    pam_relaxation_pa: tuple[float, ...]
    pam_contraction_threshold_m_s: float
    pam_relaxation_threshold_m_s: float

    @property
    def pam_force_per_pa_m2(self) -> float:
        """Upward stage force per unit PAM pressure [N/Pa] (paper eq. 3: n_Mc·r·A_a/n_L)."""
        return self.pam_count * self.lever_force_ratio * self.pam_area_m2 / self.lever_arm_count


@dataclass(frozen=True)
class GripperDescription:
    """Pneumatic gripper at the tip (open/closed; its mass is in the last connector)."""

    pressure_limit_pa: float


@dataclass(frozen=True)
class RobotDescription:
    """Everything the software knows about one arm."""

    name: str
    gravity_m_s2: float
    prismatic: PrismaticDescription
    segments: tuple[SegmentDescription, ...]
    gripper: GripperDescription

    @property
    def n_segments(self) -> int:
        return len(self.segments)

    @property
    def nq(self) -> int:
        """Configuration size: prismatic extension plus a bending vector per segment."""
        return 1 + 2 * len(self.segments)

    @property
    def n_channels(self) -> int:
        """Valve channels: 3 chambers per segment, then piston, then PAM."""
        return 3 * len(self.segments) + 2

    @property
    def pressure_limits_pa(self) -> tuple[float, ...]:
        """Upper pressure limit per channel in channel order [Pa]; the lower limit is 0."""
        limits: list[float] = []
        for seg in self.segments:
            limits += [seg.chamber_pressure_limit_pa] * 3
        return (
            *limits,
            self.prismatic.piston_pressure_limit_pa,
            self.prismatic.pam_pressure_limit_pa,
        )

    @property
    def moving_mass_kg(self) -> float:
        """Mass carried by the prismatic joint: stage, segments, connectors and gripper."""
        return self.prismatic.stage_mass_kg + sum(
            s.mass_kg + s.connector_mass_kg for s in self.segments
        )


# Fields that may be zero; all other numbers must be strictly positive.
_MAY_BE_ZERO = {"damping_nms_per_rad", "damping_ns_per_m", "connector_length_m", "curve"}
# Fields that may be negative (velocity thresholds).
_SIGNED = {"pam_contraction_threshold_m_s"}


def _number(path: str, value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise DescriptionError(f"{path}: must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise DescriptionError(f"{path}: must be finite, got {value}")
    if name in _SIGNED:
        return value
    if name in _MAY_BE_ZERO:
        if value < 0:
            raise DescriptionError(f"{path}: must be >= 0, got {value}")
    elif value <= 0:
        raise DescriptionError(f"{path}: must be > 0, got {value}")
    return value


def _build(cls: type, table: Any, path: str) -> Any:
    """Build a dataclass from a TOML table, checking every field by its annotation."""
    if not isinstance(table, dict):
        raise DescriptionError(f"{path.rstrip('.') or 'description'}: must be a table")
    known = {f.name for f in fields(cls)}
    for key in table:
        if key not in known:
            raise DescriptionError(f"{path}{key}: unknown field")
    values: dict[str, Any] = {}
    for f in fields(cls):
        where = f"{path}{f.name}"
        if f.name not in table:
            raise DescriptionError(f"{where}: missing")
        raw = table[f.name]
        kind = f.type if isinstance(f.type, str) else f.type.__name__
        if kind == "float":
            values[f.name] = _number(where, raw, f.name)
        elif kind == "int":
            if isinstance(raw, bool) or not isinstance(raw, int) or raw < 1:
                raise DescriptionError(f"{where}: must be an integer >= 1, got {raw!r}")
            values[f.name] = raw
        elif kind == "str":
            if not isinstance(raw, str) or not raw.strip():
                raise DescriptionError(f"{where}: must be a non-empty string")
            values[f.name] = raw
        elif kind == "tuple[float, ...]":
            if not isinstance(raw, list) or len(raw) < 2:
                raise DescriptionError(f"{where}: must be a list of at least 2 numbers")
            values[f.name] = tuple(_number(f"{where}[{i}]", v, "curve") for i, v in enumerate(raw))
        else:  # nested tables are built by the caller
            values[f.name] = raw
    return values


def _check_prismatic(p: PrismaticDescription) -> None:
    where = "prismatic."
    xs = p.pam_curve_position_m
    if len(p.pam_contraction_pa) != len(xs) or len(p.pam_relaxation_pa) != len(xs):
        raise DescriptionError(
            f"{where}pam_contraction_pa/pam_relaxation_pa: need {len(xs)} values, one per "
            "pam_curve_position_m"
        )
    if any(b <= a for a, b in itertools.pairwise(xs)):
        raise DescriptionError(f"{where}pam_curve_position_m: must be strictly increasing")
    if abs(xs[0]) > 1e-12 or abs(xs[-1] - p.stroke_m) > 1e-9:
        raise DescriptionError(
            f"{where}pam_curve_position_m: must span the stroke, 0 … {p.stroke_m} m"
        )
    for i, (c, r) in enumerate(zip(p.pam_contraction_pa, p.pam_relaxation_pa, strict=True)):
        if r > c:
            raise DescriptionError(
                f"{where}pam_relaxation_pa[{i}]: relaxation pressure {r} Pa exceeds the "
                f"contraction pressure {c} Pa (hysteresis needs contraction ≥ relaxation)"
            )
        if c > p.pam_pressure_limit_pa:
            raise DescriptionError(
                f"{where}pam_contraction_pa[{i}]: {c} Pa is above pam_pressure_limit_pa "
                f"{p.pam_pressure_limit_pa} Pa"
            )
    if not p.pam_contraction_threshold_m_s < 0 < p.pam_relaxation_threshold_m_s:
        raise DescriptionError(
            f"{where}pam_contraction_threshold_m_s: must be < 0 < pam_relaxation_threshold_m_s"
        )


def _check_segment(s: SegmentDescription, where: str) -> None:
    if s.diameter_end_m > s.diameter_base_m:
        raise DescriptionError(f"{where}diameter_end_m: must not exceed diameter_base_m")
    if s.chamber_centroid_m >= s.diameter_base_m / 2:
        raise DescriptionError(
            f"{where}chamber_centroid_m: {s.chamber_centroid_m} m lies outside the segment "
            f"(radius {s.diameter_base_m / 2} m)"
        )
    if s.sections > 3:
        raise DescriptionError(f"{where}sections: at most 3 sections per segment, got {s.sections}")


def parse_description(data: dict[str, Any]) -> RobotDescription:
    """Validate a parsed TOML document and build the description."""
    if isinstance(data, dict):  # [bridge.*] configures the bridges, which check it (hw/festo)
        data = {k: v for k, v in data.items() if k != "bridge"}
    top = _build(RobotDescription, data, "")
    prismatic = PrismaticDescription(**_build(PrismaticDescription, top["prismatic"], "prismatic."))
    _check_prismatic(prismatic)
    raw_segments = top["segments"]
    if not isinstance(raw_segments, list) or not 1 <= len(raw_segments) <= 4:
        raise DescriptionError("segments: need 1 to 4 [[segments]] tables")
    segments = []
    for i, raw in enumerate(raw_segments):
        where = f"segments[{i}]."
        seg = SegmentDescription(**_build(SegmentDescription, raw, where))
        _check_segment(seg, where)
        segments.append(seg)
    gripper = GripperDescription(**_build(GripperDescription, top["gripper"], "gripper."))
    return RobotDescription(
        name=top["name"],
        gravity_m_s2=top["gravity_m_s2"],
        prismatic=prismatic,
        segments=tuple(segments),
        gripper=gripper,
    )


def read_description_document(
    path: str | Path | None = None,
    error: Callable[[str, str], DescriptionError] = lambda where, why: DescriptionError(
        f"{where}: {why}"
    ),
) -> dict[str, Any]:
    """The parsed TOML of a robot description file (default ``urdf/sopra.toml``), unchecked;
    `error(path, why)` is raised when it cannot be read or is not TOML (the bridges' settings
    raise their own DescriptionError subclasses)."""
    path = Path(path) if path is not None else DEFAULT_DESCRIPTION_PATH
    try:
        text = path.read_text()
    except OSError as exc:
        raise error(str(path), f"cannot read ({exc.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(str(path), f"not valid TOML ({exc})") from None


def load_description(path: str | Path | None = None) -> RobotDescription:
    """Read and validate a robot description TOML file (default ``urdf/sopra.toml``)."""
    return parse_description(read_description_document(path))
