"""Schemathesis hooks for fuzzing the console (``SCHEMATHESIS_HOOKS=<this file>``).

- Every test case carries the console token and a held control lease. The fuzzer calls
  ``POST /api/control/release`` and ``acquire`` like any other operation, so a lease fixed at
  the start would be gone after the first release and every motion operation after it would
  only ever see "your lease has lapsed" (409). Instead each case renews the lease (or takes a
  new one) just before it is sent.
- One refusal of a schema-valid request is accepted: a trial batch of more scans in all than
  the console allows (``max_trial_scans``). The total is subjects x starts x motions x repeats,
  a product JSON Schema cannot state; the console answers it with a 422 that says so, which
  the other checks (status declared, body schema) still see. Any other refusal of a
  schema-valid batch fails the run.

Environment: ``ULTRAHIT_FUZZ_URL`` (the console's API URL) and ``ULTRAHIT_TOKEN``.
"""
from __future__ import annotations

import os
from typing import Any

import httpx
import schemathesis

CLIENT = "schemathesis"


@schemathesis.auth(refresh_interval=None)  # asked for every case: the fuzzer may have released it
class HeldLease:
    """The token and a live lease (renewed when it is still ours, taken over when it is not)."""

    def __init__(self) -> None:
        self.lease = ""
        self.http = httpx.Client(base_url=os.environ["ULTRAHIT_FUZZ_URL"], timeout=30.0)
        self.token = os.environ["ULTRAHIT_TOKEN"]

    def get(self, case: Any, ctx: Any) -> str:
        r = self.http.post("/api/control/acquire", json={"client": CLIENT, "force": True},
                           headers={"Authorization": f"Bearer {self.token}", "X-Lease": self.lease})
        r.raise_for_status()
        self.lease = r.json()["lease_id"]
        return self.lease

    def set(self, case: Any, lease: str, ctx: Any) -> None:
        case.headers = {**(case.headers or {}), "Authorization": f"Bearer {self.token}", "X-Lease": lease}


def _batch_too_large(case: Any, response: Any) -> bool:
    if case.operation.label != "POST /api/trials" or response.status_code != 422:
        return False
    try:
        detail = response.json().get("detail", "")
    except ValueError:
        return False
    return isinstance(detail, str) and detail.startswith("a batch of ") and " scans is more than the " in detail


@schemathesis.hook
def filter_failure(ctx: Any, failure: Any, case: Any, response: Any) -> bool:
    """Keep every failure but "schema-valid request rejected" for a batch over the scan limit."""
    return not (type(failure).__name__ == "RejectedPositiveData" and _batch_too_large(case, response))
