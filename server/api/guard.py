"""What stands between the network and the API's handlers: the request-body size limit,
the WebSocket Origin check, JSON-safe copies of what a client sent, and the e-stop's body parser.

- **Body limit**: a body larger than ``max_body_bytes`` is a 413 before anything parses it
  (a 5 MB JSON used to be parsed). The emergency stop is never refused: its body is cut to
  :data:`ESTOP_BODY_BYTES` (it only names the source, for the log).
- **Origin**: browsers send ``Origin`` with every WebSocket handshake, and WebSockets are not
  covered by CORS; without a check any page a sonographer visits could read the console's
  state. Accepted: the API's own origin, the viser console's (same host, its port), and the
  configured ``allowed_origins``. Clients without an ``Origin`` (scripts) are not browsers.
- **Echoes**: non-finite numbers (``NaN``, ``Infinity``, which Python's JSON parser accepts)
  are never echoed raw (that made the 422 handler itself fail with a 500): :func:`finite_safe`.
  The refusals themselves are in :mod:`server.api.refusals`.
"""
from __future__ import annotations

import json
import math
import urllib.parse
from typing import Any, Awaitable, Callable, Iterable

#: Bytes of an e-stop request body that are looked at (the rest is read and dropped).
ESTOP_BODY_BYTES = 4096
ESTOP_PATH = "/api/estop"

Scope = dict[str, Any]
Receive = Callable[[], Awaitable[dict[str, Any]]]
Send = Callable[[dict[str, Any]], Awaitable[None]]


def finite_safe(v: Any) -> Any:
    """A JSON-serialisable copy: non-finite floats become their name, bytes and other
    objects their ``str``."""
    if isinstance(v, float):
        return v if math.isfinite(v) else str(v)
    if isinstance(v, (str, int, bool)) or v is None:
        return v
    if isinstance(v, dict):
        return {str(k): finite_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite_safe(x) for x in v]
    return str(v)


def estop_source(body: bytes, content_type: str) -> str:
    """Best-effort ``source`` of an e-stop body (JSON object or form); ``"api"`` otherwise.
    Never raises: whatever the body is, the stop latches."""
    text = body[:ESTOP_BODY_BYTES].decode("utf-8", "replace").strip()
    if not text:
        return "api"
    try:
        data = json.loads(text)
    except (ValueError, RecursionError):
        data = None
    if isinstance(data, dict):
        src = data.get("source")
        return src if isinstance(src, str) and src.strip() else ("api" if src is None else repr(finite_safe(src)))
    if data is None and "form" in content_type:
        vals = urllib.parse.parse_qs(text).get("source")
        if vals:
            return vals[0]
    return "api"


def origin_allowed(origin: str | None, host: str | None, extra_ports: Iterable[int] = (),
                   allowed: Iterable[str] = ()) -> bool:
    """Whether a WebSocket handshake's ``Origin`` may connect (see the module docstring)."""
    if origin is None:
        return True  # not a browser
    origin = origin.strip().rstrip("/")
    if origin in {a.strip().rstrip("/") for a in allowed}:
        return True
    try:
        o = urllib.parse.urlsplit(origin)
        h = urllib.parse.urlsplit(f"//{host or ''}")
        if o.scheme not in ("http", "https") or not o.hostname:
            return False
        if h.hostname and o.netloc.lower() == (host or "").lower():
            return True  # same origin
        return bool(h.hostname) and o.hostname == h.hostname and o.port in set(extra_ports)
    except ValueError:
        return False


class BodyLimit:
    """ASGI middleware: buffer each HTTP request body up to ``max_bytes`` and answer 413
    beyond it; the e-stop's body is passed through cut instead (it is never refused)."""

    def __init__(self, app: Callable[..., Awaitable[None]], max_bytes: int):
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope.get("type") != "http":
            await self.app(scope, receive, send)
            return
        if scope.get("path") == ESTOP_PATH:
            # Never buffered here: the handler reads what arrives within 0.2 s (cut to
            # ESTOP_BODY_BYTES) and latches; a slow or endless body cannot delay the stop.
            await self.app(scope, _truncating(receive, ESTOP_BODY_BYTES), send)
            return
        limit = self.max_bytes
        declared = next((v for k, v in scope.get("headers", []) if k == b"content-length"), None)
        too_big = False
        if declared is not None:
            try:
                too_big = int(declared) > limit
            except ValueError:
                too_big = False
        chunks, size, more = [], 0, True
        while more and not too_big:
            msg = await receive()
            if msg["type"] != "http.request":  # the client went away
                await self.app(scope, _replay([], msg, receive), send)
                return
            body, more = msg.get("body", b""), msg.get("more_body", False)
            if size + len(body) > limit:
                too_big = True
                break
            size += len(body)
            chunks.append(body)
        if too_big:
            await _send_json(send, 413, {"detail": f"request body too large: at most {self.max_bytes} bytes"})
            return
        scope = dict(scope)
        scope["headers"] = [(k, v) for k, v in scope.get("headers", []) if k != b"content-length"] + [
            (b"content-length", str(size).encode())]
        await self.app(scope, _replay(chunks, None, receive), send)


def _truncating(upstream: Receive, limit: int) -> Receive:
    """The client's body messages, cut after ``limit`` bytes in all."""
    seen = [0]

    async def receive() -> dict[str, Any]:
        msg = await upstream()
        if msg["type"] == "http.request":
            body = msg.get("body", b"")
            keep = body[:max(0, limit - seen[0])]
            seen[0] += len(keep)
            msg = {**msg, "body": keep}
        return msg
    return receive


def _replay(chunks: list[bytes], after: dict[str, Any] | None, upstream: Receive) -> Receive:
    """The buffered body as one message, then the client's own messages (a disconnect)."""
    sent = [False]

    async def receive() -> dict[str, Any]:
        if not sent[0]:
            sent[0] = True
            if after is not None:
                return after
            return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
        return await upstream()
    return receive


async def _send_json(send: Send, status: int, content: dict[str, Any]) -> None:
    body = json.dumps(content).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})
