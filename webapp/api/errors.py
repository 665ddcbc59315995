"""Error bodies: every failure is JSON `{"detail": "<one actionable line>"}`.

FastAPI's own 422 body is a list of pydantic errors that echoes the input, which can hold a
NaN and then fails to serialize (a 500 instead of a 422). Here validation errors become one
readable line (plus `errors`, a list for programs, without the input); unknown routes,
wrong methods, unparseable or oversized bodies and unexpected exceptions get the same shape.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

_log = logging.getLogger(__name__)

TAG_CHOICES = {"kind": "'trajectory' or 'pick_place'", "shape": "'helix', 'circle' or 'line'"}
"""What a discriminator field may be, for the message when it is missing."""
_PARSE_ERROR = "There was an error parsing the body"
_SOURCES = {"query": "query parameter ", "path": "path parameter ", "header": "header "}


def field_path(loc: Sequence[Any], body: Any) -> str:
    """`position_m[1]` from pydantic's loc ("body", "position_m", 1).

    Union tags in the loc (`("body", "trajectory", "line", "params", …)`) are not fields of
    the sent document; walking the body tells them apart: a segment that is neither a key nor
    an index of the current value is a tag, unless it is the last one (a missing field).
    """
    if not loc:
        return ""
    source, rest = loc[0], list(loc[1:])
    prefix = _SOURCES.get(str(source), "")
    if source != "body":
        return prefix + ".".join(str(s) for s in rest)
    out = ""
    cur = body
    for i, seg in enumerate(rest):
        last = i == len(rest) - 1
        if isinstance(seg, int) and isinstance(cur, list) and 0 <= seg < len(cur):
            out, cur = f"{out}[{seg}]", cur[seg]
        elif isinstance(cur, dict) and seg in cur:
            out, cur = (f"{out}.{seg}" if out else str(seg)), cur[seg]
        elif last or not isinstance(cur, dict):
            out = f"{out}.{seg}" if out else str(seg)
            cur = None
    return out


def _message(err: dict[str, Any]) -> str:
    """Pydantic's message, reworded where it does not say what to send."""
    kind, msg, ctx = err.get("type", ""), err.get("msg", ""), err.get("ctx") or {}
    value = err.get("input")
    if kind == "finite_number":
        return "must be a finite number (NaN and Infinity are not accepted)"
    if kind == "float_type":
        if isinstance(value, int) and not isinstance(value, bool):
            return "number too large (must be a finite number)"
        return f"must be a number, got {_json_type(value)}"
    if kind == "bool_type":
        return f"must be true or false, got {_json_type(value)}"
    if kind == "missing":
        return "required"
    if kind == "extra_forbidden":
        return "unknown field (check the spelling; see /docs)"
    if kind in ("model_attributes_type", "dict_type", "model_type"):
        return f"must be a JSON object, got {_json_type(value)}"
    if kind == "list_type":
        return f"must be a list, got {_json_type(value)}"
    if kind in ("union_tag_not_found", "union_tag_invalid"):
        disc = str(ctx.get("discriminator", "")).strip("'").removesuffix("()").lstrip("_")
        choices = TAG_CHOICES.get(disc) or ctx.get("expected_tags")
        if kind == "union_tag_invalid":
            return f"{disc} {ctx.get('tag')!r} is unknown: one of {choices}"
        return f"field {disc!r} is required" + (f": one of {choices}" if choices else "")
    return msg[0].lower() + msg[1:] if msg else kind


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


def describe_validation(exc: RequestValidationError) -> tuple[str, list[dict[str, str]]]:
    """One line for people and a list of `{field, msg, type}` for programs."""
    errors = []
    body = exc.body
    for err in exc.errors():
        loc = tuple(err.get("loc", ()))
        if err.get("type") == "json_invalid":
            reason = (err.get("ctx") or {}).get("error", "invalid JSON")
            pos = loc[1] if len(loc) > 1 else "?"
            errors.append(
                {
                    "field": "",
                    "msg": f"malformed JSON at character {pos}: {reason}",
                    "type": "json_invalid",
                }
            )
            continue
        where = field_path(loc, body)
        msg = _message(err)
        if loc == ("body",) and err.get("type") == "missing":
            msg = "a JSON body is required (Content-Type: application/json); see /docs"
        elif (
            loc == ("body",)
            and isinstance(body, bytes)
            and err.get("type") in ("model_attributes_type", "dict_type", "model_type")
        ):
            msg = "the body must be JSON sent with Content-Type: application/json"
        errors.append({"field": where, "msg": msg, "type": str(err.get("type", ""))})
    parts = [f"{e['field']}: {e['msg']}" if e["field"] else e["msg"] for e in errors]
    return "invalid request: " + "; ".join(parts), errors


async def validation_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    detail, errors = describe_validation(exc)
    return JSONResponse({"detail": detail, "errors": errors}, status_code=422)


async def http_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    status, detail = exc.status_code, exc.detail
    headers = dict(exc.headers or {})
    if status == 404 and detail == "Not Found":
        detail = f"no such route: {request.method} {request.url.path} (the API is listed at /docs)"
    elif status == 405:
        allowed = headers.get("allow") or headers.get("Allow") or "?"
        detail = f"{request.method} is not allowed on {request.url.path} (allowed: {allowed})"
    elif status == 400 and detail == _PARSE_ERROR:
        # e.g. invalid UTF-8 or JSON nested too deeply for the parser
        status, detail = 422, "invalid request: malformed JSON body (could not be parsed)"
    body: dict[str, Any] = {"detail": str(detail)}
    if status == 422:
        body["errors"] = [{"field": "", "msg": str(detail), "type": "json_invalid"}]
    return JSONResponse(body, status_code=status, headers=headers or None)


async def unexpected_handler(request: Request, exc: Exception) -> JSONResponse:
    _log.exception("unhandled error in %s %s", request.method, request.url.path)
    return JSONResponse(
        {"detail": f"internal error ({type(exc).__name__}: {exc}); the server keeps running"},
        status_code=500,
    )


class BodyLimit:
    """ASGI middleware: request bodies over `max_bytes` get a JSON 413.

    (FastAPI's own `max_body_size` answers in plain text when Content-Length is too big.)
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = Headers(scope=scope).get("content-length")
        too_large = f"request body too large (the limit is {self.max_bytes} bytes)"
        if length is not None and (not length.isdigit() or int(length) > self.max_bytes):
            await JSONResponse({"detail": too_large}, status_code=413)(scope, receive, send)
            return
        total = 0

        async def limited() -> Message:
            nonlocal total
            message = await receive()
            if message["type"] == "http.request":
                total += len(message.get("body", b""))
                if total > self.max_bytes:
                    raise StarletteHTTPException(413, too_large)
            return message

        await self.app(scope, limited, send)


def install(app: FastAPI, max_body_bytes: int) -> None:
    """Register the handlers and the body limit on `app`."""
    app.add_middleware(BodyLimit, max_bytes=max_body_bytes)
    app.add_exception_handler(RequestValidationError, validation_handler)
    app.add_exception_handler(StarletteHTTPException, http_handler)
    app.add_exception_handler(Exception, unexpected_handler)
