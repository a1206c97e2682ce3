"""The console runs the learned policies: the default autonomous policy (a model that loads ->
``ultrahit``, none -> ``expert`` with the reason), a scan with ``ultrahit`` through the console
that keeps the 1 kHz loop on time, the gate / corrector / stop display fields in the state and
on the WebSocket, and a bad run folder refused (422 from the API, exit 2 from ``ultrahit serve``).

The model is a tiny run trained here on synthetic 256 px frames (the simulator's size), as in
tests/test_policies_learned.py; a 32 px run (conftest ``tiny_run``) is the mismatched folder.
"""
import json
import time

import pytest

from console_helpers import Api, live_console, wait_until
from server.policies import PolicyPool, choose_default
from ultrahit.cli import main
from ultrahit.policies.learned_run import DEFAULT_RUN_ENV

LEARNED_KEYS = ("stage", "stop_prob", "gate_prob", "corrector_top", "T", "infer_ms")


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """A tiny `ultrahit train` run on synthetic frames at the simulator's 256 px."""
    from test_policies_learned import synthetic_dataset
    root = tmp_path_factory.mktemp("console-learned")
    data = synthetic_dataset(root / "ds")
    out = root / "run"
    assert main(["train", "--data", str(data), "--preset", "tiny", "--out", str(out), "--epochs-scale", "0.5"]) == 0
    return out


@pytest.fixture(scope="module")
def srv(sim_run, tmp_path_factory):
    with live_console(tmp_path_factory.mktemp("console"), policy="ultrahit", run=sim_run) as s:
        yield s


@pytest.fixture()
def api(srv):
    a = Api(srv)
    yield a
    a.close()


def test_default_policy_is_ultrahit_when_the_model_loads(sim_run, monkeypatch):
    monkeypatch.setenv(DEFAULT_RUN_ENV, str(sim_run))
    c = choose_default(PolicyPool(), None, None)
    assert (c.policy, c.chosen_by, c.learned) == ("ultrahit", "console", True)
    assert str(sim_run.resolve()) in c.reason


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


def test_ultrahit_scan_completes_on_time_and_shows_its_decisions(api):
    from websockets.sync.client import connect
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
    # The 1 kHz loop stayed on time while the policy thought (its act runs on its own thread).
    assert end["dropped_ticks"] == before["dropped_ticks"]
    assert end["late_ticks"] == before["late_ticks"], end["max_tick_lag_ms"]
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


@pytest.mark.parametrize("body,words", [
    ({"policy": "ultrahit", "run": "/nonexistent/run"}, "does not exist"),
    ({"policy": "expert", "run": "/nonexistent/run"}, "takes no run folder"),
])
def test_bad_run_folder_is_a_422_for_scans_and_trials(api, body, words):
    api.acquire()
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    r = api.post("/api/scans", {**body, "subject": "standard"})
    assert r.status_code == 422 and words in r.json()["detail"], r.text
    r = api.post("/api/trials", {**body, "subjects": ["standard"]})
    assert r.status_code == 422 and words in r.json()["detail"], r.text
    api.ok(api.put("/api/mode", {"mode": "teleop"}))


def test_mismatched_run_folder_is_a_422(api, tiny_run):
    """A run trained on 32 px frames cannot drive the simulator's 256 px images."""
    r = api.post("/api/trials", {"policy": "ultrahit", "run": str(tiny_run), "subjects": ["standard"]})
    assert r.status_code in (200, 422), r.text
    if r.status_code == 200:  # the size is checked on the first frame: the batch fails, clearly
        tid = r.json()["trial_id"]
        job = wait_until(lambda: (lambda j: j if j["state"] in ("done", "failed") else None)(
            api.ok(api.get(f"/api/trials/{tid}"))), 60, 0.2, "the batch")
        assert job["state"] == "failed" and "32x32" in job["error"] and "256x256" in job["error"]
    else:
        assert "32" in r.json()["detail"]


def test_trial_names_the_policy_and_run_folder(api, sim_run):
    job = api.ok(api.post("/api/trials", {"policy": "ultrahit-single", "run": str(sim_run), "subjects": ["standard"]}))
    assert job["policy"] == "ultrahit-single" and job["run_folder"] == str(sim_run.resolve())
    done = wait_until(lambda: (lambda j: j if j["state"] not in ("queued", "running") else None)(
        api.ok(api.get(f"/api/trials/{job['trial_id']}"))), 240, 0.25, "the batch")
    assert done["state"] == "done" and done["completed"] == 1, done
