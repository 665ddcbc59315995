"""Schemathesis against the live server's `/openapi.json`: generated requests (valid and
invalid) to every operation never get a 5xx, and every response conforms to the documented
status codes, content types and schemas.

Driven through Hypothesis directly (`operation.as_strategy()`): schemathesis' pytest plugin
does not run under this pytest (9.2)."""

from __future__ import annotations

from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from sopra_api_harness import LiveServer

STREAM = "/api/telemetry/stream"
"""Never ends, so it cannot be called like the others (test_api_telemetry.py covers it)."""
NOT_HERE = [schemathesis.checks.ignored_auth]
"""This server runs without `--token`, so a missing token is rightly accepted; the token's
401/403 rules are tested against a server with one (test_api_access.py)."""
EXAMPLES = 40
"""Generated requests per operation."""


@pytest.fixture(scope="module")
def api_schema(live: LiveServer) -> Any:
    document = httpx.get(f"{live.base_url}/openapi.json", timeout=10).json()
    return schemathesis.openapi.from_dict(document).exclude(path=STREAM)


def test_every_operation_is_fuzzed(api_schema: Any) -> None:
    """The schema lists the operations this test is meant to reach (nothing got lost)."""
    labels = {op.ok().label for op in api_schema.get_all_operations()}
    assert {"PUT /api/target", "POST /api/tasks", "GET /api/state", "POST /api/estop"} <= labels


def test_no_5xx_and_responses_conform(api_schema: Any, live: LiveServer, arm: httpx.Client) -> None:
    base_url = live.base_url
    failures = []
    for result in api_schema.get_all_operations():
        operation = result.ok()

        @given(case=operation.as_strategy())
        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def fuzz(case: schemathesis.Case) -> None:
            case.call_and_validate(base_url=base_url, timeout=10, excluded_checks=NOT_HERE)

        try:
            fuzz()
        except Exception as exc:  # collect every operation's failure, then report them all
            failures.append(f"{operation.label}: {exc}")
        # Undo what the operation did (tasks queued, e-stop, a moved target, a lease taken by
        # a generated client) before the next.
        live.free_lease()
        for task in arm.get("/api/tasks").json()["tasks"]:
            if task["status"] in ("queued", "running"):
                arm.delete(task["url"])
        if arm.get("/api/state").json()["mode"] == "estop":
            arm.post("/api/reset")
    assert not failures, "\n\n".join(failures)
