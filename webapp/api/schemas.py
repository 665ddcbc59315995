"""Request and response bodies of the REST API, named by role (`TargetUpdate`, `TaskPublic`).

Requests are strict: numbers must be JSON numbers (no "1.0" strings, no booleans), finite
(Python's JSON parser accepts bare `NaN` / `Infinity` tokens; they are refused here) and
within a plausible range, vectors have exactly their length, and unknown fields are refused
so a typo fails loudly instead of being ignored. Units are SI, as everywhere on the wire.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, StrictBool, Tag

MAX_COORD_M = 10.0
"""Largest accepted |coordinate| of a point [m]; the arm spans ~0.35 m, so beyond this a
number is a mistake (or an overflow), not a target."""

Coordinate = Annotated[
    float,
    Field(strict=True, allow_inf_nan=False, ge=-MAX_COORD_M, le=MAX_COORD_M),
]
"""One finite coordinate [m]."""

Point = Annotated[
    list[Coordinate],
    Field(min_length=3, max_length=3, description="[x, y, z] in the world frame [m]"),
]
"""A point in the world frame (z up, origin at the mount) [m]."""


class RequestBody(BaseModel):
    """Base of request bodies: strict, no unknown fields."""

    model_config = ConfigDict(extra="forbid")


def _finite(lo: float, hi: float, description: str, *, gt: bool = False) -> Any:
    """A strict, finite float field in [lo, hi] (or (lo, hi] with `gt`), default None."""
    bounds = {"gt": lo} if gt else {"ge": lo}
    return Field(None, strict=True, allow_inf_nan=False, le=hi, description=description, **bounds)


def _vector(n: int, description: str) -> Any:
    """A vector field of exactly n items, default None."""
    return Field(None, min_length=n, max_length=n, description=description)


Bounded1 = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-1.0, le=1.0)]
"""A finite coordinate within 1 m of the mount [m]."""

# --- errors ---------------------------------------------------------------------------------


class ErrorPublic(BaseModel):
    """Every error: one line a person can act on."""

    detail: str


class FieldError(BaseModel):
    """One invalid field of a request."""

    field: str
    """Where: `position_m[1]`, `params.duration_s`, `query prismatic`; empty for the body."""
    msg: str
    type: str


class ValidationErrorPublic(BaseModel):
    """422: `detail` sums up every problem; `errors` lists them for programs."""

    detail: str
    errors: list[FieldError]


INVALID: dict[int | str, dict[str, Any]] = {
    422: {"model": ValidationErrorPublic, "description": "invalid request (each field named)"}
}
UNAUTHORIZED: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorPublic, "description": "operator token missing (`--token`)"},
    403: {"model": ErrorPublic, "description": "operator token wrong"},
}
ARM_BUSY: dict[int | str, dict[str, Any]] = {
    409: {
        "model": ErrorPublic,
        "description": "a task owns the arm, or another client holds the lease",
    }
}
"""409 of a command that needs only the lease and a free arm (prismatic joint, gripper)."""

# --- health, config, state, scene ------------------------------------------------------------


class RobotPublic(BaseModel):
    robot: str
    this: bool
    """The robot of the server answering."""
    same_machine: bool
    """Its server runs on the machine of the server answering."""
    hosts: list[str]
    """Addresses its server's page and API listen on (every interface for a wildcard)."""
    viewer_port: int | None
    api_port: int | None
    token_required: bool | None
    """Whether its commands need an operator token (reading never does)."""


class RobotListPublic(BaseModel):
    robots: list[RobotPublic]


class HealthPublic(BaseModel):
    status: Literal["ok"] = "ok"
    valves_alive: bool
    """A valve bridge's liveliness token is present."""
    mocap_alive: bool
    """A mocap bridge's liveliness token is present."""
    missing_bridges: list[str]
    """The bridges whose liveliness token is absent: "valves", "mocap" (empty when both are up)."""
    mocap_age_s: float | None
    """Age of the newest mocap frame [s]; None before the first."""
    valve_state_age_s: float | None
    """Age of the newest valve state [s]; None before the first."""
    mode: str
    faults: list[str]
    robot: str
    uptime_s: float


