"""The OpenAPI document as a client or fuzzer needs it: the valid values as enums.

FastAPI documents ``action`` and ``policy`` as free strings (their values are checked at run
time, and the policy registry can grow), and a subject id as any string. The patch names what
is accepted at the moment the document is built: the actions (names, keys, ``stop`` / ``x``),
the registered policies, the modes and the subject-id pattern.
"""
from __future__ import annotations

from typing import Any

from fastapi import FastAPI

from ultrahit.core.actions import ACTIONS
from ultrahit.policies import available_policies

from ..console import MODES
from ..subjects import SUBJECT_PATTERN


def add_value_enums(schema: dict[str, Any]) -> dict[str, Any]:
    """``schema`` (an OpenAPI document, changed in place and returned) with the valid values as
    enums (actions, policies; modes are Literals) and the accepted subject forms as a pattern."""
    comps = schema.get("components", {}).get("schemas", {})
    actions = [a.name for a in ACTIONS] + [a.key for a in ACTIONS] + ["stop", "x"]
    policies = sorted(available_policies())
    for name, model in comps.items():
        props = model.get("properties", {})
        if name in ("ScanBody", "TrialBody") and "policy" in props:
            pol = props["policy"]
            # An optional field is anyOf [string, null]: the names go on the string branch.
            target = next((b for b in pol.get("anyOf", []) if b.get("type") == "string"), pol)
            target["enum"] = policies
        if name == "ActionBody" and "action" in props:
            props["action"]["enum"] = actions
        if "subject" in props:
            props["subject"]["pattern"] = SUBJECT_PATTERN
        if name == "ModeBody" and "mode" in props:
            props["mode"].setdefault("enum", list(MODES))
    return schema


def install_value_enums(app: FastAPI) -> None:
    """Make ``app.openapi()`` (and ``/openapi.json``, ``/docs``) serve the document with
    :func:`add_value_enums` applied, built once."""
    base_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        app.openapi_schema = add_value_enums(base_openapi())
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
