"""Durable task records (`TaskStore`): one SQLite file under `--data-dir`.

The task runner saves a task when it is submitted (before `POST /api/tasks` answers 202) and
on every transition, so a task list survives a crash. On opening, tasks a previous server
run left `queued` or `running` are marked `interrupted` ("server restarted"): they are never
resumed, so nothing moves after a restart until an operator acts.

WAL journal with `synchronous=NORMAL`: a commit is in the OS once it returns (it survives
`kill -9` of the server; only a power loss may drop the newest commits). Use it from one
thread (the runtime's loop).
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path
from typing import Any, NamedTuple

RESTART_REASON = "server restarted"
UNFINISHED = ("queued", "running")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS tasks (
    id          TEXT PRIMARY KEY,
    kind        TEXT NOT NULL,
    spec        TEXT NOT NULL,
    status      TEXT NOT NULL,
    created_ns  INTEGER NOT NULL,
    started_ns  INTEGER,
    finished_ns INTEGER,
    error       TEXT,
    progress    TEXT NOT NULL,
    result      TEXT NOT NULL,
    run_id      TEXT NOT NULL
)
"""


class StoredTask(NamedTuple):
    """A task row as stored (spec and result decoded from JSON)."""

    id: str
    kind: str
    spec: dict[str, Any]
    status: str
    created_ns: int
    started_ns: int | None
    finished_ns: int | None
    error: str | None
    progress: str
    result: dict[str, Any]
    run_id: str
    """Which server run created it (its start time in ns, as a string)."""


_COLUMNS = StoredTask._fields


class TaskStore:
    """Tasks in SQLite at `path` (created with its folder); `close()` when done."""

    def __init__(self, path: Path | str, run_id: str | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.run_id = run_id or str(time.time_ns())
        self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.execute(_SCHEMA)

    def close(self) -> None:
        self._db.close()

    def save(
        self,
        *,
        id: str,
        kind: str,
        spec: dict[str, Any],
        status: str,
        created_ns: int,
        started_ns: int | None,
        finished_ns: int | None,
        error: str | None,
        progress: str,
        result: dict[str, Any],
    ) -> None:
        """Insert or update one task (committed when this returns)."""
        row = (
            id,
            kind,
            json.dumps(spec),
            status,
            created_ns,
            started_ns,
            finished_ns,
            error,
            progress,
            json.dumps(result),
            self.run_id,
        )
        self._db.execute(
            f"INSERT INTO tasks ({', '.join(_COLUMNS)}) VALUES ({', '.join('?' * len(row))}) "
            "ON CONFLICT(id) DO UPDATE SET status=excluded.status, "
            "started_ns=excluded.started_ns, finished_ns=excluded.finished_ns, "
            "error=excluded.error, progress=excluded.progress, result=excluded.result",
            row,
        )

    def interrupt_unfinished(self, reason: str = RESTART_REASON) -> list[str]:
        """Mark every queued or running task of earlier runs `interrupted`; their ids."""
        now = time.time_ns()
        self._db.execute("BEGIN IMMEDIATE")
        try:
            ids = [
                r[0]
                for r in self._db.execute(
                    "SELECT id FROM tasks WHERE status IN (?, ?) AND run_id != ?",
                    (*UNFINISHED, self.run_id),
                )
            ]
            self._db.executemany(
                "UPDATE tasks SET status='interrupted', error=?, progress='interrupted', "
                "finished_ns=? WHERE id=?",
                [(reason, now, i) for i in ids],
            )
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        self._db.execute("COMMIT")
        return ids

    def load(self) -> list[StoredTask]:
        """Every stored task, oldest first."""
        rows = self._db.execute(
            f"SELECT {', '.join(_COLUMNS)} FROM tasks ORDER BY created_ns, rowid"
        ).fetchall()
        tasks = [StoredTask._make(row) for row in rows]
        return [t._replace(spec=json.loads(t.spec), result=json.loads(t.result)) for t in tasks]
