"""Bad input is a 4xx with a message -- never a 500, and never a moved robot."""
from __future__ import annotations

import numpy as np
import pytest
from console_helpers import Api, fresh_state, live_console


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with live_console(tmp_path_factory.mktemp("bad")) as srv:
        a = Api(srv, "validator")
        a.acquire()
        yield a
        a.close()


def _robot(api):
    s = fresh_state(api)
    return np.array(s["robot"]["commanded"]), s["episode"]["subject_id"], s["episode"]["steps"], s["mode"]


BAD = [
    ("post", "/api/teleop/action", {"action": "sideways"}, "unknown action"),
    ("post", "/api/teleop/action", {"action": 42}, "action"),
    ("post", "/api/teleop/action", {}, "action"),
    ("post", "/api/teleop/action", {"action": "forward", "speed": 3}, "speed"),
    ("put", "/api/mode", {"mode": "turbo"}, "mode"),
    ("post", "/api/episode/reset", {"subject": "S9999"}, "unknown subject"),
    ("post", "/api/episode/reset", {"subject": "../../etc/passwd.json"}, "unknown subject"),
    ("post", "/api/episode/reset", {"subject": "standard", "start": "sideways"}, "start"),
    ("post", "/api/episode/reset", {"subject": "standard", "motion": "earthquake"}, "motion"),
    ("post", "/api/episode/reset", {"subject": "standard", "seed": -1}, "seed"),
    ("post", "/api/episode/reset", {"subject": "standard", "seed": "many"}, "seed"),
    ("post", "/api/episode/reset", {"subject": "standard", "seed": 1e30}, "seed"),
    ("post", "/api/episode/reset", {"subject": "standard", "seed": "5"}, "seed"),  # a JSON integer, not text
    ("post", "/api/episode/reset", {"subject": "standard", "seed": True}, "seed"),
    ("post", "/api/recordings/start", {"subject": "S0001"}, "operator"),
    ("post", "/api/recordings/start", {"subject": "S0001", "operator": ""}, "operator"),
    ("post", "/api/recordings/start", {"subject": "bogus", "operator": "Dr X"}, "unknown subject"),
    ("post", "/api/scans", {"policy": "magic", "subject": "standard"}, "unknown policy"),
    ("post", "/api/trials", {"policy": "rule-based", "split": "test", "repeats": 0}, "repeats"),
    ("post", "/api/trials", {"policy": "rule-based", "split": "test", "count": 0}, "count"),
    ("post", "/api/trials", {"policy": "rule-based", "subjects": ["S0001", "nobody"]}, "unknown subject"),
    ("post", "/api/trials", {"policy": "rule-based"}, "subjects"),
    ("post", "/api/trials", {"policy": "rule-based", "subjects": []}, "subjects"),
    ("post", "/api/trials", {"policy": "rule-based", "split": "test", "repeats": True}, "repeats"),
    # 1000 x 2 x 2 x 20 scans: the limit multiplies four fields, which the document cannot state
    ("post", "/api/trials", {"policy": "rule-based", "subjects": ["S0001"] * 1000, "starts": ["good", "poor"],
                             "motions": ["still", "moderate"], "repeats": 20}, "more than the 2000 allowed"),
    ("post", "/api/trials", {"policy": "rule-based", "subjects": ["S0001"], "split": "test"}, "not both"),
    ("post", "/api/trials", {"policy": "rule-based", "count": 3}, "count needs a split"),
    ("post", "/api/trials", {"policy": "rule-based", "split": "test", "starts": ["good", "good"]}, "twice"),
    ("post", "/api/trials", {"policy": "rule-based", "split": "test", "starts": ["great"]}, "starts"),
    ("post", "/api/trials", {"policy": "nope", "split": "test"}, "unknown policy"),
    ("post", "/api/control/acquire", {"client": ""}, "client"),
    ("post", "/api/estop/reset", {}, "confirm"),
    ("post", "/api/estop/reset", {"confirm": "yes"}, "confirm"),
    ("post", "/api/estop/reset", {"confirm": 1}, "confirm"),
    ("post", "/api/estop/reset", {"confirm": "true"}, "confirm"),
    ("post", "/api/control/acquire", {"client": "x", "force": "on"}, "force"),
]


@pytest.mark.parametrize("method,path,body,word", BAD, ids=[f"{p}:{list(b.values())[:1]}" for _, p, b, _ in BAD])
def test_bad_input_is_4xx_with_message_and_robot_unmoved(api, method, path, body, word):
    before = _robot(api)
    r = getattr(api, method)(path, body)
    assert 400 <= r.status_code < 500, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, str) and word.lower() in detail.lower(), detail
    after = _robot(api)
    np.testing.assert_allclose(after[0], before[0], atol=1e-9)
    assert after[1:] == before[1:]


def test_malformed_json_and_wrong_content(api):
    r = api.http.post("/api/teleop/action", content=b"{not json", headers={**api.headers(),
                                                                            "Content-Type": "application/json"})
    assert r.status_code == 422
    r = api.http.post("/api/teleop/action", content=b"[1, 2]", headers={**api.headers(),
                                                                         "Content-Type": "application/json"})
    assert r.status_code == 422


def test_a_method_the_path_does_not_serve_is_a_405_naming_all_it_does(api):
    for method, path, allow in [("OPTIONS", "/api/mode", "GET, PUT"), ("DELETE", "/api/trials", "GET, POST"),
                                ("PATCH", "/api/scans/A0001", "GET")]:
        r = api.http.request(method, path, headers=api.headers())
        assert r.status_code == 405 and r.headers["allow"] == allow, (method, path, r.headers.get("allow"))
        assert allow in r.json()["detail"]


def test_a_body_that_is_not_utf8_is_a_400_saying_what_to_send(api):
    r = api.http.post("/api/teleop/action", content=b"\xc3\x28\xa0", headers={**api.headers(),
                                                                              "Content-Type": "application/json"})
    assert r.status_code == 400, r.text
    assert "JSON object" in r.json()["detail"] and "UTF-8" in r.json()["detail"]


def test_unknown_ids_are_404(api):
    assert api.get("/api/scans/A9999").status_code == 404
    assert api.get("/api/trials/T9999").status_code == 404
    assert api.post("/api/trials/T9999/cancel", {}).status_code == 404
    assert api.get("/api/subjects/S9999").status_code == 422
    assert api.get("/api/nothing-here").status_code == 404


def test_state_conflicts_are_409(api):
    api.ok(api.put("/api/mode", {"mode": "teleop"}))
    assert api.post("/api/scans", {"policy": "rule-based", "subject": "standard"}).status_code == 409
    assert api.post("/api/scans/abort").status_code == 409
    assert api.post("/api/recordings/discard").status_code == 409
    assert api.post("/api/estop/reset", {"confirm": True}).status_code == 409  # not latched
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    r = api.post("/api/teleop/action", {"action": "forward"})
    assert r.status_code == 409 and "autonomous" in r.json()["detail"]
    api.ok(api.put("/api/mode", {"mode": "teleop"}))


def test_good_values_still_work(api):
    """The checks above refuse bad values only: the same endpoints accept good ones."""
    api.ok(api.post("/api/episode/reset", {"subject": "seed:7", "start": "poor", "seed": 5}))
    s = fresh_state(api)
    assert s["episode"]["subject_id"] == "seed-7" and s["episode"]["start"] == "poor"
    out = api.ok(api.post("/api/teleop/action", {"action": "9", "wait": True}))  # UltraBot key for yaw+
    assert out["action"] == "yaw+"
