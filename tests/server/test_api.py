"""REST API and WebSocket against a live console (uvicorn on 127.0.0.1)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from console_helpers import Api, fresh_state, live_console, wait_until


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with live_console(tmp_path_factory.mktemp("api")) as srv:
        a = Api(srv, "api-test")
        yield a
        a.close()


def test_health_and_state(api):
    h = api.ok(api.get("/api/health"))
    assert h["status"] == "ok" and h["simulation_alive"] and h["backend"] == "sim"
    s = fresh_state(api)
    assert s["mode"] == "teleop" and s["estop"]["latched"] is False
    # "standard" as the catalog lists it, not the simulator's "standard-X"
    assert s["episode"]["state"] == "ready" and s["episode"]["subject_id"] == "standard"
    rob = s["robot"]
    assert len(rob["pose"]) == 7 and len(rob["force_torque"]) == 6 and len(rob["q"]) == 7
    assert 1.0 < rob["contact_force_n"] < 8.0  # pressed onto the neck at start
    assert rob["safe_force_n"] == pytest.approx(10.0)
    assert s["rtf"] > 0 and s["display"]["frame"] > 0
    assert s["tick"] > 0 and s["sim_time_s"] > 0
    # Start-up lateness (loading the subject and kernels, before the API is up) is kept apart:
    # the console's counters start at zero when it is ready.
    st = s["startup"]
    assert set(st) == {"late_ticks", "dropped_ticks", "ticks"} and 0 < st["ticks"] <= s["tick"]
    assert s["late_ticks"] >= 0 and s["dropped_ticks"] >= 0


def test_openapi_lists_the_endpoints(api):
    spec = api.ok(api.get("/openapi.json"))
    paths = set(spec["paths"])
    for p in ("/api/health", "/api/state", "/api/subjects", "/api/mode", "/api/teleop/action", "/api/teleop/stop",
              "/api/recordings", "/api/recordings/start", "/api/recordings/save", "/api/recordings/discard",
              "/api/scans", "/api/scans/current", "/api/scans/{scan_id}", "/api/scans/abort", "/api/trials",
              "/api/trials/{trial_id}", "/api/trials/{trial_id}/cancel", "/api/estop", "/api/estop/reset",
              "/api/control/acquire", "/api/control/heartbeat", "/api/control/release", "/api/episode/reset"):
        assert p in paths, p
    assert "ActionBody" in spec["components"]["schemas"]


def test_subjects_policies_actions(api):
    subj = api.ok(api.get("/api/subjects"))
    splits = subj["splits"]
    assert set(splits) == {"train", "val", "test"}
    assert not set(splits["train"]) & set(splits["test"])
    one = api.ok(api.get(f"/api/subjects/{splits['val'][0]}"))
    assert one["split"] == "val" and "params" in one
    pol = api.ok(api.get("/api/policies"))["policies"]
    assert {"rule-based", "rule-based-explore", "expert"} <= set(pol)
    acts = api.ok(api.get("/api/actions"))["actions"]
    assert [a["key"] for a in acts] == ["i", "k", "l", "j", "o", "u", "6", "4", "8", "5", "9", "7"]


def test_operator_page_and_image(api):
    page = api.get("/")
    assert page.status_code == 200 and "EMERGENCY" in page.text and "/static/console.js" in page.text
    assert api.get("/static/console.js").status_code == 200
    r = api.get("/api/image.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (256, 256) and img.std() > 5


def test_teleop_moves_the_probe(api):
    api.acquire()
    before = fresh_state(api)
    out = api.ok(api.post("/api/teleop/action", {"action": "forward", "wait": True}))
    assert out["status"] == "started" and out["action"] == "forward"
    after = out["state"]
    assert after["episode"]["steps"] == before["episode"]["steps"] + 1
    assert after["action"]["last"] == "forward"
    moved = np.linalg.norm(np.array(after["robot"]["commanded"][:3]) - np.array(before["robot"]["commanded"][:3]))
    assert 0.0005 < moved < 0.003  # one 1 mm step (plus any anti-windup)
    stop = api.ok(api.post("/api/teleop/stop"))
    assert stop["status"] == "done" and stop["stage"] == 2


def test_websocket_streams_state_and_takes_heartbeats(api):
    from websockets.sync.client import connect
    url = api.srv.api_url.replace("http", "ws") + "/api/ws"
    lease = api.acquire()
    with connect(url, open_timeout=10) as ws:
        msgs = [json.loads(ws.recv(timeout=5)) for _ in range(12)]
        ws.send(json.dumps({"type": "heartbeat", "lease": lease}))
        ws.send(json.dumps({"type": "heartbeat", "lease": "not-the-lease"}))
        ws.send("not json")
        errs = []
        for _ in range(40):
            m = json.loads(ws.recv(timeout=5))
            if m["type"] == "error":
                errs.append(m["detail"])
            if len(errs) == 2:
                break
    assert all(m["type"] == "state" for m in msgs)
    seqs = [m["seq"] for m in msgs]
    assert seqs == sorted(seqs) and len(set(seqs)) > 5  # fresh snapshots, in order
    m = msgs[-1]
    for key in ("robot", "episode", "gate", "action", "estop", "mode", "recording"):
        assert key in m
    assert len(m["robot"]["pose"]) == 7 and len(m["robot"]["force_torque"]) == 6
    assert any("lease" in e or "control" in e for e in errs) and any("JSON" in e for e in errs)


def test_estop_over_websocket(api):
    from websockets.sync.client import connect
    url = api.srv.api_url.replace("http", "ws") + "/api/ws"
    with connect(url, open_timeout=10) as ws:
        ws.send(json.dumps({"type": "estop", "source": "ws-test"}))
        wait_until(lambda: api.state()["estop"]["latched"], 5, what="latched")
    assert api.state()["estop"]["source"] == "ws-test"
    api.ok(api.post("/api/estop/reset", {"confirm": True}))