class ConfigPublic(BaseModel):
    robot: str
    viser_port: int
    """Port of the 3D view (viser) on this host."""
    api_port: int
    rate_hz: float
    """Control rate [Hz]."""
    channel_names: list[str]
    """Names of the `pressure_pa` channels, in channel order."""
    token_required: bool
    """Mutating endpoints need `Authorization: Bearer <token>` (except the e-stop)."""


class StatePublic(BaseModel):
    """`GET /api/state`: the telemetry/state message plus the control loop's timing."""

    t_ns: int
    q: list[float]
    q_dot: list[float]
    tip_position_m: list[float]
    target_position_m: list[float]
    tip_error_m: float | None
    pressure_pa: list[float]
    measured_pressure_pa: list[float]
    prismatic_enabled: bool
    gripper_closed: bool
    mode: Literal["running", "holding", "safe", "estop"]
    faults: list[str]
    mocap_age_s: float | None
    valve_state_age_s: float | None
    loop: dict[str, Any]
    """`LoopStats.summary()`: steps, misses, compute/lateness/latency percentiles [µs]."""


class LoopTimingPublic(BaseModel):
    """`GET /api/loop/timing`: the loop's timing over its last steps run."""

    steps_run: int
    """How many steps the percentiles cover (fewer than asked while the window is short)."""
    compute_us: dict[str, float | None]
    """p50, p99, max of each step's compute [µs]."""
    step_us: dict[str, float | None]
    """p50, p99, max of the estimate + controller step inside it [µs], over the steps that
    took a fresh frame and ran the controller (what `sopra bench` times in isolation)."""
    lateness_us: dict[str, float | None]
    """p50, p99, max of each step's start after its tick [µs]."""


class SceneObjectPublic(BaseModel):
    name: str
    kind: Literal["table", "object", "container"]
    position_m: list[float]
    """Bottom centre in the world frame [m]."""
    size_m: list[float]
    """Box extents, or (diameter, diameter, height) of round things [m]."""


class ScenePublic(BaseModel):
    objects: list[SceneObjectPublic]


# --- commands --------------------------------------------------------------------------------


class TargetUpdate(RequestBody):
    """`PUT /api/target`: hold the tip at a point."""

    position_m: Point


class TargetPublic(BaseModel):
    position_m: list[float]
    """The accepted target [m]."""
    mode: str


class PrismaticUpdate(RequestBody):
    enabled: StrictBool
    """True: the prismatic joint moves; False: it is locked at its current extension."""


class PrismaticPublic(BaseModel):
    enabled: bool
    q_p_lock_m: float | None
    """Extension the joint is locked at [m]; None while enabled."""


class GripperUpdate(RequestBody):
    closed: StrictBool


class GripperPublic(BaseModel):
    closed: bool


class SafetyPublic(BaseModel):
    """`POST /api/estop` and `POST /api/reset`."""

    mode: str
    detail: str


# --- control lease ---------------------------------------------------------------------------

ClientId = Annotated[
    str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9._:@/+-]+$", strict=True)
]
"""A client's id for the control lease (letters, digits and `._:@/+-`)."""


class LeaseAcquire(RequestBody):
    """`POST /api/lease`: take or renew the control lease."""

    client: ClientId
    """Your id; send it as `X-Sopra-Client` with every command."""
    label: Annotated[str, Field(max_length=80, strict=True)] | None = None
    """Shown to other operators (who you are, e.g. "alice's pick script")."""


class LeasePublic(BaseModel):
    """Who holds the control lease (`held` false: anyone may command)."""

    held: bool
    client: str | None = None
    label: str | None = None
    lease_id: str | None = None
    since_ns: int | None = None
    """Wall time the lease was taken [ns]."""
    expires_in_s: float | None = None
    """Time until it lapses without a heartbeat or command [s]."""
    implicit: bool | None = None
    """Taken by a command alone (no `POST /api/lease`)."""
    lease_s: float
    """Lifetime of a lease after its last heartbeat on this server [s]."""


# --- workspace -------------------------------------------------------------------------------


class BoundsPublic(BaseModel):
    min_m: list[float]
    max_m: list[float]


class WorkspacePublic(BaseModel):
    prismatic: bool
    samples: int
    voxel_m: float
    volume_voxel_m3: float
    """Volume of the occupied voxels [m³]."""
    volume_shell_m3: float
    """Volume of the fitted shell [m³]."""
    bounds: BoundsPublic
    mesh_url: str
    """The hull as GLB (binary glTF)."""
    mesh_vertices: int
    mesh_faces: int
    seconds: float
    """Time the computation took [s]."""


