"""The API tests' live server: a real `Runtime`, `TaskRunner` and uvicorn on a free port, all
on one asyncio loop in a background thread, with a `sopra bridge sim` child so the arm is
live. Tests talk to it over HTTP from the test thread (httpx, sync). Defined in
tests/sopra_test_support.py, shared with other tests."""

from __future__ import annotations

from sopra_test_support import LiveServer, free_port, wait_for

__all__ = ["LiveServer", "free_port", "wait_for"]
