"""Shared helpers of the console tests: a live console on 127.0.0.1 and an HTTP client.

Imported by tests/server/ (pyproject's pytest `pythonpath` puts tests/ on sys.path).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Iterator

import httpx

from server.app import ConsoleServer, free_port
from server.config import ConsoleConfig

TOKEN = "test-token-0123456789"


def make_config(tmp: Path, **overrides: Any) -> ConsoleConfig:
    cfg = ConsoleConfig(api_port=free_port(), viser_port=free_port(), viser=False, token=TOKEN,
                        dataset_root=tmp / "dataset", log_level="warning")
    return replace(cfg, **overrides)


@contextmanager
def live_console(tmp: Path, **overrides: Any) -> Iterator[ConsoleServer]:
    """A started console (uvicorn on a free loopback port), stopped afterwards."""
    srv = ConsoleServer(make_config(tmp, **overrides)).start()
    try:
        yield srv
    finally:
        srv.stop()


class Api:
    """httpx client with the console's auth headers."""

    def __init__(self, srv: ConsoleServer, client_name: str = "pytest"):
        self.srv = srv
        self.http = httpx.Client(base_url=srv.api_url, timeout=30.0)
        self.token = TOKEN
        self.lease: str | None = None
        self.name = client_name

    def headers(self, token: bool = True, lease: bool = True) -> dict[str, str]:
        h = {}
        if token and self.token:
            h["Authorization"] = f"Bearer {self.token}"
        if lease and self.lease:
            h["X-Lease"] = self.lease
        return h

    def get(self, path: str, **kw: Any) -> httpx.Response:
        return self.http.get(path, **kw)

    def post(self, path: str, json: Any = None, auth: bool = True, **kw: Any) -> httpx.Response:
        return self.http.post(path, json=json, headers=self.headers() if auth else {}, **kw)

    def put(self, path: str, json: Any = None, auth: bool = True) -> httpx.Response:
        return self.http.put(path, json=json, headers=self.headers() if auth else {})

    def acquire(self, force: bool = False) -> str:
        """Take control (renewing this client's own lease if it has one)."""
        r = self.http.post("/api/control/acquire", json={"client": self.name, "force": force},
                           headers=self.headers())
        assert r.status_code == 200, r.text
        self.lease = r.json()["lease_id"]
        return self.lease

    def state(self) -> dict[str, Any]:
        r = self.http.get("/api/state")
        assert r.status_code == 200, r.text
        return r.json()

    def ok(self, r: httpx.Response) -> dict[str, Any]:
        assert r.status_code == 200, f"{r.status_code}: {r.text}"
        return r.json()

    def close(self) -> None:
        self.http.close()


def wait_until(pred: Callable[[], Any], timeout: float = 30.0, interval: float = 0.05, what: str = "condition") -> Any:
    """Poll ``pred`` until truthy (bounded); returns its value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def fresh_state(api: Api) -> dict[str, Any]:
    """A snapshot taken after this call (the loop publishes every 20 ms)."""
    t = time.time()
    return wait_until(lambda: (lambda s: s if s["wall_time"] > t else None)(api.state()), 5.0, 0.01, "a new snapshot")


@contextmanager
def polite_client(srv: ConsoleServer) -> Iterator[Api]:
    """A client of ``srv`` that hands control back on leaving, so the next test's client takes
    it without force."""
    a = Api(srv)
    try:
        yield a
    finally:
        if a.lease:
            a.post("/api/control/release")
        a.close()