# --- tasks -----------------------------------------------------------------------------------


class HelixParams(RequestBody):
    """Overrides of `control.trajectories.Helix` (omitted fields keep their defaults)."""

    duration_s: float | None = _finite(1.0, 600.0, "duration [s]")
    center_m: list[Bounded1] | None = _vector(2, "axis position [x, y] [m]")
    radius_m: float | None = _finite(0.0, 0.3, "radius [m]", gt=True)
    z_start_m: float | None = _finite(-1.0, 1.0, "start height [m]")
    z_end_m: float | None = _finite(-1.0, 1.0, "end height [m]")
    turns: float | None = _finite(0.0, 20.0, "number of turns", gt=True)


class CircleParams(RequestBody):
    """Overrides of `control.trajectories.InclinedCircle`."""

    duration_s: float | None = _finite(1.0, 600.0, "duration [s]")
    center_m: list[Bounded1] | None = _vector(3, "centre [x, y, z] [m]")
    radius_m: float | None = _finite(0.0, 0.3, "radius [m]", gt=True)
    inclination_rad: float | None = _finite(-math.pi / 2, math.pi / 2, "tilt about x [rad]")
    loops: float | None = _finite(0.0, 20.0, "number of loops", gt=True)


class LineParams(RequestBody):
    """Overrides of `control.trajectories.VerticalLine`."""

    duration_s: float | None = _finite(1.0, 600.0, "duration [s]")
    xy_m: list[Bounded1] | None = _vector(2, "line position [x, y] [m]")
    z_top_m: float | None = _finite(-1.0, 1.0, "top height [m]")
    z_bottom_m: float | None = _finite(-1.0, 1.0, "bottom height [m]")
    cycles: float | None = _finite(0.0, 20.0, "down-and-up cycles", gt=True)


class HelixTaskCreate(RequestBody):
    kind: Literal["trajectory"]
    shape: Literal["helix"]
    params: HelixParams | None = None


class CircleTaskCreate(RequestBody):
    kind: Literal["trajectory"]
    shape: Literal["circle"]
    params: CircleParams | None = None


class LineTaskCreate(RequestBody):
    kind: Literal["trajectory"]
    shape: Literal["line"]
    params: LineParams | None = None


TrajectoryTaskCreate = Annotated[
    HelixTaskCreate | CircleTaskCreate | LineTaskCreate, Field(discriminator="shape")
]
"""One of the paper's trajectories, by `shape`."""


class PickPlaceTaskCreate(RequestBody):
    kind: Literal["pick_place"]
    pick_m: Point
    """Bottom centre of the object to pick [m]."""
    place_m: Point
    """Where to put the object's bottom centre [m]."""


def _kind(value: Any) -> str | None:
    return value.get("kind") if isinstance(value, dict) else getattr(value, "kind", None)


# A callable discriminator: with `Field(discriminator="kind")` over the nested union, the
# OpenAPI mapping of "trajectory" would be an inline schema, which OpenAPI does not allow.
TaskCreate = Annotated[
    Annotated[TrajectoryTaskCreate, Tag("trajectory")]
    | Annotated[PickPlaceTaskCreate, Tag("pick_place")],
    Discriminator(_kind),
]
"""`POST /api/tasks`, by `kind`."""

TaskStatusName = Literal["queued", "running", "succeeded", "failed", "cancelled", "interrupted"]


class TaskPublic(BaseModel):
    id: str
    kind: str
    status: TaskStatusName
    spec: dict[str, Any]
    progress: str
    error: str | None
    """Why the task failed, was cancelled or interrupted."""
    result: dict[str, Any]
    """E.g. `mean_tip_error_m`, `max_tip_error_m` of a trajectory [m]."""
    created_ns: int
    started_ns: int | None
    finished_ns: int | None
    url: str


class TaskListPublic(BaseModel):
    tasks: list[TaskPublic]


class EventPublic(BaseModel):
    t_ns: int
    kind: str
    detail: str
    data: dict[str, Any]


class EventListPublic(BaseModel):
    events: list[EventPublic]
