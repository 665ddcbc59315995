"""The status lines of the panel: mode, faults, link, mocap age, task, last refused target."""

from __future__ import annotations

import contextlib
from typing import Any

from hw.messages import TelemetryState


def current_task(runner: Any) -> tuple[Any | None, Any | None]:
    """(running task or None, most recently finished task or None) of a `TaskRunner`."""
    if runner is None:
        return None, None
    current = getattr(runner, "current", None)
    if current is None:
        pair = getattr(runner, "_current", None)
        current = pair[0] if pair else None
    tasks: list[Any] = []
    with contextlib.suppress(RuntimeError):  # the dict may change while it is copied
        tasks = list(getattr(runner, "tasks", {}).values())
    finished = [t for t in tasks if t.finished_ns is not None]
    last = max(finished, key=lambda t: t.finished_ns) if finished else None
    return current, last


def _task_line(task: Any) -> str:
    shape = task.spec.get("shape") if isinstance(task.spec, dict) else None
    kind = f"{task.kind} ({shape})" if shape else task.kind
    return f"{kind} `{task.id[:6]}`"


def status_markdown(runtime: Any, state: TelemetryState, target_note: str = "") -> str:
    """Markdown of the current status (a few short lines)."""
    prismatic = (
        f"prismatic on, {state.q[0] * 100:.1f} cm"
        if state.prismatic_enabled
        else f"prismatic locked at {state.q[0] * 100:.1f} cm"
    )
    mode = state.mode.upper() if state.mode in ("safe", "estop") else state.mode
    lines = [
        f"**{mode}** · {prismatic} · gripper {'closed' if state.gripper_closed else 'open'}",
        f"tip error {state.tip_error_m * 100:.2f} cm",
        "faults: " + ("; ".join(state.faults) if state.faults else "none"),
    ]
    link = getattr(runtime, "link", None)
    if link is not None:
        valves = "up" if link.valves_alive else "**down**"
        mocap = "up" if link.mocap_alive else "**down**"
        age = (
            "no frame yet"
            if state.mocap_age_s is None
            else f"frame age {state.mocap_age_s * 1e3:.0f} ms"
        )
        lines.append(f"link: valves {valves} · mocap {mocap}, {age}")
    current, last = current_task(getattr(runtime, "tasks", None))
    if current is not None:
        lines.append(f"task: {_task_line(current)} — {current.progress}")
    elif last is not None:
        status = getattr(last.status, "value", last.status)
        error = f": {last.error}" if last.error else ""
        lines.append(f"last task: {_task_line(last)} {status}{error}")
    else:
        lines.append("task: none")
    if target_note:
        lines.append(target_note)
    return "  \n".join(lines)
