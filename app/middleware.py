"""ASGI middleware: security headers on every response, and a cap on request body size."""

from __future__ import annotations

import json
from typing import Any

from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.errors import ErrorCode, error_body

# No inline script or style anywhere; media and images come from this origin only.
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; media-src 'self'; "
    "object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
)
SECURITY_HEADERS = [
    (b"content-security-policy", CONTENT_SECURITY_POLICY.encode()),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
    (b"cross-origin-opener-policy", b"same-origin"),
]

# For a response that holds a secret (a participant's token, an export): no browser or proxy keeps it.
NO_STORE = {"Cache-Control": "no-store"}


def no_store(response: Response) -> None:
    """A route dependency: the route's JSON answer is kept by no browser or proxy."""
    response.headers.update(NO_STORE)


class SecurityHeaders:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {name.lower() for name, _ in message.get("headers", [])}
                message["headers"] = list(message.get("headers", [])) + [
                    (name, value) for name, value in SECURITY_HEADERS if name not in present
                ]
            await send(message)

        await self.app(scope, receive, send_with_headers)


class BodySizeLimit:
    """Refuse bodies over the limit with 413 before the app reads them (sample-video uploads
    get a larger limit than the JSON API)."""

    def __init__(self, app: ASGIApp, *, default_bytes: int, upload_bytes: int, upload_path_part: str) -> None:
        self.app = app
        self.default_bytes = default_bytes
        self.upload_bytes = upload_bytes
        self.upload_path_part = upload_path_part

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.upload_bytes if self.upload_path_part in scope["path"] else self.default_bytes
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None:
            # The server holds the body to its declared length, so the header is enough.
            if not declared.isdigit() or int(declared) > limit:
                await _refuse(send, limit)
                return
            await self.app(scope, receive, send)
            return
        # Chunked: read it here, up to the limit, then hand the app what was read.
        messages: list[Message] = []
        size = 0
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break
            size += len(message.get("body", b""))
            if size > limit:
                await _refuse(send, limit)
                return
            if not message.get("more_body", False):
                break

        async def replay() -> Message:
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)


async def _refuse(send: Send, limit: int) -> None:
    body = json.dumps(error_body(f"request body too large (limit {limit} bytes)", ErrorCode.body_too_large)).encode()
    headers: list[Any] = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": 413, "headers": headers})
    await send({"type": "http.response.body", "body": body})


# Deeper than any body the API takes (questionnaire answers are two levels), far below where
# Python's parser and encoders run out of stack.
MAX_JSON_DEPTH = 32
_BODILESS_METHODS = (b"GET", b"HEAD", b"OPTIONS")


class _Refused(ValueError):
    pass


def _finite_float(text: str) -> float:
    value = float(text)
    if value in (float("inf"), float("-inf")):
        raise _Refused(f"the number {text[:40]} is too large")
    return value


def _no_constant(name: str) -> float:
    raise _Refused(f"{name} is not a number JSON allows")


def json_body_problem(body: bytes) -> str | None:
    """Why the app must not take this JSON body, or None (also for a body that is not JSON at
    all: FastAPI answers that one itself). Python's parser reads NaN, Infinity and 1e999 as
    floats and FastAPI passes them on; PostgreSQL refuses NUL in text."""
    try:
        value = json.loads(body, parse_constant=_no_constant, parse_float=_finite_float)
    except _Refused as exc:
        return f"{exc}: numbers must be finite"
    except RecursionError:
        return f"the JSON body is nested deeper than {MAX_JSON_DEPTH} levels"
    except ValueError:  # not JSON (or not UTF-8): the route's own parsing says so
        return None
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if depth > MAX_JSON_DEPTH:
            return f"the JSON body is nested deeper than {MAX_JSON_DEPTH} levels"
        if isinstance(item, str):
            if "\x00" in item:
                return "text in the JSON body holds a NUL character (\\u0000), which cannot be stored"
        elif isinstance(item, dict):
            stack.extend((key, depth) for key in item)
            stack.extend((child, depth + 1) for child in item.values())
        elif isinstance(item, list):
            stack.extend((child, depth + 1) for child in item)
    return None


def _is_json(content_type: bytes | None) -> bool:
    """Whether FastAPI reads a body with this content type as JSON (it does with none at all)."""
    if not content_type:
        return True
    media = content_type.split(b";", 1)[0].strip().lower()
    return media == b"application/json" or (media.startswith(b"application/") and media.endswith(b"+json"))


class JsonBodyCheck:
    """One check for every JSON request body, before any route runs: NaN, ±Infinity, a NUL in
    text or absurd nesting is a 422 naming the problem (inside BodySizeLimit, so the body it
    reads is already bounded)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"].encode() in _BODILESS_METHODS:
            await self.app(scope, receive, send)
            return
        if not _is_json(dict(scope.get("headers", [])).get(b"content-type")):
            await self.app(scope, receive, send)
            return
        messages: list[Message] = []
        chunks: list[bytes] = []
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        problem = json_body_problem(body) if body.strip() else None
        if problem is not None:
            payload = json.dumps(error_body(problem, ErrorCode.validation_error)).encode()
            headers = [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode())]
            await send({"type": "http.response.start", "status": 422, "headers": headers})
            await send({"type": "http.response.body", "body": payload})
            return

        async def replay() -> Message:
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)
