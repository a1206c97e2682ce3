"""What the API's handlers share: the console service, the token and control-lease checks, the
documented refusals, and the display-frame encoder.

Each dependency is declared once as an ``Annotated`` alias; a handler names the ones it needs
in its signature (``service: ServiceDep``, ``_lease: LeaseDep``). FastAPI resolves a
dependency once per request, so a check that also needs the service shares the handler's.
"""
from __future__ import annotations

from typing import Annotated, Any, Callable, Iterator, NamedTuple, Optional

from fastapi import Depends, Security
from fastapi.security import APIKeyHeader, HTTPBearer
from starlette.requests import HTTPConnection

from ..console import ConsoleService
from ..control import Lease
from ..errors import InvalidRequest
from .frames import DisplayFrames
from .refusals import error_responses

#: Refusals of any POST / PUT: a body that cannot be read (400; also a command that could not
#: be carried out), one too large (413, whether or not the operation reads a body), a wrong
#: value (422).
REQUEST = (400, 413, 422)
#: Refusals of a request that needs the token.
AUTH = (401, 403)
#: Refusals of a motion or recording request (the request, token, lease, console state, the
#: simulation thread).
MOTION = (*REQUEST, *AUTH, 409, 428, 503)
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


#: The console token and the control lease as the document declares them (security schemes,
#: so that a generated client and the /docs page take them once). The handlers read the headers
#: themselves: a bare token without "Bearer " is accepted too, and a missing one must be the
#: API's own 401 / 428 rather than the framework's.
TOKEN_SCHEME = HTTPBearer(scheme_name="token", auto_error=False,
                          description="the console token printed at start (or $ULTRAHIT_TOKEN)")
LEASE_SCHEME = APIKeyHeader(name="X-Lease", scheme_name="lease", auto_error=False,
                            description="the control lease id from POST /api/control/acquire")
#: ``openapi_extra`` of an operation that takes the lease when it is given but does not need it
#: (taking control, giving it back): :func:`server.api.openapi.and_security` reads it.
LEASE_OPTIONAL = {"x-lease-optional": True}


def bearer(authorization: Optional[str]) -> Optional[str]:
    """The token of an ``Authorization`` header (``Bearer <token>``, or the bare value)."""
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    return value.strip() if scheme.lower() == "bearer" and value.strip() else authorization.strip()


class Credentials(NamedTuple):
    """What a request carries: its token (``Authorization``) and lease id (``X-Lease``)."""

    token: Optional[str]
    lease_id: Optional[str]


def credentials(conn: HTTPConnection, _token: Annotated[Any, Security(TOKEN_SCHEME)],
                _lease: Annotated[Any, Security(LEASE_SCHEME)]) -> Credentials:
    """The request's token and lease id, unchecked (for the handlers that check them)."""
    return Credentials(bearer(conn.headers.get("authorization")), conn.headers.get("x-lease"))


def require_token(service: ServiceDep, conn: HTTPConnection,
                  _token: Annotated[Any, Security(TOKEN_SCHEME)]) -> None:
    """Refuse (401 / 403) a request without the console token."""
    service.check_token(bearer(conn.headers.get("authorization")))


def require_lease(service: ServiceDep, creds: Annotated[Credentials, Depends(credentials)]) -> Iterator[Lease]:
    """Token and control lease (renewed; counted as in flight while the request runs)."""
    lease = service.authorize(creds.token, creds.lease_id)
    with service.leases.serving(lease):  # a client blocked on us is not silent
        yield lease


TokenDep = Annotated[None, Depends(require_token)]
LeaseDep = Annotated[Lease, Depends(require_lease)]
CredentialsDep = Annotated[Credentials, Depends(credentials)]


def checked(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)``, a ``ValueError`` becoming a 422 with its message."""
    try:
        return fn(*args, **kwargs)
    except ValueError as e:  # a library ValueError is the caller's bad value
        raise InvalidRequest(str(e)) from None
