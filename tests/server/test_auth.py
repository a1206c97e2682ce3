"""Token and control lease: who may move the robot, and the teleop watchdog."""
from __future__ import annotations

import time

import pytest
from console_helpers import Api, fresh_state, live_console, wait_until

from server.control import ControlLeases
from server.errors import Conflict, LeaseRequired


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with live_console(tmp_path_factory.mktemp("auth"), lease_timeout_s=1.5) as s:
        yield s


def test_read_only_needs_nothing(srv):
    a = Api(srv)
    a.token = None
    for path in ("/api/health", "/api/state", "/api/subjects", "/api/policies", "/api/actions", "/api/mode",
                 "/api/control", "/api/recordings", "/api/trials", "/api/config", "/openapi.json", "/docs", "/"):
        assert a.get(path).status_code == 200, path


def test_token_required_and_checked(srv):
    a = Api(srv)
    r = a.http.post("/api/control/acquire", json={"client": "nobody"})
    assert r.status_code == 401 and "token" in r.json()["detail"]
    r = a.http.post("/api/control/acquire", json={"client": "nobody"}, headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 403
    for path, body in [("/api/teleop/action", {"action": "forward"}), ("/api/recordings/start",
                       {"subject": "standard", "operator": "x"}), ("/api/recordings/save", {}),
                       ("/api/scans", {"policy": "rule-based"}), ("/api/trials", {"policy": "rule-based",
                                                                                  "split": "test"})]:
        assert a.http.post(path, json=body).status_code == 401, path


def test_lease_single_holder_takeover_and_release(srv):
    alice, bob = Api(srv, "alice"), Api(srv, "bob")
    alice.acquire()
    r = bob.http.post("/api/control/acquire", json={"client": "bob"}, headers=bob.headers(lease=False))
    assert r.status_code == 409 and "alice" in r.json()["detail"]
    assert fresh_state(alice)["control"]["holder"] == "alice"
    # A valid token without the lease may not move the robot.
    r = bob.post("/api/teleop/action", {"action": "forward"})
    assert r.status_code == 428
    alice.ok(alice.post("/api/teleop/action", {"action": "forward", "wait": True}))
    # Deliberate takeover: alice's lease stops working at once.
    bob.acquire(force=True)
    r = alice.post("/api/teleop/action", {"action": "forward"})
    assert r.status_code == 409 and "bob" in r.json()["detail"]
    bob.ok(bob.post("/api/teleop/action", {"action": "back", "wait": True}))
    bob.ok(bob.post("/api/control/release"))
    assert bob.get("/api/control").json()["lease"] is None


def test_lease_lapses_without_heartbeat(srv):
    a = Api(srv, "sleepy")
    a.acquire()
    time.sleep(0.5)
    a.ok(a.post("/api/control/heartbeat"))
    time.sleep(srv.config.lease_timeout_s + 0.3)
    r = a.post("/api/teleop/action", {"action": "forward"})
    assert r.status_code == 409 and "lapsed" in r.json()["detail"]


def test_teleop_watchdog_holds_when_controller_goes_silent(srv):
    a = Api(srv, "silent")
    a.acquire()
    a.ok(a.post("/api/teleop/action", {"action": "up"}))  # no wait: we go silent now
    a.ok(a.post("/api/teleop/action", {"action": "up"}))  # queued behind it
    s = wait_until(lambda: api_state(a).get("watchdog"), 3, what="watchdog hold")
    assert "silent" in s
    st = fresh_state(a)
    assert st["action"]["queued"] is None  # the queued motion was dropped
    # A new command from the controller clears the hold.
    a.ok(a.post("/api/teleop/action", {"action": "down", "wait": True}))
    assert fresh_state(a)["watchdog"] is None


def api_state(a: Api) -> dict:
    return a.state()


def test_lease_unit_behaviour():
    t = [0.0]
    leases = ControlLeases(timeout_s=2.0, clock=lambda: t[0])
    lease = leases.acquire("one")
    assert leases.acquire("one", lease_id=lease.lease_id).lease_id == lease.lease_id  # re-acquire renews
    with pytest.raises(Conflict):
        leases.acquire("two")
    with pytest.raises(Conflict):  # the same name without the lease id is another client
        leases.acquire("one")
    with pytest.raises(LeaseRequired):
        leases.check(None)
    t[0] = 1.0
    with leases.serving(leases.check(lease.lease_id)):
        t[0] = 10.0  # a request in flight keeps the holder alive
        assert leases.silent_for() == 0.0
    t[0] = 11.0
    assert leases.silent_for() == pytest.approx(1.0)
    t[0] = 20.0
    assert leases.current() is None  # lapsed
    assert leases.acquire("two").holder == "two"
