"""Safety at the API's edge: the e-stop latches whatever the request carries, over
REST and the WebSocket; no request produces a 5xx; mode changes wait for an e-stop reset; the
WebSocket checks Origin; the lease belongs to a client instance; bodies are size-limited."""
from __future__ import annotations

import json

import httpx
import pytest
from console_helpers import Api, fresh_state, live_console, wait_until
from websockets.sync.client import connect

#: Every e-stop body tried (content, content type); each must latch.
ESTOP_BODIES = [
    (b"", None), (b"{}", "application/json"), (b"stop", "application/x-www-form-urlencoded"),
    (b"source=curl", "application/x-www-form-urlencoded"), (b'{"source": 123}', "application/json"),
    (b"[]", "application/json"), (b"{not json", "application/json"), (b'{"source": "' + b"x" * 500 + b'"}',
                                                                        "application/json"),
    (b'{"source": NaN}', "application/json"), (b'{"source": null, "extra": [1, 2]}', "application/json"),
    (b"\xff\xfe\x00garbage", "application/octet-stream"), (b"null", "application/json"), (b"12", "text/plain"),
    (b'{"source": {"nested": {"deep": [1e999]}}}', "application/json"),
]


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with live_console(tmp_path_factory.mktemp("safety"), allowed_origins=("https://lab.example:8443",)) as s:
        yield s


@pytest.fixture()
def api(srv):
    a = Api(srv, "safety")
    a.acquire()
    yield a
    st = a.state()
    if st["estop"]["latched"]:
        a.ok(a.post("/api/estop/reset", {"confirm": True}))
    a.post("/api/control/release")
    a.close()


def _ws_url(srv, path="/api/ws"):
    return srv.api_url.replace("http://", "ws://") + path


def _reset(api):
    api.ok(api.post("/api/estop/reset", {"confirm": True}))
    assert fresh_state(api)["estop"]["latched"] is False


@pytest.mark.parametrize("body,ctype", ESTOP_BODIES, ids=[repr(b[:20]) for b, _ in ESTOP_BODIES])
def test_estop_latches_whatever_the_body(api, body, ctype):
    headers = {"Content-Type": ctype} if ctype else {}
    r = api.http.post("/api/estop", content=body, headers=headers)
    assert r.status_code == 200, r.text
    ack = r.json()
    # Self-consistent: the nested state says what the top level says.
    assert ack["latched"] is True and ack["estop"]["latched"] is True
    assert isinstance(ack["estop"]["source"], str) and len(ack["estop"]["source"]) <= 80
    assert fresh_state(api)["estop"]["latched"] is True
    _reset(api)


def test_estop_with_a_huge_body_still_latches(api):
    r = api.http.post("/api/estop", content=b'{"source": "' + b"y" * 5_000_000 + b'"}',
                      headers={"Content-Type": "application/json"})
    assert r.status_code == 200 and r.json()["estop"]["latched"] is True
    _reset(api)


