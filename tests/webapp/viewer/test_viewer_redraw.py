"""When the arm is redrawn (`webapp.viewer.redraw`): the rate bounds and `--viewer-rate`, the
displacement bound against the drawn mesh, the one-euro filter, the gate on noise at rest
and on motion, and `ArmView` on a real viser server."""

from __future__ import annotations

import contextlib
import io
from collections.abc import Iterator

import numpy as np
import pytest
import viser
from sopra_test_support import resting_state
from viewer_live_system import free_port

from control.description import load_description
from hw.messages import TelemetryState
from webapp.cli.main import build_parser, main
from webapp.core.runtime import ServeSettings
from webapp.viewer.arm_mesh import ArmMesh
from webapp.viewer.arm_view import ArmView
from webapp.viewer.redraw import (
    DEFAULT_RATE_HZ,
    FILTER_RESET_S,
    VISIBLE_M,
    ArmRedrawGate,
    OneEuroFilter,
    check_rate_hz,
    displacement_bound_m,
    lever_weights,
)
from webapp.viewer.viewer import Viewer

DESCRIPTION = load_description()
TELEMETRY_HZ = 50.0
"""What the served system publishes (measured: 50 states/s)."""
NOISE = np.array([0.5e-3, 4e-3, 4e-3, 4e-3, 4e-3])
"""Per-frame noise of the estimated q (measured at rest on `sopra bridge sim`: 0.5 mm,
and 3 mrad per body orientation gives ~4 mrad per bend coordinate)."""
REST_Q = np.array([0.06, 0.01, -0.02, 0.03, 0.0])


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    with contextlib.redirect_stdout(io.StringIO()):
        srv = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield srv
    with contextlib.redirect_stdout(io.StringIO()):
        srv.stop()


def test_rate_is_checked_in_the_viewer_and_on_the_command_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """[1, 240] Hz; 30 Hz by default for the viewer, `ServeSettings` and `sopra serve`; a
    rate out of bounds is a usage error before anything starts."""
    assert check_rate_hz(1.0) == 1.0 and check_rate_hz(240.0) == 240.0
    for bad in (0.5, 240.5, float("nan")):
        with pytest.raises(ValueError, match=r"viewer rate must be in \[1, 240\] Hz"):
            check_rate_hz(bad)
        with pytest.raises(ValueError, match="viewer rate"):
            Viewer(None, rate_hz=bad)  # type: ignore[arg-type]  # refused before it is used
    assert DEFAULT_RATE_HZ == 30.0 == ServeSettings().viewer_rate_hz
    args = build_parser().parse_args(["serve"])
    assert args.viewer_rate == 30.0
    assert build_parser().parse_args(["serve", "--viewer-rate", "12.5"]).viewer_rate == 12.5
    assert main(["serve", "--viewer-rate", "500"]) == 2
    assert "viewer rate must be in [1, 240] Hz, got 500" in capsys.readouterr().err


def mesh_vertices(mesh: ArmMesh, q: np.ndarray) -> np.ndarray:
    g = mesh.geometry(q)
    return np.concatenate([g.segment_vertices, g.rigid_vertices]).astype(float)


def test_displacement_bound_holds_for_the_drawn_mesh_and_is_not_loose() -> None:
    """For random configurations and small changes, no vertex of the drawn arm moves more
    than the bound, and on the median the largest one moves at least a third of it (less
    on a bent arm, whose chords are shorter than its length)."""
    mesh = ArmMesh(DESCRIPTION)
    weights = lever_weights(DESCRIPTION)
    assert weights[0] == 1.0 and weights[1] == weights[2] > weights[3] == weights[4] > 0.1
    rng = np.random.default_rng(3)
    ratios = []
    for _ in range(300):
        q = np.concatenate([[rng.uniform(0.0, 0.08)], rng.uniform(-1.2, 1.2, 4)])
        dq = np.concatenate([[rng.normal(0, 2e-3)], rng.normal(0, 6e-3, 4)])
        moved = np.linalg.norm(mesh_vertices(mesh, q + dq) - mesh_vertices(mesh, q), axis=1)
        bound = displacement_bound_m(dq * weights)
        ratios.append(moved.max() / bound)
    print(
        f"\nlargest vertex displacement / bound: median {np.median(ratios):.2f}, "
        f"max {max(ratios):.2f}"
    )
    assert max(ratios) <= 1.0 + 1e-4  # float32 vertices
    assert np.median(ratios) >= 0.3


