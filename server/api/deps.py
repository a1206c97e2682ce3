"""What the API's handlers share: the console service, the token and control-lease checks, the
documented refusals, and the display-frame encoder.

Each dependency is declared once as an ``Annotated`` alias; a handler names the ones it needs
in its signature (``service: ServiceDep``, ``_lease: LeaseDep``). FastAPI resolves a
dependency once per request, so a check that also needs the service shares the handler's.
"""
from __future__ import annotations

from typing import Annotated, Any, Callable, Iterator, Optional

from fastapi import Depends, Header
from starlette.requests import HTTPConnection

from ..console import ConsoleService
from ..control import Lease
from ..errors import InvalidRequest
from .frames import DisplayFrames
from .guard import error_responses

#: Refusals of a request that needs the token.
AUTH = (401, 403, 413, 422)
#: Refusals of a motion or recording request (token, lease, console state, simulation thread).
MOTION = (401, 403, 409, 413, 422, 428, 503)
MOTION_ERRORS = error_responses(*MOTION)


# Both are async so that they resolve on the event loop: a sync dependency waits for a worker
# thread, and the emergency stop (and its WebSocket) must not queue behind requests holding them.
async def get_service(conn: HTTPConnection) -> ConsoleService:
    """The console service the app was built for (HTTP requests and WebSockets alike)."""
    return conn.app.state.service


async def get_frames(conn: HTTPConnection) -> DisplayFrames:
    """The app's display-frame encoder (one JPEG per frame and view, whoever watches)."""
    return conn.app.state.frames


ServiceDep = Annotated[ConsoleService, Depends(get_service)]
FramesDep = Annotated[DisplayFrames, Depends(get_frames)]


def bearer(authorization: Optional[str]) -> Optional[str]:
    """The token of an ``Authorization`` header (``Bearer <token>``, or the bare value)."""
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    return value.strip() if scheme.lower() == "bearer" and value.strip() else authorization.strip()


def require_token(service: ServiceDep, authorization: Optional[str] = Header(None)) -> None:
    """Refuse (401 / 403) a request without the console token."""
    service.check_token(bearer(authorization))


def require_lease(service: ServiceDep, authorization: Optional[str] = Header(None),
                  x_lease: Optional[str] = Header(None)) -> Iterator[Lease]:
    """Token and control lease (renewed; counted as in flight while the request runs)."""
    lease = service.authorize(bearer(authorization), x_lease)
    with service.leases.serving(lease):  # a client blocked on us is not silent
        yield lease


TokenDep = Annotated[None, Depends(require_token)]
LeaseDep = Annotated[Lease, Depends(require_lease)]


def checked(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)``, a ``ValueError`` becoming a 422 with its message."""
    try:
        return fn(*args, **kwargs)
    except ValueError as e:  # a library ValueError is the caller's bad value
        raise InvalidRequest(str(e)) from None
