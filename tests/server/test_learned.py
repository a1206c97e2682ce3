"""The console runs the learned policies: the default autonomous policy (a model that loads ->
``ultrahit``, none -> ``expert`` with the reason), a scan with ``ultrahit`` through the console
that keeps the 1 kHz loop on time, the gate / corrector / stop display fields in the state and
on the WebSocket, and a bad run folder refused (404 / 422 / 409 from the API, exit 2 from ``ultrahit serve``).

The model is a tiny run trained here on synthetic 256 px frames (the simulator's size), as in
tests/policies/test_learned.py; a 32 px run (conftest ``tiny_run``) is the mismatched folder.
"""
import json

import pytest
from console_helpers import make_config, polite_client, wait_until

from server.app import ConsoleServer
from server.policies import PolicyPool, choose_default
from ultrahit.cli.main import main
from ultrahit.policies.learned.run import DEFAULT_RUN_ENV

LEARNED_KEYS = ("stage", "stop_prob", "gate_prob", "corrector_top", "T", "infer_ms")


@pytest.fixture(scope="module")
def srv(sim_run, tmp_path_factory):
    """A console whose default policy is ``ultrahit`` on the tiny run; its scans time out after
    20 s (30 decisions) so that a scan of an untrained model stays short."""
    from ultrahit.env import EnvConfig
    cfg = make_config(tmp_path_factory.mktemp("console"), policy="ultrahit", run=sim_run)
    s = ConsoleServer(cfg, EnvConfig(max_scan_time_s=20.0)).start()
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture()
def api(srv):
    with polite_client(srv) as a:
        yield a


def test_default_policy_is_ultrahit_when_the_model_loads(sim_run, monkeypatch):
    monkeypatch.setenv(DEFAULT_RUN_ENV, str(sim_run))
    c = choose_default(PolicyPool(), None, None)
    assert (c.policy, c.chosen_by, c.learned) == ("ultrahit", "console", True)
    assert str(sim_run.resolve()) in c.reason


def test_a_model_shipped_below_the_bar_loads_but_is_not_the_default(sim_run, tmp_path, monkeypatch):
    import json
    import shutil

    held = tmp_path / "held"
    shutil.copytree(sim_run, held)
    (held / "SHIPPED.json").write_text(json.dumps({"console_default": False,
                                                   "console_default_reason": "12 % Final-ICA"}))
    monkeypatch.setenv(DEFAULT_RUN_ENV, str(held))
    c = choose_default(PolicyPool(), None, None)
    assert (c.policy, c.learned) == ("expert", False)
    assert "12 % Final-ICA" in c.reason and "--policy ultrahit" in c.reason
    assert choose_default(PolicyPool(), "ultrahit", None).policy == "ultrahit"  # still selectable


def test_default_policy_falls_back_to_expert_with_the_reason(tmp_path, monkeypatch):
    monkeypatch.setenv(DEFAULT_RUN_ENV, str(tmp_path / "no-model"))
    c = choose_default(PolicyPool(), None, None)
    assert (c.policy, c.learned) == ("expert", False)
    assert "ultrahit unavailable" in c.reason and "no trained model" in c.reason and "no-model" in c.reason


def test_operator_policy_must_load(tmp_path, tiny_run):
    with pytest.raises(ValueError, match="does not exist"):
        choose_default(PolicyPool(), "ultrahit", tmp_path / "missing")
    with pytest.raises(ValueError, match="unknown policy"):
        choose_default(PolicyPool(), "magic", None)
    with pytest.raises(ValueError, match="takes no run folder"):
        choose_default(PolicyPool(), "expert", tiny_run)
    assert choose_default(PolicyPool(), "rule-based", None).policy == "rule-based"