def test_one_euro_filter_smooths_at_rest_and_follows_motion() -> None:
    """Noise at rest shrinks several-fold; a ramp is followed with a lag far below what the
    rest cutoff alone would give; a non-positive step restarts it."""
    rng = np.random.default_rng(0)
    dt = 1.0 / TELEMETRY_HZ
    f = OneEuroFilter()
    rest = [f(np.array([rng.normal(0.0, 1e-3)]), dt)[0] for _ in range(500)]
    assert np.std(rest[100:]) < 0.35e-3
    f = OneEuroFilter()
    speed = 0.06  # m/s: a brisk drag's tip speed
    out = [f(np.array([speed * k * dt]), dt)[0] for k in range(100)]
    lag_s = (speed * 99 * dt - out[-1]) / speed
    assert lag_s < 0.05  # the rest cutoff (0.5 Hz) alone would lag 0.32 s
    assert f(np.array([1.0]), 0.0)[0] == 1.0


def telemetry(q: np.ndarray, t_s: float, closed: bool = False) -> TelemetryState:
    return resting_state(int(t_s * 1e9), q=list(q), mode="holding", gripper_closed=closed)


def offers(path: np.ndarray, rate_hz: float = DEFAULT_RATE_HZ, seed: int = 1) -> list[bool]:
    """Whether the gate redraws, for each tick at `rate_hz` of noisy telemetry at 50 Hz
    along `path(t)`; each tick sees the newest state, as the viewer does."""
    rng = np.random.default_rng(seed)
    gate = ArmRedrawGate(DESCRIPTION)
    drawn, last = [], -1
    for tick_s in np.arange(0.0, 4.0, 1.0 / rate_hz):
        k = int(tick_s * TELEMETRY_HZ)
        if k == last:
            continue
        last = k
        t_s = k / TELEMETRY_HZ
        q = path(t_s) + rng.normal(0.0, NOISE)
        drawn.append(gate.offer(q, t_s) is not None)
    return drawn


def test_gate_skips_noise_at_rest_and_follows_a_moving_arm() -> None:
    """At rest (noise only) nearly no tick is redrawn; while the first segment bends at
    0.25 rad/s (7 cm/s at the tip) at least 60 % are."""
    rest = offers(lambda t: REST_Q)
    moving = offers(lambda t: REST_Q + np.array([0.0, 0.25 * t, 0.0, 0.0, 0.0]))
    print(f"\nredrawn: {np.mean(rest):.0%} of ticks at rest, {np.mean(moving):.0%} moving")
    assert np.mean(rest) < 0.1
    assert np.mean(moving) >= 0.6


def test_gate_draws_first_a_step_and_after_reset_or_a_clock_step_back() -> None:
    """The first configuration is drawn, the same one again is not, nor the same stamp; a
    5 mm step of the stage is drawn within three ticks and converges; after `reset` the next
    one is drawn, and so is one stamped earlier (the wall clock stepped back)."""
    gate = ArmRedrawGate(DESCRIPTION)
    dt = 1.0 / DEFAULT_RATE_HZ
    assert gate.offer(REST_Q, 1.0) is not None
    assert gate.offer(REST_Q, 1.0 + dt) is None
    assert gate.offer(REST_Q + 0.01, 1.0 + dt) is None  # the same stamp: the same sample
    step = REST_Q + np.array([5e-3, 0.0, 0.0, 0.0, 0.0])
    drawn = [gate.offer(step, 1.0 + k * dt) for k in range(2, 32)]
    assert any(d is not None for d in drawn[:3])
    last = [d for d in drawn if d is not None][-1]
    assert abs(last[0] - step[0]) < VISIBLE_M
    assert gate.restarts == 0
    gate.reset()
    np.testing.assert_allclose(gate.offer(step, 0.5), step)  # unfiltered, even if older
    assert gate.restarts == 0  # a reset is asked for, not a restart
    np.testing.assert_allclose(gate.offer(REST_Q, 0.25), REST_Q)  # a clock step back: drawn
    assert gate.restarts == 1
    gate.offer(REST_Q, 0.25 + 2 * FILTER_RESET_S)  # a telemetry gap: the filter starts over
    assert gate.restarts == 2


def test_arm_view_redraws_only_visible_changes_and_the_gripper_on_its_own(
    server: viser.ViserServer,
) -> None:
    """`update` says whether the meshes were redrawn and counts both outcomes; the gripper's
    colour follows telemetry even when the arm did not move; `redraw_next` forces one."""
    arm = ArmView(server, DESCRIPTION)
    assert arm.update(telemetry(REST_Q, 1.0))
    vertices = arm.segments.vertices.copy()
    assert not arm.update(telemetry(REST_Q + 1e-4, 1.02, closed=True))
    assert (arm.updates, arm.skipped) == (1, 1)
    np.testing.assert_array_equal(arm.segments.vertices, vertices)
    assert tuple(arm.fingers[0].color) == (235, 90, 60)  # closed: red
    assert not arm.update(telemetry(np.full(5, np.nan), 1.04))  # not drawable
    arm.redraw_next()
    assert arm.update(telemetry(REST_Q + 1e-4, 1.06, closed=True))
    assert arm.updates == 2
