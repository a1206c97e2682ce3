"""Emergency stop: during an autonomous scan it stops all motion within one control period,
latches, refuses motion until a deliberate reset, and keeps the recording in progress."""
from __future__ import annotations

import time

import numpy as np
import pytest
from console_helpers import Api, fresh_state, live_console, wait_until


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with live_console(tmp_path_factory.mktemp("estop")) as srv:
        a = Api(srv, "estop-test")
        a.acquire()
        yield a
        a.close()


def _pose(s):
    return np.array(s["robot"]["commanded"])


def test_estop_during_autonomous_scan_stops_motion_and_latches(api):
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    scan = api.ok(api.post("/api/scans", {"policy": "rule-based", "subject": "standard", "start": "good"}))
    # Let the scan run a few decisions so that a motion is in progress when we stop.
    def moving_now():
        s = api.state()
        return (s.get("scan") or {}).get("decisions", 0) >= 3 and s["action"]["current"]
    wait_until(moving_now, 30, what="scan decisions")
    moving = fresh_state(api)
    assert moving["episode"]["state"] == "running"
    ticks_before = moving["tick"]

    ack = api.ok(api.post("/api/estop", {"source": "pytest"}, auth=False))  # no token needed
    assert ack["latched"] and not ack["already_latched"]
    # The hold came before any control tick that fell due after the request.
    assert ack["late_ticks"] <= 1
    assert ack["ticks_after_request"] >= 0

    held = fresh_state(api)
    assert held["estop"]["latched"] is True
    assert held["action"]["current"] is None and held["action"]["queued"] is None
    assert held["scan"]["state"] == "aborted"
    assert held["scan"]["result"]["failure"] == "emergency stop"
    assert held["scan"]["result"]["final_ica"] is False
    assert held["robot"]["stiffness_scale"] < 1.0
    steps = held["episode"]["steps"]
    cmd = _pose(held)
    time.sleep(0.6)  # the simulation keeps running (holding) ...
    later = fresh_state(api)
    assert later["tick"] > ticks_before + 500
    np.testing.assert_allclose(_pose(later), cmd, atol=1e-9)  # ... but the commanded pose is frozen
    assert later["episode"]["steps"] == steps  # and no decision executed
    # The probe itself settles where it was (reduced stiffness, pressing offset released).
    assert np.linalg.norm(np.array(later["robot"]["pose"][:3]) - cmd[:3]) < 0.005
    assert api.ok(api.get(f"/api/scans/{scan['scan_id']}"))["state"] == "aborted"


def test_motion_refused_until_reset(api):
    assert api.state()["estop"]["latched"]
    before = _pose(fresh_state(api))
    for method, path, body in [("put", "/api/mode", {"mode": "teleop"}),
                               ("post", "/api/scans", {"policy": "rule-based", "subject": "standard"}),
                               ("post", "/api/episode/reset", {"subject": "standard"}),
                               ("post", "/api/recordings/start", {"subject": "standard", "operator": "x"})]:
        r = getattr(api, method)(path, body)  # the mode does not change either
        assert r.status_code == 409, (path, r.text)
        assert "emergency stop" in r.json()["detail"]
    r = api.post("/api/teleop/action", {"action": "forward"})
    assert r.status_code == 409 and "emergency stop" in r.json()["detail"]
    np.testing.assert_allclose(_pose(fresh_state(api)), before, atol=1e-9)
    # A second stop is harmless and says it was latched already.
    assert api.ok(api.post("/api/estop", {}, auth=False))["already_latched"] is True
    # Reset is deliberate: token and confirm=true.
    assert api.post("/api/estop/reset", {"confirm": True}, auth=False).status_code == 401
    assert api.post("/api/estop/reset", {"confirm": False}).status_code == 422
    api.ok(api.post("/api/estop/reset", {"confirm": True}))
    s = fresh_state(api)
    assert s["estop"]["latched"] is False
    api.ok(api.put("/api/mode", {"mode": "teleop"}))  # allowed again once reset
    # The aborted episode stays over: moving needs a new episode.
    assert api.post("/api/teleop/action", {"action": "forward"}).status_code == 409
    api.ok(api.post("/api/episode/reset", {"subject": "standard", "start": "here"}))
    api.ok(api.post("/api/teleop/action", {"action": "forward", "wait": True}))
    assert fresh_state(api)["episode"]["steps"] == 1


def test_estop_keeps_recording_and_saves_it_as_failure(api):
    from ultrahit.data import DatasetReader
    api.ok(api.put("/api/mode", {"mode": "teleop"}))
    api.ok(api.post("/api/recordings/start", {"subject": "standard", "operator": "Dr Stop", "notes": "estop"}))
    for a in ("forward", "forward"):
        api.ok(api.post("/api/teleop/action", {"action": a, "wait": True}))
    api.ok(api.post("/api/teleop/action", {"action": "forward"}))
    api.ok(api.post("/api/estop", {"source": "pytest"}, auth=False))
    rec = wait_until(lambda: api.state()["recording"].get("interrupted") and api.state()["recording"], 5,
                     what="recording flagged")
    assert rec["active"] and rec["frames"] == 3 and "emergency stop" in rec["interrupted"]
    saved = api.ok(api.post("/api/recordings/save", {}))  # saving is allowed while latched
    assert saved["success"] is False
    ds = DatasetReader(api.srv.config.dataset_root)
    ep = ds.episodes[-1]
    assert ep["success"] is False and ep["length"] == 3 and "interrupted: emergency stop" in ep["notes"]
    api.ok(api.post("/api/estop/reset", {"confirm": True}))
