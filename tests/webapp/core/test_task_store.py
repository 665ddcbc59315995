"""The task store: tasks persisted on submit and on every transition; after a restart the
unfinished ones are `interrupted` and never resumed."""

from __future__ import annotations

import asyncio
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from webapp.core.recording import Recorder
from webapp.core.task_runner import TaskRunner, TaskStatus
from webapp.core.task_store import RESTART_REASON, TaskStore


def _row(id: str, status: str, created_ns: int = 1) -> dict[str, Any]:
    return dict(
        id=id,
        kind="trajectory",
        spec={"shape": "circle", "params": {"center_m": (0.0, 0.0, -0.3)}},
        status=status,
        created_ns=created_ns,
        started_ns=None,
        finished_ns=None,
        error=None,
        progress=status,
        result={},
    )


def test_save_load_round_trip(tmp_path: Path) -> None:
    """A saved task loads back as saved; saving again updates it in place."""
    store = TaskStore(tmp_path / "d" / "tasks.sqlite3", run_id="run1")
    store.save(**_row("a", "queued", 1))
    store.save(**_row("b", "queued", 2))
    store.save(**{**_row("a", "succeeded", 1), "result": {"mean_tip_error_m": 0.002}})
    rows = store.load()
    assert [r.id for r in rows] == ["a", "b"]
    assert rows[0].status == "succeeded" and rows[0].result == {"mean_tip_error_m": 0.002}
    assert rows[1].spec == {"shape": "circle", "params": {"center_m": [0.0, 0.0, -0.3]}}
    assert rows[1].run_id == "run1"
    store.close()


def test_interrupt_unfinished_of_earlier_runs(tmp_path: Path) -> None:
    """Reopened by a new run, queued and running tasks become interrupted; finished stay."""
    path = tmp_path / "tasks.sqlite3"
    old = TaskStore(path, run_id="old")
    for i, status in enumerate(("queued", "running", "succeeded", "failed", "cancelled")):
        old.save(**_row(status, status, i))
    old.close()
    new = TaskStore(path, run_id="new")
    new.save(**_row("mine", "queued", 9))
    assert sorted(new.interrupt_unfinished()) == ["queued", "running"]
    status = {r.id: (r.status, r.error) for r in new.load()}
    assert status == {
        "queued": ("interrupted", RESTART_REASON),
        "running": ("interrupted", RESTART_REASON),
        "succeeded": ("succeeded", None),
        "failed": ("failed", None),
        "cancelled": ("cancelled", None),
        "mine": ("queued", None),
    }
    assert new.interrupt_unfinished() == []
    new.close()


class _Runtime(SimpleNamespace):
    """The part of `Runtime` the runner's bookkeeping uses."""

    def __init__(self) -> None:
        super().__init__(events=[], recorder=Recorder(), control=None)

    def event(self, kind: str, detail: str, **data: Any) -> None:
        self.events.append((kind, detail, data))


def _stored(path: Path) -> dict[str, str]:
    store = TaskStore(path, run_id="reader")
    try:
        return {r.id: r.status for r in store.load()}
    finally:
        store.close()


def test_runner_persists_and_restart_interrupts(tmp_path: Path) -> None:
    """Submit stores at once, running is stored; a new runner on the same file lists the
    tasks as interrupted ("server restarted") and starts none of them."""
    path = tmp_path / "tasks.sqlite3"
    started: list[str] = []

    async def first_run() -> tuple[str, str]:
        runner = TaskRunner(_Runtime(), TaskStore(path, run_id="1"))  # type: ignore[arg-type]

        async def forever(task: Any) -> None:
            started.append(task.id)
            await asyncio.sleep(3600)

        runner._execute = forever  # type: ignore[method-assign]
        a = runner.submit("trajectory", {"shape": "helix", "params": {}})
        assert _stored(path) == {a.id: "queued"}  # stored before submit returned
        b = runner.submit("pick_place", {"pick_m": [0.1, 0, -0.4], "place_m": [0, 0.1, -0.4]})
        job = asyncio.create_task(runner.run())
        for _ in range(100):
            await asyncio.sleep(0.01)
            if a.status == TaskStatus.running:
                break
        assert _stored(path) == {a.id: "running", b.id: "queued"}
        # a crash: the process dies with the task running; nothing more is written
        runner.store = None
        job.cancel()
        return a.id, b.id

    a_id, b_id = asyncio.run(first_run())
    assert started == [a_id]

    async def second_run() -> TaskRunner:
        runtime = _Runtime()
        runner = TaskRunner(runtime, TaskStore(path, run_id="2"))  # type: ignore[arg-type]
        runner._execute = lambda task: started.append(task.id)  # type: ignore[assignment,method-assign]
        job = asyncio.create_task(runner.run())
        await asyncio.sleep(0.2)
        job.cancel()
        assert [e for e in runtime.events if e[0] == "task"] == [
            ("task", f"task {i} interrupted: server restarted", {"id": i, "status": "interrupted"})
            for i in (a_id, b_id)
        ]
        return runner

    runner = asyncio.run(second_run())
    assert started == [a_id]  # nothing resumed
    tasks = {t.id: t for t in runner.list()}
    assert list(tasks) == [a_id, b_id]
    for task in tasks.values():
        assert task.status == TaskStatus.interrupted
        assert task.error == RESTART_REASON
    assert tasks[b_id].spec["pick_m"] == [0.1, 0, -0.4]
    assert _stored(path) == {a_id: "interrupted", b_id: "interrupted"}


def test_transitions_are_stored(tmp_path: Path) -> None:
    """Succeeded, failed and cancelled are written as they happen."""
    path = tmp_path / "tasks.sqlite3"

    async def main() -> dict[str, str]:
        runner = TaskRunner(_Runtime(), TaskStore(path, run_id="1"))  # type: ignore[arg-type]
        runner._hold = lambda: None  # type: ignore[method-assign]

        async def execute(task: Any) -> None:
            if task.spec["shape"] == "line":
                raise RuntimeError("boom")
            task.result = {"ok": 1}

        runner._execute = execute  # type: ignore[method-assign]
        ok = runner.submit("trajectory", {"shape": "circle"})
        bad = runner.submit("trajectory", {"shape": "line"})
        gone = runner.submit("trajectory", {"shape": "helix"})
        runner.cancel(gone.id)
        job = asyncio.create_task(runner.run())
        await asyncio.sleep(0.1)
        job.cancel()
        return {ok.id: "succeeded", bad.id: "failed", gone.id: "cancelled"}

    expected = asyncio.run(main())
    assert _stored(path) == expected
