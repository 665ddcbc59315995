"""The REST API (FastAPI): `create_app(runtime, runner)` builds it; one router per resource."""
