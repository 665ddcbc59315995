"""Root of the tests. Its directory is on `sys.path` (pytest's default "prepend" import mode
puts it there when it loads this file), so test modules and conftests anywhere below import
the shared helpers as `sopra_test_support`."""

import gc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

_TESTS = Path(__file__).resolve().parent

# Which tests start real processes (servers, bridges, a simulator) — the `system` marker — by
# directory or module; `browser` and `slow` are marked on the tests themselves.
_SYSTEM = [
    "system",
    "hw/sim/test_bridge_process.py",
    "hw/festo",
    "hw/qualisys",
    "webapp/api",
    "webapp/viewer/test_viewer_live.py",
    "webapp/viewer/test_viewer_access.py",
    "webapp/core/test_lifetime.py",
    "webapp/test_monitor.py",
    "webapp/experiments/test_tasks_experiment.py",
    "webapp/experiments/test_report_experiment.py",
]


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        where = item.path.relative_to(_TESTS).as_posix()
        if any(where == p or where.startswith(p + "/") for p in _SYSTEM):
            item.add_marker(pytest.mark.system)


def pytest_collection_finish(session: pytest.Session) -> None:
    """Freeze what the imports and the collection built out of the collector's walk.

    That is ~210 000 objects, and a full collection walked them all: 190–570 ms with every
    thread of this process stopped, longer on a loaded machine. The in-process servers' loops
    then missed the bridges' 100 ms watchdog and the 0.5 s stale-mocap limit (safe mode),
    which `sopra serve` does not. The collector skips frozen objects; reference counting
    still frees them. Only done while this is the process's one thread: no collection can
    be running elsewhere (webapp/core/collector.py)."""
    from webapp.core.collector import freeze_imported_heap

    freeze_imported_heap()


_collecting = [0]
"""Collections under way (a collection paused in a finalizer on another thread counts)."""


def _count_collections(phase: str, _info: dict[str, Any]) -> None:
    _collecting[0] += 1 if phase == "start" else -1


gc.callbacks.append(_count_collections)


@pytest.fixture(scope="module", autouse=True)
def _young_heap_per_module() -> None:
    """Collect, then freeze what the earlier modules left, before a module's fixtures start.

    What the tests keep alive grows through the session (reports, hypothesis' data): in a
    full suite on a loaded 2-core VM, full collections stopped the in-process servers for
    up to 0.4 s, which vents their bridges and latches stale mocap. Frozen, those objects
    are never walked again. Skipped while a collection is under way on another thread: the
    freeze would take objects from under it (webapp/core/collector.py)."""
    if _collecting[0] == 0:
        gc.collect()
        if _collecting[0] == 0:
            gc.freeze()


@pytest.fixture(scope="session", autouse=True)
def _zenoh_threads_as_sopra_serve_starts_them() -> Iterator[None]:
    """The first Zenoh session of this process, opened inside `spawning_at` as `sopra serve`
    opens its link: Zenoh's thread pools belong to the process and keep the scheduling of the
    thread that started them, so every in-process server of the tests then runs its link the
    way the served one does (SCHED_FIFO below the loop where the OS allows, else normal).
    Without it the first test's normal-priority pools starve behind the bridges (SCHED_FIFO)
    and other load, and a loaded machine drops the in-process server's commands."""
    from hw.session import ZenohSettings, open_session
    from webapp.core.scheduling import spawning_at

    with spawning_at():
        session = open_session(ZenohSettings())
    yield
    session.close()


@pytest.fixture(scope="session", autouse=True)
def _compiled_math_cached() -> None:
    """Compile the model's math (control/jit.py) once, before any test starts processes: the
    first process after an install compiles and caches it, later ones load the cache, so
    no server or bridge a test starts pays the compilation against its start-up time."""
    import numpy as np

    from control import load_robot

    robot = load_robot()
    robot.update(np.zeros(robot.nq), np.zeros(robot.nq))
    robot.forward_terms(np.zeros(robot.nq), np.zeros(robot.nq))