def test_serve_with_a_bad_run_folder_exits_2(tmp_path, capsys):
    rc = main(["serve", "--policy", "ultrahit", "--run", str(tmp_path / "missing"), "--no-viser", "--port", "0"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and len(err.strip().splitlines()) == 1


def test_state_and_policies_say_which_policy_and_why(api, sim_run):
    pol = api.ok(api.get("/api/policies"))
    assert {"ultrahit", "ultrahit-single", "e2e-single"} <= set(pol["learned"])
    assert pol["default"]["policy"] == "ultrahit" and pol["default"]["chosen_by"] == "operator"
    auto = api.state()["autonomy"]
    assert auto["policy"] == "ultrahit" and str(sim_run.resolve()) in auto["reason"]
    schema = api.ok(api.get("/openapi.json"))["components"]["schemas"]
    for body in ("ScanBody", "TrialBody"):
        assert {"ultrahit", "ultrahit-single", "e2e-single"} <= set(schema[body]["properties"]["policy"]["enum"])


def test_ultrahit_scan_completes_on_time_and_shows_its_decisions(api, monkeypatch):
    import threading

    from websockets.sync.client import connect
    pool, threads = api.srv.service.policies, set()
    take = pool.take

    def recording_take(name, run=None):  # note the thread every act() of this scan runs on
        pol, key = take(name, run)
        act = type(pol).act

        def act_here(obs, info=None):
            threads.add(threading.current_thread().name)
            return act(pol, obs, info)
        pol.act = act_here
        return pol, key
    monkeypatch.setattr(pool, "take", recording_take)
    api.acquire()
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    before = api.state()
    scan = api.ok(api.post("/api/scans", {"policy": "ultrahit", "subject": "standard", "start": "good"}))
    assert scan["policy"] == "ultrahit" and scan["run_folder"]
    url = api.srv.api_url.replace("http", "ws") + "/api/ws"
    with connect(url, open_timeout=10) as ws:  # the display fields reach the WebSocket
        dec = wait_until(lambda: (json.loads(ws.recv(timeout=5)).get("decision") or None), 30, 0, "a decision")
    assert dec["learned"] is True and dec["action"]
    for k in LEARNED_KEYS:
        assert k in dec
    assert 0.0 <= dec["stop_prob"] <= 1.0 and dec["stage"] in (1, 2) and dec["T"] >= 1
    if dec["corrector_top"] is not None:
        assert all(isinstance(n, str) and 0.0 <= p <= 1.0 for n, p in dec["corrector_top"])
    end = wait_until(lambda: (lambda s: s if s["scan"] and s["scan"]["state"] != "running" else None)(api.state()),
                     240, 0.2, "the scan to end")
    sc = end["scan"]
    assert sc["state"] == "done", sc
    assert sc["decisions"] >= 1 and sc["result"] is not None and sc["error"] is None
    assert sc["decision"]["learned"] is True
    # The policy thought on its own thread, never on the simulation thread's tick path ...
    assert threads and all(t.startswith("policy-") for t in threads), threads
    # ... and the 1 kHz loop kept the wall clock: no tick dropped (the loop never fell a
    # max_lag_s behind). Late ticks (> late_tick_s) are reported; on a loaded machine the OS
    # makes a few whatever the policy (bench/bench_console.py --learned-run compares them).
    assert end["dropped_ticks"] == before["dropped_ticks"]
    assert end["max_tick_lag_ms"] < 1e3 * api.srv.config.max_lag_s
    assert end["late_ticks"] >= before["late_ticks"] and end["rtf"] > 0.9
    api.acquire()
    api.ok(api.put("/api/mode", {"mode": "teleop"}))


def test_non_learned_policy_decision_has_no_probabilities(api):
    api.acquire()
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    api.ok(api.post("/api/scans", {"policy": "rule-based", "subject": "standard", "start": "good"}))
    s = wait_until(lambda: (lambda s: s if s["decision"] and s["scan"]["policy"] == "rule-based" else None)(
        api.state()), 30, 0.05, "a rule-based decision")
    assert s["decision"]["learned"] is False and "stop_prob" not in s["decision"]
    api.ok(api.post("/api/scans/abort"))
    api.ok(api.put("/api/mode", {"mode": "teleop"}))


@pytest.mark.parametrize("body,status,words", [
    ({"policy": "ultrahit", "run": "/nonexistent/run"}, 404, "does not exist"),  # names what is not there
    ({"policy": "ultrahit", "run": "a\u0000b"}, 404, "does not exist"),  # no file system holds that name
    ({"policy": "expert", "run": "/nonexistent/run"}, 422, "takes no run folder"),  # a wrong value
])
def test_bad_run_folder_is_refused_for_scans_and_trials(api, body, status, words):
    api.acquire()
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    r = api.post("/api/scans", {**body, "subject": "standard"})
    assert r.status_code == status and words in r.json()["detail"], r.text
    r = api.post("/api/trials", {**body, "subjects": ["standard"]})
    assert r.status_code == status and words in r.json()["detail"], r.text
    api.ok(api.put("/api/mode", {"mode": "teleop"}))


def test_a_folder_holding_no_model_is_no_run_folder(api, tmp_path):
    """A folder that is there but holds no trained model (``~``, ``/``, an empty one) is no
    run folder either: a 404 naming why, as for a path that does not exist."""
    (tmp_path / "notes").mkdir()
    api.acquire()
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    for path, extra in (("/api/scans", {"subject": "standard"}), ("/api/trials", {"subjects": ["standard"]})):
        r = api.post(path, {"policy": "ultrahit", "run": str(tmp_path), **extra})
        assert r.status_code == 404 and "holds no trained model" in r.json()["detail"], r.text
    api.ok(api.put("/api/mode", {"mode": "teleop"}))


def test_the_consoles_own_model_not_fitting_the_policy_is_a_409(api, sim_run):
    """No run named: the console's model is asked to serve the policy, and ``ultrahit-state``
    needs a state-trained run: the request is fine, the console as configured cannot serve it."""
    if "ultrahit-state" not in api.ok(api.get("/api/policies"))["policies"]:
        pytest.skip("no ultrahit-state policy registered")
    r = api.post("/api/trials", {"policy": "ultrahit-state", "subjects": ["standard"]})
    assert r.status_code == 409 and "name a run folder" in r.json()["detail"], r.text


def test_mismatched_run_folder_is_a_422(api, tiny_run):
    """A run trained on 32 px frames cannot drive the simulator's 256 px images: refused when
    it loads, for scans and for scripted trials alike."""
    api.acquire()
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    for path, extra in (("/api/scans", {"subject": "standard"}), ("/api/trials", {"subjects": ["standard"]})):
        r = api.post(path, {"policy": "ultrahit", "run": str(tiny_run), **extra})
        assert r.status_code == 422, r.text
        assert "32x32" in r.json()["detail"] and "256x256" in r.json()["detail"]
    api.ok(api.put("/api/mode", {"mode": "teleop"}))


def test_serve_with_a_mismatched_run_exits_2_and_the_default_falls_back(tiny_run, capsys, monkeypatch):
    assert main(["serve", "--policy", "ultrahit", "--run", str(tiny_run), "--no-viser", "--port", "0"]) == 2
    assert "32x32" in capsys.readouterr().err
    monkeypatch.setenv(DEFAULT_RUN_ENV, str(tiny_run))
    c = choose_default(PolicyPool(image_size=(256, 256)), None, None)
    assert c.policy == "expert" and "32x32" in c.reason


def test_trial_names_the_policy_and_run_folder(api, sim_run):
    job = api.ok(api.post("/api/trials", {"policy": "ultrahit-single", "run": str(sim_run), "subjects": ["standard"]}))
    assert job["policy"] == "ultrahit-single" and job["run_folder"] == str(sim_run.resolve())
    done = wait_until(lambda: (lambda j: j if j["state"] not in ("queued", "running") else None)(
        api.ok(api.get(f"/api/trials/{job['trial_id']}"))), 240, 0.25, "the batch")
    assert done["state"] == "done" and done["completed"] == 1, done


def test_decision_view_and_panel_text_for_learned_and_other_policies():
    from server.scan_run import decision_view
    from server.viser.console import decision_markdown, status_html
    from ultrahit.policies import Decision
    d = Decision("yaw+", gate=1, note="corrector (gate 0.81)",
                 extras={"stage": 2, "stop_prob": 0.12, "gate_prob": 0.81, "T": 5, "infer_ms": 7.5,
                         "corrector_top": [["yaw+", 0.6], ["left", 0.3], ["right", 0.1]]})
    v = decision_view(d, 2, wait_ms=8.25)
    assert v["learned"] and v["gate"] == "corrective" and v["corrector_top"][0] == ["yaw+", 0.6]
    assert (v["stop_prob"], v["gate_prob"], v["stage"], v["wait_ms"]) == (0.12, 0.81, 2, 8.25)
    snap = {"autonomy": {"policy": "ultrahit", "reason": "trained model loaded from /m"}, "decision": v,
            "gate": "corrective"}
    md = decision_markdown(snap)
    for text in ("ultrahit", "loaded from /m", "12.0 %", "81.0 %", "Corrector: yaw+", "60.0 %", "7.5 ms"):
        assert text in md, (text, md)
    assert "81%" in status_html(snap)
    other = decision_view(Decision("forward", gate=0, extras={"view": 0.5}), 1)
    assert not other["learned"] and "stop_prob" not in other and other["extras"] == {"view": 0.5}
    assert "view = 0.5" in decision_markdown({"decision": other}) and "P(stop)" not in decision_markdown(
        {"decision": other})
