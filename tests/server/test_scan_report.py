"""The decision timeline and the end-of-scan report (server.timeline, server.scan_report).

A console runs the shipped model (``models/ultrahit-cpu``, policy ``ultrahit``) with scans cut
at 8 s of scan time (12 decisions, ~8 s of wall time), so that its learned scan ends by the
timeout: a failed scan whose report must name the failure class. Then a rule-based scan,
aborted by the operator, is interrupted (no failure class) and moves the first scan's timeline
to its saved report. The helpers (outcome line, timeline records, the viser chart's data, the
timeline figure) are checked without a console.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from console_helpers import Api, make_config, polite_client, wait_until

from server.report_figures import render_timeline
from server.scan_report import outcome_line
from server.timeline import ScanTimeline, action_kind, stop_thresholds
from server.viser.timeline import SERIES, TimelineFeed, timeline_data
from ultrahit.policies import Decision

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "ultrahit-cpu"


def _png(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, "not a PNG that decodes"
    return img


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    if not (SHIPPED / "stop").is_dir():
        pytest.skip("the shipped model models/ultrahit-cpu is not in this checkout")
    from server.app import ConsoleServer
    from ultrahit.env import EnvConfig
    s = ConsoleServer(make_config(tmp_path_factory.mktemp("reports"), policy="ultrahit"),
                      EnvConfig(max_scan_time_s=8.0)).start()
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture()
def api(srv):
    with polite_client(srv) as a:
        yield a


def _ended(api: Api, scan_id: str, timeout: float = 300.0) -> dict:
    return wait_until(lambda: (lambda r: r if r["state"] in ("ready", "failed") else None)(
        api.ok(api.get(f"/api/scans/{scan_id}/report"))), timeout, 0.25, f"the report of {scan_id}")


def test_a_learned_scan_has_a_live_timeline_and_a_report_naming_its_failure_class(api):
    api.acquire()
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    sid = api.ok(api.post("/api/scans", {"policy": "ultrahit", "subject": "standard"}))["scan_id"]
    # While it runs: the decisions so far, the rest with ?since; no report yet (409), state running.
    live = wait_until(lambda: (lambda t: t if t["count"] >= 3 else None)(api.ok(api.get(f"/api/scans/{sid}/timeline"))),
                      120, 0.2, "three decisions")
    assert live["learned"] and live["policy"] == "ultrahit" and live["stop_threshold"] == {"1": 0.5, "2": 0.3}
    assert live["simulation_only"] == ["scores"]
    d0 = live["decisions"][0]
    assert d0["i"] == 0 and d0["t"] == 0.0 and d0["stage"] == 1 and d0["stop_threshold"] == 0.5
    assert 0.0 <= d0["stop_prob"] <= 1.0 and d0["kind"] in ("routine", "corrective", "stop")
    assert set(d0["scores"]) == {"stage1", "stage2"}  # the simulator knows them
    rest = api.ok(api.get(f"/api/scans/{sid}/timeline", params={"since": 2}))
    assert rest["since"] == 2 and rest["decisions"][0]["i"] == 2
    rep = api.ok(api.get(f"/api/scans/{sid}/report"))
    if rep["state"] == "running":
        assert rep["outcome"] == "running" and rep["files"] == {}
        r = api.get(f"/api/scans/{sid}/report.png")
        assert r.status_code == 409 and "when the scan ends" in r.json()["detail"], r.text
    # It ends by the timeout: a failed scan, with its report written beside the dataset.
    rep = _ended(api, sid)
    assert rep["state"] == "ready", rep
    assert rep["failure_class"] in ("timeout", "motion loop") and rep["ended_by"] == "timeout"
    assert f"failure class: {rep['failure_class']}" in rep["outcome"] and rep["outcome"].startswith("FAILED")
    folder = Path(rep["folder"])
    assert folder.parent == api.srv.config.reports_dir and folder.name.endswith(sid)
    assert sorted(p.name for p in folder.iterdir()) == ["report.png", "result.json", "timeline.json", "timeline.png"]
    scan = api.ok(api.get(f"/api/scans/{sid}"))
    assert scan["report"]["state"] == "ready"
    assert scan["report"]["links"]["report_png"] == f"/api/scans/{sid}/report.png"
    # The JSON: the metrics, and every decision.
    result = json.loads((folder / "result.json").read_text())
    assert result["scan"]["result"]["failure_class"] == rep["failure_class"] and result["outcome"] == rep["outcome"]
    saved = json.loads((folder / "timeline.json").read_text())
    assert saved["count"] == scan["decisions"] == len(saved["decisions"]) >= 10
    assert [d["action"] for d in saved["decisions"] if d["action"] != "stop"] == scan["result"]["actions"]
    # The PNGs decode: the CLI's scan report (path, force, scores, frames) and the timeline.
    for link, min_hw in (("report_png", (800, 1400)), ("timeline_png", (450, 1100))):
        r = api.get(rep["links"][link])
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        img = _png(r.content)
        assert img.shape[0] >= min_hw[0] and img.shape[1] >= min_hw[1] and img.std() > 5
        assert r.content == (folder / rep["files"][link]).read_bytes()
    api.acquire()  # (the lease lapsed while the scan ran: this client sent no heartbeat)
    api.ok(api.put("/api/mode", {"mode": "teleop"}))


def test_an_aborted_scan_is_interrupted_and_earlier_timelines_come_from_their_report(api):
    api.acquire()
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    first = api.ok(api.get("/api/scans/A0001"))  # the learned scan of the test above
    assert first["report"]["state"] == "ready"
    sid = api.ok(api.post("/api/scans", {"policy": "rule-based", "subject": "standard"}))["scan_id"]
    wait_until(lambda: api.ok(api.get(f"/api/scans/{sid}/timeline"))["count"] >= 1, 60, 0.1, "a decision")
    api.ok(api.post("/api/scans/abort"))
    rep = _ended(api, sid)
    assert rep["state"] == "ready" and rep["failure_class"] is None and rep["ended_by"] == "operator abort"
    assert rep["outcome"].startswith("INTERRUPTED: operator abort")
    tl = api.ok(api.get(f"/api/scans/{sid}/timeline"))
    assert not tl["learned"] and tl["stop_threshold"] is None and tl["decisions"][0]["stop_prob"] is None
    # The learned scan is no longer the console's: its timeline comes from its saved report.
    old = api.ok(api.get("/api/scans/A0001/timeline", params={"since": 1}))
    assert old["count"] == first["decisions"] and len(old["decisions"]) == first["decisions"] - 1
    api.acquire()
    api.ok(api.put("/api/mode", {"mode": "teleop"}))


def test_unknown_scans_and_bad_values_are_refused(api):
    for path in ("timeline", "timeline.png", "report", "report.png"):
        r = api.get(f"/api/scans/Z9999/{path}")
        assert r.status_code == 404 and "no scan 'Z9999'" in r.json()["detail"], r.text
    r = api.get("/api/scans/A0001/timeline", params={"since": -1})
    assert r.status_code == 422 and "since" in r.json()["detail"]


# --- without a console -----------------------------------------------------------------------------
def _timeline(n: int = 8) -> ScanTimeline:
    tl = ScanTimeline("A0007", "ultrahit", {"1": 0.5, "2": 0.3}, 0.5)
    from server.scan_run import decision_view
    for i in range(n):
        stage = 1 if i < n // 2 else 2
        action = "stop" if i == n // 2 - 1 else ("forward" if i % 3 == 0 else "left")
        ex = {"stage": stage, "stop_prob": 0.1 * i, "gate_prob": None if i == 2 else 0.6, "corrector_top": None,
              "T": 5, "infer_ms": 3.0, "force_guard": i == 2, "revisit": i == 6}
        obs = {"time": 0.667 * i, "stage": stage, "image": np.full((4, 4), i, np.uint8)}
        tl.note(decision_view(Decision(action, gate=1, note="n", extras=ex), stage), obs,
                {"scores": {"stage1": 0.2, "stage2": 0.05 * i}})
    tl.note_final({"image": np.zeros((4, 4), np.uint8)}, n)
    return tl


def test_timeline_records_what_the_plots_show():
    tl = _timeline()
    rows = tl.public()["decisions"]
    assert [r["kind"] for r in rows[:4]] == ["routine", "corrective", "corrective", "stop"]
    assert rows[1]["axis"] == "y" and rows[3]["axis"] is None
    assert (rows[6]["kind"], rows[6]["axis"]) == ("corrective", "x")  # forward is stage 1's routine only
    assert rows[2]["notes"] == ["force_guard"] and rows[6]["notes"] == ["revisit"] and rows[2]["gate_prob"] is None
    assert rows[0]["stop_threshold"] == 0.5 and rows[5]["stop_threshold"] == 0.3
    assert sorted(tl.frames) == list(range(9))  # one per decision and the last frame
    tl.release_frames()
    assert tl.frames == {} and len(tl.public(since=5)["decisions"]) == 3
    assert action_kind("yaw+", 2) == "routine" and action_kind("forward", 2) == "corrective"

    class Learned:
        config = type("C", (), {"stop_threshold": 0.5, "stop_threshold_s2": None, "gate_threshold": 0.5})()

        def stop_threshold(self) -> float:
            return 0.5
    assert stop_thresholds(Learned()) == {"1": 0.5, "2": 0.5} and stop_thresholds(object()) is None


def test_viser_chart_data_and_the_timeline_figure(tmp_path):
    tl = _timeline()
    data = timeline_data(tl.entries)
    assert len(data) == len(SERIES) + 1 and all(len(a) == len(tl) for a in data)
    assert np.isnan(data[3][2]) and data[4][-1] > 1.0 and data[4][0] == 0.0  # gate not evaluated; stage 2 shaded
    feed = TimelineFeed()
    assert feed.update(tl) and not feed.update(tl) and feed.key == ("A0007", 8)
    assert feed.update(None) and all(len(a) == 2 for a in feed.data)
    out = render_timeline(tl.public(), tmp_path / "t.png", title="t")
    assert _png(out.read_bytes()).shape[:2] == (520, 1200)


def test_outcome_line_names_the_failure_class():
    base = {"scan_time_s": 93.4, "corrections": 7, "pass_ica": True}
    assert outcome_line({"state": "running"}) == "running"
    assert outcome_line({"state": "done", "result": {**base, "final_ica": True}}).startswith("SUCCESS")
    failed = outcome_line({"state": "done", "result": {**base, "final_ica": False, "failure": "mis-targeted vessel",
                                                       "failure_class": "mis-targeted vessel"}})
    assert failed == "FAILED, failure class: mis-targeted vessel (Pass-ICA yes, 93.4 s, 7 corrections)"
    stopped = outcome_line({"state": "aborted", "result": {**base, "final_ica": False, "failure": "emergency stop",
                                                           "failure_class": None}})
    assert stopped.startswith("INTERRUPTED: emergency stop")
    assert outcome_line({"state": "failed", "error": "policy failed: x"}) == "failed: policy failed: x"
