"""Every refusal of the REST API in one shape, and the handlers that give it.

A refused request (any 4xx, and a 503 when the simulation thread does not answer) answers
:class:`ErrorBody`: ``detail``, one line saying what was wrong and what is allowed, and for a
request that failed validation ``errors``, one entry per wrong field. The OpenAPI document
declares this body for every status an operation can answer (:func:`error_responses`);
FastAPI's own validation body (a *list* in ``detail``) is never sent, so it is not declared
either (:func:`server.api.openapi.one_error_shape`).

Refusals come from four places, each mapped here: the console's services
(:class:`~server.errors.ConsoleError`, with its status), request validation (422), the
framework itself (a body that cannot be read, an unknown path, a method the path does not
serve) and the body-size limit (:mod:`server.api.guard`, which writes the same shape).
"""
from __future__ import annotations

import math
import re
from typing import Any, Iterable, Optional, Union

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from ..errors import ConsoleError
from .guard import finite_safe


class FieldError(BaseModel):
    """One field of a request that failed validation."""

    type: str = Field(..., description="pydantic's error type, e.g. 'missing', 'literal_error'")
    loc: list[Union[str, int]] = Field(..., description="where: 'body' / 'query' / 'path', then the field")
    msg: str = Field(..., description="what is wrong with it")
    input: Any = Field(None, description="the value given (non-finite numbers as their name)")


class ErrorBody(BaseModel):
    """Every refusal of the API."""

    detail: str = Field(..., description="what was wrong and what is allowed")
    errors: Optional[list[FieldError]] = Field(None, description="a request that failed validation: each "
                                                                 "wrong field")


#: What each documented status means (OpenAPI ``responses``).
STATUS_TEXT = {
    400: "the body could not be read (not UTF-8 JSON), or the command could not be carried out",
    401: "no console token given", 403: "wrong console token",
    404: "no such scan / trial / path, or no run folder where the request names one",
    409: "the console's state refuses it (e-stop latched, wrong mode, busy, another client has control, "
         "its own model cannot run the policy)",
    413: "request body too large", 422: "a value is wrong; `detail` names the field and what is allowed",
    428: "the control lease is needed (`X-Lease` from POST /api/control/acquire)",
    503: "the simulation thread did not answer",
}

#: What FastAPI says when a body cannot be read as JSON text (bytes that are not UTF-8).
UNREADABLE_BODY = ("the body could not be read: send a JSON object (UTF-8 text) with "
                   "Content-Type: application/json")


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for the given statuses, each with :class:`ErrorBody`."""
    return {c: {"model": ErrorBody, "description": STATUS_TEXT[c]} for c in sorted(set(codes))}


def validation_detail(errors: Iterable[dict[str, Any]]) -> tuple[str, list[dict[str, Any]]]:
    """``(detail, errors)`` of a request validation failure: one ``field: message`` per
    error, non-finite numbers named; ``errors`` safe to serialise."""
    parts, safe = [], []
    for e in errors:
        loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body")
        msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
        inp = e.get("input")
        if isinstance(inp, float) and not math.isfinite(inp):
            msg = f"must be a finite number, got {inp} (NaN and Infinity are not allowed)"
        if e.get("type") == "json_invalid":
            # (pydantic's loc here is the character offset, and its message "JSON decode error")
            err = (e.get("ctx") or {}).get("error", "")
            parts.append(f"the body is not valid JSON (at character {loc or '?'}{': ' + str(err) if err else ''}); "
                         "send a JSON object with Content-Type: application/json")
        elif e.get("type") == "model_attributes_type" or (e.get("type") == "dict_type" and not loc):
            parts.append("the body must be a JSON object with Content-Type: application/json")
        else:
            parts.append(f"{loc}: {msg}" if loc else msg)
        safe.append(finite_safe({k: v for k, v in e.items() if k in ("type", "loc", "msg", "input")}))
    return "; ".join(parts) or "invalid request", safe


#: The methods a 405's ``Allow`` header may name.
HTTP_METHODS = ("DELETE", "GET", "HEAD", "OPTIONS", "PATCH", "POST", "PUT")


def _template_regex(template: str) -> re.Pattern[str]:
    """``/api/scans/{scan_id}`` as a regular expression of the paths it names."""
    return re.compile("^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template)) + "$")


def allowed_methods(app: FastAPI, scope: dict[str, Any]) -> list[str]:
    """The methods of the resource at this request's path, as the OpenAPI document lists them.

    The framework's own ``Allow`` names only the first route it found (a path's GET and PUT are
    two routes). The document's path is the resource: a literal one (``/api/scans/abort``)
    before a template that also matches it (``/api/scans/{scan_id}``, whose GET would answer
    "no scan 'abort'"). A path the document does not list (the operator page) gets the methods
    the app's routes would take there."""
    path = scope["path"]
    paths = app.openapi().get("paths", {})
    ops = paths.get(path)
    if ops is None:
        matching = [o for t, o in paths.items() if "{" in t and _template_regex(t).match(path)]
        ops = {m: None for o in matching for m in o} if matching else None
    if ops is not None:
        return sorted(m.upper() for m in ops)
    allowed = []
    for method in HTTP_METHODS:
        probe = {"type": "http", "path": path, "root_path": scope.get("root_path", ""), "method": method}
        if any(route.matches(probe)[0] is Match.FULL for route in app.router.routes):
            allowed.append(method)
    return allowed


async def console_error(_req: Request, exc: ConsoleError) -> JSONResponse:
    """A :class:`~server.errors.ConsoleError` as its status and ``{"detail": message}``."""
    return JSONResponse(status_code=exc.status, content={"detail": exc.message})


async def invalid_request(_req: Request, exc: RequestValidationError) -> JSONResponse:
    """A validation failure as a 422 naming each field, safe to serialise (NaN included)."""
    detail, errs = validation_detail(exc.errors())
    return JSONResponse(status_code=422, content={"detail": detail, "errors": errs})


async def framework_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    """A refusal by FastAPI or Starlette themselves, in the API's shape and words."""
    headers = dict(exc.headers or {})
    detail = str(exc.detail)
    if exc.status_code == 405:
        allow = allowed_methods(request.app, request.scope)
        headers["Allow"] = ", ".join(allow)
        detail = f"{request.method} is not allowed on {request.url.path}; allowed: {', '.join(allow)}"
    elif exc.status_code == 404 and detail == "Not Found":
        detail = f"no such path {request.url.path} (the API's paths are listed at /docs)"
    elif exc.status_code == 400 and detail == "There was an error parsing the body":
        detail = UNREADABLE_BODY
    return JSONResponse(status_code=exc.status_code, content={"detail": detail}, headers=headers or None)


def install_error_handlers(app: FastAPI) -> None:
    """Give every refusal :class:`ErrorBody` (see the module docstring)."""
    app.exception_handler(ConsoleError)(console_error)
    app.exception_handler(RequestValidationError)(invalid_request)
    app.exception_handler(StarletteHTTPException)(framework_error)
