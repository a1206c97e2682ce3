"""The OpenAPI document as a client or fuzzer needs it: what is accepted, and what is answered.

FastAPI documents ``action`` and ``policy`` as free strings (their values are checked at run
time, and the policy registry can grow), a subject id as any string, and every validation
failure as its own ``HTTPValidationError`` (a *list* in ``detail``), which this API never sends.
The patch, applied when the document is first built:

- names the valid values: the actions (names, keys, ``stop`` / ``x``), the registered
  policies, the modes, and the subject ids of this console's population (a pattern, in
  request bodies and in the ``/api/subjects/{subject_id}`` path);
- states the rules between fields that the handlers enforce: a run folder only for a learned
  policy; a trial batch names its subjects *or* a split (with an optional count);
- declares the one error body (:class:`~server.api.refusals.ErrorBody`) for every 422;
- states that the token and the lease are needed *together* (:func:`and_security`).
"""
from __future__ import annotations

from typing import Any

from fastapi import FastAPI

from ultrahit.core.actions import ACTIONS
from ultrahit.policies import available_policies
from ultrahit.policies.registry import takes_run_folder

from ..console import MODES
from .deps import LEASE_OPTIONAL, LEASE_SCHEME
from .refusals import STATUS_TEXT

REF = "#/components/schemas/"
#: FastAPI's validation-error components, replaced by ErrorBody.
FASTAPI_VALIDATION = ("HTTPValidationError", "ValidationError")

#: A trial batch's cohort: listed subjects (and no split or count), or a split (and an
#: optional count); what ``TrialBody`` and ``ConsoleService.submit_trials`` accept.
TRIAL_COHORT = [
    {"title": "listed subjects", "required": ["subjects"],
     "properties": {"subjects": {"type": "array"}, "split": {"type": "null"}, "count": {"type": "null"}}},
    {"title": "a split", "required": ["split"],
     "properties": {"split": {"type": "string"}, "subjects": {"type": "null"}}},
]


def _string_branch(prop: dict[str, Any]) -> dict[str, Any]:
    """Where an enum or pattern goes: an optional field is anyOf [string, null]."""
    return next((b for b in prop.get("anyOf", []) if b.get("type") == "string"), prop)


def add_value_enums(schema: dict[str, Any], subject_pattern: str) -> dict[str, Any]:
    """``schema`` (an OpenAPI document, changed in place and returned) with the valid values as
    enums (actions, policies; modes are Literals), the accepted subject ids as a pattern and
    the rules between fields (see the module docstring)."""
    comps = schema.get("components", {}).get("schemas", {})
    actions = [a.name for a in ACTIONS] + [a.key for a in ACTIONS] + ["stop", "x"]
    policies = sorted(available_policies())
    fixed = [p for p in policies if not takes_run_folder(p)]
    for name, model in comps.items():
        props = model.get("properties", {})
        if name in ("ScanBody", "TrialBody") and "policy" in props:
            _string_branch(props["policy"])["enum"] = policies
            if "run" in props and fixed:  # only a learned policy takes a run folder
                model["if"] = {"required": ["policy"], "properties": {"policy": {"enum": fixed}}}
                model["then"] = {"properties": {"run": {"type": "null"}}}
        if name == "TrialBody":
            model["anyOf"] = TRIAL_COHORT
            for branch in props.get("subjects", {}).get("anyOf", []):
                if branch.get("type") == "array":
                    branch.setdefault("items", {})["pattern"] = subject_pattern
        if name == "ActionBody" and "action" in props:
            props["action"]["enum"] = actions
        if "subject" in props:
            props["subject"]["pattern"] = subject_pattern
        if name == "ModeBody" and "mode" in props:
            props["mode"].setdefault("enum", list(MODES))
    for ops in schema.get("paths", {}).values():
        for op in ops.values():
            for param in op.get("parameters", []):
                if param.get("in") == "path" and param.get("name") == "subject_id":
                    param.setdefault("schema", {})["pattern"] = subject_pattern
    return schema


def one_error_shape(schema: dict[str, Any]) -> dict[str, Any]:
    """``schema`` with every 422 answering ErrorBody (FastAPI adds its own validation body to
    each operation with parameters), and FastAPI's validation components gone."""
    for ops in schema.get("paths", {}).values():
        for op in ops.values():
            resp = op.get("responses", {}).get("422")
            if resp is None:
                continue
            media = resp.get("content", {}).get("application/json", {})
            if media.get("schema", {}).get("$ref", "").removeprefix(REF) in FASTAPI_VALIDATION:
                op["responses"]["422"] = {"description": STATUS_TEXT[422], "content": {
                    "application/json": {"schema": {"$ref": REF + "ErrorBody"}}}}
    comps = schema.get("components", {}).get("schemas", {})
    for name in FASTAPI_VALIDATION:
        comps.pop(name, None)
    return schema


def and_security(schema: dict[str, Any]) -> dict[str, Any]:
    """``schema`` with each operation's security schemes required together.

    FastAPI lists every scheme an operation's dependencies declare as an alternative (OpenAPI:
    any one of them suffices), but a motion needs the token *and* the lease. An operation marked
    :data:`~server.api.deps.LEASE_OPTIONAL` also takes the token alone."""
    lease = LEASE_SCHEME.scheme_name
    for ops in schema.get("paths", {}).values():
        for op in ops.values():
            optional = any(op.pop(k, False) for k in LEASE_OPTIONAL)
            if not op.get("security"):
                continue
            together: dict[str, list[str]] = {}
            for requirement in op["security"]:
                together.update(requirement)
            op["security"] = [together]
            if optional and lease in together:
                op["security"].append({k: v for k, v in together.items() if k != lease})
    return schema


def install_document(app: FastAPI, subject_pattern: str) -> None:
    """Make ``app.openapi()`` (and ``/openapi.json``, ``/docs``) serve the document with
    :func:`add_value_enums`, :func:`one_error_shape` and :func:`and_security` applied, built once.
    ``subject_pattern``: the subject ids the console accepts
    (:meth:`server.subjects.SubjectCatalog.pattern`)."""
    base_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        app.openapi_schema = and_security(one_error_shape(add_value_enums(base_openapi(), subject_pattern)))
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