def test_estop_with_a_body_that_never_ends_still_latches_at_once(api):
    """A client that announces a body and stalls (slow network, broken script) cannot delay
    the stop: the ack comes within a second while the body is still unfinished."""
    import socket
    import time as _time
    host, port = api.srv.api_url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=5) as sock:
        t0 = _time.monotonic()
        sock.sendall(b"POST /api/estop HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                     b"Content-Length: 1000\r\n\r\n{\"source\": \"sl")
        reply = sock.recv(65536).decode("utf-8", "replace")
        dt = _time.monotonic() - t0
    assert reply.startswith("HTTP/1.1 200"), reply[:200]
    assert dt < 1.5 and fresh_state(api)["estop"]["latched"] is True
    _reset(api)


def test_websocket_estop_whatever_the_message_and_bad_heartbeat_gets_an_error(srv, api):
    with connect(_ws_url(srv)) as ws:
        assert json.loads(ws.recv())["type"] == "state"
        for bad in ('{"type": "heartbeat", "lease": 123}', '{"type": "heartbeat"}', "[1, 2]", "not json",
                    '{"type": "dance"}'):
            ws.send(bad)
            for _ in range(50):  # state messages interleave; the error reply comes
                m = json.loads(ws.recv())
                if m["type"] == "error":
                    break
            assert m["type"] == "error" and m["detail"], bad
        ws.send(b'{"type": "heartbeat", "lease": []}')  # binary frame: an error too, not a closed stream
        m = next(m for m in (json.loads(ws.recv()) for _ in range(50)) if m["type"] != "state")
        assert m["type"] == "error"
        ws.send(json.dumps({"type": "estop", "source": {"who": [1, 2]}}))
        m = next(m for m in (json.loads(ws.recv()) for _ in range(50)) if m["type"] != "state")
        assert m["type"] == "estop" and m["latched"] is True and m["estop"]["latched"] is True
        assert json.loads(ws.recv())["type"] == "state"  # the stream goes on
    assert fresh_state(api)["estop"]["latched"] is True
    _reset(api)


NON_FINITE = [
    ("post", "/api/episode/reset", b'{"subject": "standard", "seed": NaN}', "seed"),
    ("post", "/api/episode/reset", b'{"subject": "standard", "seed": Infinity}', "seed"),
    ("post", "/api/teleop/action", b'{"action": -Infinity}', "action"),
    ("put", "/api/mode", b'{"mode": NaN}', "mode"),
    ("post", "/api/control/acquire", b'{"client": NaN}', "client"),
    ("post", "/api/trials", b'{"policy": "rule-based", "split": "test", "count": NaN}', "count"),
    ("post", "/api/estop/reset", b'{"confirm": NaN}', "confirm"),
]


@pytest.mark.parametrize("method,path,body,field", NON_FINITE, ids=[f"{p}:{f}" for _, p, _, f in NON_FINITE])
@pytest.mark.parametrize("auth", [True, False], ids=["token", "no-token"])
def test_non_finite_numbers_are_a_422_naming_the_field(api, method, path, body, field, auth):
    headers = {"Content-Type": "application/json", **(api.headers() if auth else {})}
    r = api.http.request(method.upper(), path, content=body, headers=headers)
    if not auth and r.status_code == 401:  # the token is checked first where one is needed: a 4xx too
        return
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert field in detail and ("finite" in detail or "valid" in detail), detail


def test_mode_change_refused_while_latched(api):
    api.ok(api.put("/api/mode", {"mode": "teleop"}))
    api.ok(api.post("/api/estop", {}, auth=False))
    r = api.put("/api/mode", {"mode": "autonomous"})
    assert r.status_code == 409 and "emergency stop" in r.json()["detail"]
    assert fresh_state(api)["mode"] == "teleop"
    _reset(api)
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    api.ok(api.put("/api/mode", {"mode": "teleop"}))


def test_websocket_origin_checked(srv):
    own = srv.api_url
    with connect(_ws_url(srv), origin=own) as ws:  # the operator page itself
        assert json.loads(ws.recv())["type"] == "state"
    with connect(_ws_url(srv), origin="https://lab.example:8443") as ws:  # configured
        assert json.loads(ws.recv())["type"] == "state"
    for evil in ("https://evil.example", "http://127.0.0.1:1", "null"):
        for path in ("/api/ws", "/api/ws/frames"):
            with pytest.raises(Exception) as err:
                with connect(_ws_url(srv, path), origin=evil) as ws:
                    ws.recv()
            assert "403" in str(err.value) or "rejected" in str(err.value).lower(), (evil, path, err.value)


def test_lease_belongs_to_the_client_instance_not_the_name(srv):
    tab1, tab2 = Api(srv, ""), Api(srv, "")
    tab1.name = tab2.name = "operator (operator page)"  # the empty default name, twice
    tab1.acquire()
    r = tab2.http.post("/api/control/acquire", json={"client": tab2.name}, headers=tab2.headers(lease=False))
    assert r.status_code == 409, r.text
    # The holder itself re-acquires (same id) by showing its lease.
    r = tab1.http.post("/api/control/acquire", json={"client": tab1.name}, headers=tab1.headers())
    assert r.status_code == 200 and r.json()["lease_id"] == tab1.lease
    tab2.acquire(force=True)  # deliberate takeover still works
    assert tab1.post("/api/teleop/action", {"action": "forward"}).status_code == 409
    tab2.ok(tab2.post("/api/control/release"))


def test_request_bodies_have_a_size_limit(api):
    big = json.dumps({"subject": "standard", "notes": "n" * 5_000_000, "operator": "x"}).encode()
    r = api.http.post("/api/recordings/start", content=big, headers={**api.headers(),
                                                                      "Content-Type": "application/json"})
    assert r.status_code == 413 and "too large" in r.json()["detail"]

    def chunks():
        for _ in range(100):
            yield b"x" * 65536
    r = api.http.post("/api/teleop/action", content=chunks(), headers={**api.headers(),
                                                                       "Content-Type": "application/json"})
    assert r.status_code == 413
    assert not fresh_state(api)["recording"]["active"]


def test_openapi_documents_4xx_and_enums(srv):
    schema = httpx.get(srv.api_url + "/openapi.json").json()
    paths = schema["paths"]
    for path, method, codes in [("/api/teleop/action", "post", {"401", "403", "409", "422", "428"}),
                                ("/api/mode", "put", {"409", "422", "428"}), ("/api/scans/{scan_id}", "get", {"404"}),
                                ("/api/estop/reset", "post", {"401", "409"})]:
        assert codes <= set(paths[path][method]["responses"]), (path, paths[path][method]["responses"].keys())
    comps = schema["components"]["schemas"]
    assert "forward" in comps["ActionBody"]["properties"]["action"]["enum"]
    assert "expert" in comps["ScanBody"]["properties"]["policy"]["enum"]
    assert set(comps["ModeBody"]["properties"]["mode"]["enum"]) == {"teleop", "autonomous"}
    assert paths["/api/estop"]["post"]["requestBody"]["required"] is False


def test_every_subject_id_the_api_returns_is_accepted(api):
    """"Continue from here" on the default subject: the state says "standard" (not the
    simulator's "standard-X"), and every id the API shows is one it accepts."""
    api.ok(api.put("/api/mode", {"mode": "teleop"}))
    api.ok(api.post("/api/episode/reset", {"subject": "standard"}))
    s = fresh_state(api)
    assert s["episode"]["subject_id"] == "standard"
    api.ok(api.post("/api/episode/reset", {"subject": s["episode"]["subject_id"], "start": "here"}))
    ids = {s["episode"]["subject_id"], "standard-X", "seed-7"}
    listing = api.ok(api.get("/api/subjects"))
    ids |= set(listing["standard"]) | {v[0] for v in listing["splits"].values() if v}
    for sid in sorted(ids):
        assert api.get(f"/api/subjects/{sid}").status_code == 200, sid
    api.ok(api.post("/api/episode/reset", {"subject": "seed-7"}))
    sid = fresh_state(api)["episode"]["subject_id"]
    api.ok(api.post("/api/episode/reset", {"subject": sid, "start": "here"}))
    api.ok(api.post("/api/episode/reset", {"subject": "standard"}))


def test_annotated_image_has_depth_scale(api):
    wait_until(lambda: api.get("/api/image.png").status_code == 200, 10, what="a frame")
    import cv2
    import numpy as np
    plain = cv2.imdecode(np.frombuffer(api.get("/api/image.png").content, np.uint8), cv2.IMREAD_UNCHANGED)
    ann = cv2.imdecode(np.frombuffer(api.get("/api/image.png?annotated=true").content, np.uint8),
                       cv2.IMREAD_UNCHANGED)
    assert plain.ndim == 2 and ann.ndim == 3 and ann.shape[0] == 2 * plain.shape[0]
    assert (ann[:, -2, :] > 200).all(axis=1).mean() > 0.9  # the white depth axis on the right edge
    ticks = (ann[:, -12:-4, :] > 200).all(axis=2).all(axis=1)  # tick rows: white across the tick length
    assert 4 <= ticks.sum() <= 40  # one per 5 mm over 40 mm (anti-aliased: a row or two each)


@pytest.mark.parametrize("body, content_type, words", [
    (b'{"mode": "teleop"', "application/json", "not valid JSON"),
    (b'{"mode": "teleop"}', "text/plain", "must be a JSON object"),
])
def test_a_body_that_is_not_a_json_object_says_so(api, body, content_type, words):
    r = api.http.request("PUT", "/api/mode", content=body, headers={**api.headers(), "Content-Type": content_type})
    assert r.status_code == 422, r.text
    assert words in r.json()["detail"], r.json()["detail"]
