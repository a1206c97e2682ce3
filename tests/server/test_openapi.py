"""The OpenAPI document is the REST API's contract: what clients and fuzzers are built from.

``tests/assets/openapi.json`` is that contract: the app must serve exactly this document, key
for key. (It was first written from the app as it stood before the API was split into routers,
which kept it identical; it was regenerated on purpose when the document was made to declare
every status the API answers, with the one error body, the security schemes and the rules
between fields.) A change that alters the document on purpose (a new endpoint, a new field)
regenerates the file deliberately, in the same commit, so that the diff shows what clients
will see change:

    PYTHONPATH=tests .venv/bin/python tests/server/test_openapi.py

(it writes the app's current document over the file; read ``git diff tests/assets`` before
committing it).
"""
from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import pytest
from console_helpers import make_config

from server.api.app import create_app
from server.console import ConsoleService

CONTRACT = Path(__file__).resolve().parents[1] / "assets" / "openapi.json"


def current_document(tmp: Path) -> dict[str, Any]:
    """The app's OpenAPI document, as JSON would carry it (built without starting the console:
    the document depends on the routes, not on the simulation)."""
    service = ConsoleService(make_config(tmp))
    try:
        return json.loads(json.dumps(create_app(service).openapi()))
    finally:
        # Never started, so ConsoleService.stop() does not apply: stop what the constructor started.
        service.trials.shutdown()
        service.recorder.close()


def differences(want: Any, got: Any, where: str = "") -> list[str]:
    """Every place where ``got`` differs from ``want``, as ``path: what``."""
    here = where or "<document>"
    if isinstance(want, dict) and isinstance(got, dict):
        out = [f"{where}.{k}: missing from the app's document" for k in sorted(set(want) - set(got))]
        out += [f"{where}.{k}: not in the contract file" for k in sorted(set(got) - set(want))]
        for k in sorted(set(want) & set(got)):
            out += differences(want[k], got[k], f"{where}.{k}" if where else k)
        return out
    if isinstance(want, list) and isinstance(got, list) and len(want) == len(got):
        return [d for i, (a, b) in enumerate(zip(want, got)) for d in differences(a, b, f"{where}[{i}]")]
    return [] if want == got else [f"{here}: contract {json.dumps(want)[:200]} != app {json.dumps(got)[:200]}"]


def write_contract(doc: dict[str, Any]) -> None:
    CONTRACT.write_text(json.dumps(doc, sort_keys=True, indent=1) + "\n")


@pytest.fixture(scope="module")
def document(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return current_document(tmp_path_factory.mktemp("openapi"))


def test_the_app_serves_the_contract_document(document: dict[str, Any]) -> None:
    want = json.loads(CONTRACT.read_text())
    diff = differences(want, document)
    assert not diff, (f"the OpenAPI document differs from {CONTRACT.name} in {len(diff)} places:\n  "
                      + "\n  ".join(diff[:30])
                      + "\nIf the change is deliberate, regenerate it: "
                        "PYTHONPATH=tests .venv/bin/python tests/server/test_openapi.py")


def test_every_refusal_declares_the_one_error_body(document: dict[str, Any]) -> None:
    """One error shape: every 4xx / 5xx an operation declares is ErrorBody (``detail`` a string),
    and FastAPI's own validation body (``detail`` a list), which the API never sends, is gone."""
    for path, ops in document["paths"].items():
        for method, op in ops.items():
            for code, resp in op["responses"].items():
                if code[0] in "45":
                    schema = resp["content"]["application/json"]["schema"]
                    assert schema == {"$ref": "#/components/schemas/ErrorBody"}, (method, path, code, schema)
            if method in ("post", "put") and path != "/api/estop":
                assert {"400", "413", "422"} <= set(op["responses"]), (method, path, sorted(op["responses"]))
    comps = document["components"]["schemas"]
    assert "HTTPValidationError" not in comps and "ValidationError" not in comps
    assert comps["ErrorBody"]["properties"]["detail"]["type"] == "string"


def test_the_estop_body_is_optional_and_free_form(document: dict[str, Any]) -> None:
    """Whatever the body, the stop latches: the document declares no schema it could violate."""
    body = document["paths"]["/api/estop"]["post"]["requestBody"]
    assert body["required"] is False
    assert set(body["content"]["application/json"]["schema"]) <= {"description"}


def test_the_subject_pattern_names_this_populations_ids(document: dict[str, Any]) -> None:
    import re
    pattern = re.compile(document["components"]["schemas"]["EpisodeBody"]["properties"]["subject"]["pattern"])
    size = 200  # the test console's population (ConsoleConfig's default)
    for sid in ("standard", "standard-F", "standard-X", "S0000", f"S{size - 1:04d}", "seed:7", "seed-123"):
        assert pattern.match(sid), sid
    for sid in (f"S{size:04d}", "S9999", "S01", "seed:", "Standard", "../x", "S\u0661\u0662\u0663\u0664"):
        assert not pattern.match(sid), sid
    param = next(p for p in document["paths"]["/api/subjects/{subject_id}"]["get"]["parameters"]
                 if p["name"] == "subject_id")
    assert param["schema"]["pattern"] == pattern.pattern


def test_the_id_range_pattern_matches_exactly_the_population() -> None:
    import re

    from server.subjects import id_range_pattern
    for size in (3, 9, 10, 11, 99, 100, 101, 199, 200, 1000, 4321, 10_000):
        pattern = re.compile(f"^(?:{id_range_pattern(size)})$")
        assert [i for i in range(10_000) if pattern.match(f"{i:04d}")] == list(range(size)), size


def test_token_and_lease_are_security_schemes_needed_together(document: dict[str, Any]) -> None:
    """The token is HTTP bearer auth and the lease an API key header (a generated client takes
    them once); a motion needs both in one requirement, taking control the token alone."""
    schemes = document["components"]["securitySchemes"]
    assert schemes["token"] == {"type": "http", "scheme": "bearer", "description": schemes["token"]["description"]}
    lease = schemes["lease"]
    assert (lease["type"], lease["in"], lease["name"]) == ("apiKey", "header", "X-Lease")
    paths = document["paths"]
    assert paths["/api/teleop/action"]["post"]["security"] == [{"token": [], "lease": []}]
    assert paths["/api/control/acquire"]["post"]["security"] == [{"token": [], "lease": []}, {"token": []}]
    assert paths["/api/trials"]["post"]["security"] == [{"token": []}]
    assert "security" not in paths["/api/estop"]["post"] and "security" not in paths["/api/state"]["get"]
    for ops in paths.values():
        for op in ops.values():
            assert not any(p["in"] == "header" for p in op.get("parameters", [])), op["operationId"]
            assert not any(k.startswith("x-") for k in op), op["operationId"]


def test_the_diff_names_the_place() -> None:
    """The comparison itself: a changed, a missing and an added key are each reported by path."""
    want = {"paths": {"/a": {"get": {"summary": "A", "tags": ["x"]}}, "/b": {}}}
    got = {"paths": {"/a": {"get": {"summary": "B", "tags": ["x"]}}, "/c": {}}}
    assert differences(want, got) == ["paths./b: missing from the app's document",
                                      "paths./c: not in the contract file",
                                      'paths./a.get.summary: contract "A" != app "B"']
    assert differences(want, want) == []


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as d:
        write_contract(current_document(Path(d)))
    print(f"wrote {CONTRACT}", file=sys.stderr)
