"""The OpenAPI document is the REST API's contract: what clients and fuzzers are built from.

``tests/assets/openapi_before_routers.json`` is that contract. It was written from the app as it
stood before the API was split into routers, and the app must still serve exactly this
document, key for key. A change that alters the document on purpose (a new endpoint, a new
field) regenerates the file deliberately, in the same commit, so that the diff shows what
clients will see change:

    .venv/bin/python tests/server/test_openapi.py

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

CONTRACT = Path(__file__).resolve().parents[1] / "assets" / "openapi_before_routers.json"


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
                      + "\nIf the change is deliberate, regenerate it: .venv/bin/python tests/server/test_openapi.py")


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
