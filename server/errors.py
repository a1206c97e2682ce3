"""Errors the console's services raise; the API maps each to its HTTP status.

Services (simulation loop, recorder, trials) never know about HTTP; they raise these, and both
the REST API and the viser console show ``message`` to the person who asked.
"""
from __future__ import annotations


class ConsoleError(Exception):
    """A refused request: ``status`` is the HTTP status the API answers with."""

    status = 400

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


class InvalidRequest(ConsoleError):
    """A value is wrong (unknown subject, action, policy, number out of range)."""

    status = 422


class NotFound(ConsoleError):
    status = 404


class Conflict(ConsoleError):
    """The request is well-formed but the console's state refuses it (e-stop latched, wrong
    mode, a decision still executing, nothing being recorded)."""

    status = 409


class Unauthorized(ConsoleError):
    """No token was given."""

    status = 401


class Forbidden(ConsoleError):
    """A wrong token was given."""

    status = 403


class LeaseRequired(ConsoleError):
    """Motion needs the control lease (``X-Lease`` header) and none was given."""

    status = 428


class Unavailable(ConsoleError):
    """The simulation thread did not answer in time (or has stopped)."""

    status = 503
