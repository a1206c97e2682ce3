"""``safety``: the emergency stop and its deliberate reset.

The stop needs no token and nothing in its request can refuse it: whatever the body is, it
latches (the body is only looked at for a ``source`` to log), so the document declares its body
free-form rather than a schema the handler would ignore. It runs on the event loop itself, so
no busy worker thread can delay it; :func:`latch` is shared with the WebSocket's
``{"type": "estop"}``.
"""
from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, Request

from ...console import ConsoleService
from ...errors import Unavailable
from ..deps import AUTH, REQUEST, ServiceDep, TokenDep
from ..guard import estop_source
from ..models import EstopResetBody
from ..refusals import error_responses

router = APIRouter(tags=["safety"])

#: The e-stop's request body as documented: optional, any content (a JSON object's ``source``
#: string is logged). An empty schema is JSON Schema's "anything".
ESTOP_REQUEST_BODY = {
    "required": False,
    "description": "optional and free-form: any body, or none, latches the stop (whatever its content type); "
                   "a JSON object's 'source' string is logged, e.g. {\"source\": \"foot pedal\"}",
    "content": {"application/json": {"schema": {"description": "any JSON value"}}},
}


async def latch(service: ConsoleService, source: Any, timeout: float = 1.0) -> dict:
    """Latch the emergency stop and await the simulation thread's acknowledgement; a 503 if it
    does not come within ``timeout`` seconds."""
    req = service.loop.request_estop(source)
    end = asyncio.get_running_loop().time() + timeout
    while not req["done"].is_set():
        if asyncio.get_running_loop().time() > end:
            raise Unavailable("the emergency stop was not acknowledged within 1 s: switch the robot off")
        await asyncio.sleep(0.0005)
    return req["ack"]


@router.post("/api/estop", summary="EMERGENCY STOP (no token needed; latches; any body)",
             responses=error_responses(503), openapi_extra={"requestBody": ESTOP_REQUEST_BODY})
async def estop(request: Request, service: ServiceDep) -> dict:
    """Latches whatever the request carries: the body (empty, JSON, a form, garbage, too
    long) is only looked at for a ``source`` to log."""
    try:
        body = await asyncio.wait_for(request.body(), 0.2)
    except Exception:  # a slow, broken or absent body must not delay the stop
        body = b""
    return await latch(service, estop_source(body, request.headers.get("content-type", "")))


@router.post("/api/estop/reset", responses=error_responses(*REQUEST, *AUTH, 409, 503))
def estop_reset(body: EstopResetBody, service: ServiceDep, _auth: TokenDep) -> dict:
    """``confirm`` must be ``true`` (the body model refuses anything else with a 422)."""
    return service.reset_estop()
