"""The WebSockets: the state stream (``/api/ws``, which also carries lease heartbeats and the
emergency stop) and the live ultrasound frames (``/api/ws/frames``).

WebSockets are not covered by CORS, so each handshake's ``Origin`` is checked
(:func:`server.api.guard.origin_allowed`) before anything is sent. A bad client message gets an
error reply; it never closes the stream.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import logging

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from ...console import ConsoleService
from ...errors import ConsoleError
from ..deps import FramesDep, ServiceDep
from ..guard import finite_safe, origin_allowed
from .safety import latch

log = logging.getLogger(__name__)
router = APIRouter()


async def admit(websocket: WebSocket, service: ConsoleService) -> bool:
    """Accept a WebSocket from an allowed Origin; refuse (HTTP 403) any other web page."""
    ports = [p for p in (service.viser_port,) if p]
    if origin_allowed(websocket.headers.get("origin"), websocket.headers.get("host"), ports,
                      service.config.allowed_origins):
        await websocket.accept()
        return True
    log.warning("WebSocket from origin %r refused", websocket.headers.get("origin"))
    await websocket.close(code=1008)
    return False


async def on_message(websocket: WebSocket, service: ConsoleService, text: str) -> None:
    """One client message; anything wrong gets an error reply, never a closed stream."""
    try:
        data = json.loads(text)
    except (ValueError, RecursionError):
        if text.strip().lower() in ("estop", "stop"):
            await latch(service, "websocket")
            return
        await websocket.send_json({"type": "error", "detail": "messages must be JSON objects: "
                                   "{\"type\": \"heartbeat\", \"lease\": \"<id>\"} or {\"type\": \"estop\"}"})
        return
    kind = data.get("type") if isinstance(data, dict) else None
    if kind == "estop":  # whatever else the message carries
        ack = await latch(service, data.get("source", "websocket"))
        await websocket.send_json({"type": "estop", **finite_safe(ack)})
    elif kind == "heartbeat":
        lease = data.get("lease")
        if not isinstance(lease, str) or not lease.strip():
            await websocket.send_json({"type": "error", "detail": "a heartbeat needs 'lease': the lease id "
                                       "string from POST /api/control/acquire"})
            return
        try:
            service.leases.renew(lease)
        except ConsoleError as e:
            await websocket.send_json({"type": "error", "detail": e.message})
    else:
        await websocket.send_json({"type": "error", "detail": "unknown message type; use 'heartbeat' or 'estop'"})


async def _receive(websocket: WebSocket, service: ConsoleService) -> None:
    """Answer the client's messages until it disconnects."""
    while True:
        msg = await websocket.receive()
        if msg["type"] == "websocket.disconnect":
            return
        text = msg.get("text")
        if text is None:
            text = (msg.get("bytes") or b"").decode("utf-8", "replace")
        try:
            await on_message(websocket, service, text)
        except (WebSocketDisconnect, RuntimeError):
            return
        except Exception as e:  # keep the stream: report instead
            log.exception("WebSocket message failed")
            with contextlib.suppress(Exception):
                await websocket.send_json({"type": "error", "detail": f"message failed: {e}"})


@router.websocket("/api/ws")
async def ws(websocket: WebSocket, service: ServiceDep, stream: bool = True) -> None:
    """State at ``stream_hz`` (JSON; ``stream=false``: none, for a heartbeat-only socket).
    Send ``{"type": "heartbeat", "lease": ...}`` to keep a control lease alive,
    ``{"type": "estop"}`` to stop. A bad message gets ``{"type": "error", "detail": ...}``."""
    if not await admit(websocket, service):
        return
    period = 1.0 / service.config.stream_hz
    reader = asyncio.create_task(_receive(websocket, service))
    try:
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while not reader.done():
            if stream:
                await websocket.send_json({"type": "state", **service.state()})
            next_t += period
            await asyncio.sleep(max(0.0, next_t - loop.time()))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        reader.cancel()
        with contextlib.suppress(BaseException):
            await reader


@router.websocket("/api/ws/frames")
async def ws_frames(websocket: WebSocket, service: ServiceDep, frames: FramesDep, annotated: bool = True,
                    labels: bool = False) -> None:
    """The live ultrasound display frames as binary JPEG messages (as rendered, up to
    ``display_fps``); ``annotated`` (default): with the depth scale in cm and the
    orientation marker; ``labels``: also the vessel names (simulation only)."""
    if not await admit(websocket, service):
        return
    last = -1
    poll = 0.25 / service.config.display_fps
    try:
        while True:
            fid, data = frames.latest_jpeg(annotated, labels)
            if fid != last and data:
                await websocket.send_bytes(data)
                last = fid
            await asyncio.sleep(poll)
    except (WebSocketDisconnect, RuntimeError):
        pass
