"""Text the databases cannot store is refused with a 422 naming where it is.

A NUL character (U+0000): PostgreSQL cannot store one in text (its driver raised, a 500) and
SQLite's C strings end at one, so neither database is asked to. `RejectNul` checks a request's
path, query and JSON body before any route runs (the 422 names the field, as FastAPI's own
do); `forbid_nul_text` is the backstop on the engine for what arrives another way (a multipart
form's fields, a file name): a statement with such a parameter is not sent. Text longer than
its column (an uploaded file's name over 500 characters: PostgreSQL raised, a 500, and SQLite
stored it whole) is refused before the row is written (`check_text_lengths`, on every table).
Either way the request's transaction rolls back whole."""

from __future__ import annotations

import json
import re
from typing import Any
from urllib.parse import parse_qsl

from fastapi.responses import JSONResponse
from sqlalchemy import String, event
from sqlalchemy.engine import Engine
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.errors import Unprocessable
from backend.orm import Base

MESSAGE = "text may not contain a NUL character (U+0000)"


def nul_location(value: Any, loc: tuple = ()) -> tuple | None:
    """Where in a decoded JSON value (dicts, lists, strings) a key or string holds a NUL ->
    its location (keys and list indices), or None."""
    if isinstance(value, str):
        return loc if "\x00" in value else None
    if isinstance(value, dict):
        for k, v in value.items():
            if "\x00" in str(k):
                return (*loc, k)
            found = nul_location(v, (*loc, k))
            if found is not None:
                return found
    if isinstance(value, list):
        for i, v in enumerate(value):
            found = nul_location(v, (*loc, i))
            if found is not None:
                return found
    return None


def _refusal(loc: list) -> JSONResponse:
    return JSONResponse(
        {"detail": [{"loc": loc, "msg": MESSAGE, "type": "value_error"}]}, status_code=422
    )


def _query_location(query: bytes) -> list | None:
    """The query parameter (its name) whose name or value holds a NUL, or None."""
    if b"%00" not in query.lower() and b"\x00" not in query:
        return None
    for name, val in parse_qsl(query.decode("latin-1"), keep_blank_values=True):
        if "\x00" in name or "\x00" in val:
            return ["query", name.replace("\x00", "")]
    return None


class RejectNul:
    """ASGI middleware: a NUL in the path, a query parameter or a JSON body's keys and strings
    -> 422 {"detail": [{"loc": [...], "msg": MESSAGE}]} before any route runs. A JSON body is
    read whole (its size is `BodyLimit`'s to cap) and handed on unchanged; other bodies
    stream through untouched."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if "\x00" in scope.get("path", ""):
            await _refusal(["path"])(scope, receive, send)
            return
        at = _query_location(scope.get("query_string", b""))
        if at is not None:
            await _refusal(at)(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        ctype = headers.get(b"content-type", b"").split(b";")[0].strip().lower()
        if not (ctype == b"application/json" or ctype.endswith(b"+json")):
            await self.app(scope, receive, send)
            return
        chunks, more = [], True
        while more:
            message = await receive()
            if message["type"] != "http.request":  # the client went away: nothing to answer
                return
            chunks.append(message.get("body", b""))
            more = bool(message.get("more_body", False))
        body = b"".join(chunks)
        if b"\\u0000" in body:  # only then is it worth decoding here
            try:
                found = nul_location(json.loads(body))
            except ValueError:  # not JSON: the route's own parsing says so
                found = None
            if found is not None:
                await _refusal(["body", *found])(scope, receive, send)
                return
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


def _nul_parameter(parameters: Any, names: Any = None) -> str | None:
    """The name of a statement parameter that is text holding a NUL (positional ones named by
    `names`, the compiled statement's, where known), or None."""
    rows = parameters if isinstance(parameters, list) else [parameters]
    for row in rows:
        items = row.items() if isinstance(row, dict) else enumerate(row or ())
        for key, value in items:
            if isinstance(value, str) and "\x00" in value:
                if isinstance(key, int):
                    return str(names[key]) if names and key < len(names) else ""
                return str(key)
    return None


def forbid_nul_text(engine: Engine) -> None:
    """Refuse (422, `Unprocessable`) any statement on `engine` with a text parameter holding a
    NUL, on SQLite as on PostgreSQL, before it is sent."""

    @event.listens_for(engine, "before_cursor_execute")
    def _no_nul(_conn, _cursor, _statement, parameters, context, _many) -> None:  # noqa: ANN001
        names = getattr(getattr(context, "compiled", None), "positiontup", None)
        name = _nul_parameter(parameters, names)
        if name is not None:
            # bound names are the column's, numbered where a statement binds it more than once
            field = re.sub(r"(__\d+|_m?\d+)$", "", name) if name[:1].isalpha() else "a text field"
            raise Unprocessable([{"loc": ["body", field], "msg": MESSAGE, "type": "value_error"}])


def _overlong(mapper: Any, target: Any) -> tuple[str, int, int] | None:
    """(attribute, its column's length, the value's) of the first text value of `target`
    longer than its column allows, or None."""
    for column in mapper.columns:
        limit = getattr(column.type, "length", None)
        if not isinstance(column.type, String) or not limit:
            continue
        key = mapper.get_property_by_column(column).key
        value = target.__dict__.get(key)
        if isinstance(value, str) and len(value) > limit:
            return key, int(limit), len(value)
    return None


def check_text_lengths(mapper: Any, _connection: Any, target: Any) -> None:
    """Mapper event (before insert and update, every table): a text value longer than its
    column -> 422 naming the attribute, before anything is written."""
    found = _overlong(mapper, target)
    if found is not None:
        key, limit, n = found
        msg = f"at most {limit} characters ({n} given)"
        raise Unprocessable([{"loc": ["body", key], "msg": msg, "type": "string_too_long"}])


event.listen(Base, "before_insert", check_text_lengths, propagate=True)
event.listen(Base, "before_update", check_text_lengths, propagate=True)
