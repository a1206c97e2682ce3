"""The REST API (``/api/...``), its WebSocket state stream and the operator page.

Read-only endpoints need nothing. Motion and recording endpoints need the console token
(``Authorization: Bearer <token>``) and the control lease (``X-Lease: <lease id>`` from
``POST /api/control/acquire``). The emergency stop needs neither, and nothing in its request
can refuse it. Every refusal has one body, a ``detail`` message (and ``errors`` per field when
validation failed), and every status an operation answers is in the OpenAPI document
(:mod:`server.api.refusals`, :mod:`server.api.openapi`); request bodies are size-limited and
validated before anything reaches the robot (see :mod:`server.api.guard`).

:func:`server.api.app.create_app` assembles the app from one router per OpenAPI tag
(:mod:`server.api.routers`); the handlers share their dependencies through
:mod:`server.api.deps`, the request bodies are in :mod:`server.api.models`.
"""
