"""Recording round trip through the REST API into a readable LeRobot dataset episode."""
from __future__ import annotations

import numpy as np
import pytest
from console_helpers import Api, fresh_state, live_console, wait_until

from server.recorder import DATA_FILE_MB
from ultrahit.core.actions import get_action
from ultrahit.data import NO_ACTION, DatasetReader


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with live_console(tmp_path_factory.mktemp("rec")) as srv:
        a = Api(srv, "rec-test")
        a.acquire()
        yield a
        a.close()


def test_teleop_recording_round_trip(api):
    start = api.ok(api.post("/api/recordings/start", {"subject": "S0001", "start": "good", "seed": 3,
                                                      "operator": "Dr Ada", "notes": "round trip"}))
    assert start["episode_index"] == 0 and start["subject_id"] == "S0001"
    assert start["split"] in ("train", "val", "test")
    s = fresh_state(api)
    assert s["recording"]["active"] and s["recording"]["operator"] == "Dr Ada"
    assert s["episode"]["subject_id"] == "S0001"
    # A second recording cannot start, and the episode cannot be replaced under it.
    assert api.post("/api/recordings/start", {"subject": "S0002", "operator": "x"}).status_code == 409
    assert api.post("/api/episode/reset", {"subject": "S0002"}).status_code == 409
    plan = ["forward", "i", "stop", "yaw+", "x"]  # names and UltraBot keys; x ends stage 2
    for a in plan:
        api.ok(api.post("/api/teleop/action", {"action": a, "wait": True}))
    done = fresh_state(api)
    assert done["episode"]["done"] and done["episode"]["reason"] == "stopped"
    assert wait_until(lambda: api.state()["recording"]["frames"] == 5, 5, what="5 frames")
    saved = api.ok(api.post("/api/recordings/save", {"notes": "round trip, saved"}))
    assert saved["episode_index"] == 0
    assert not fresh_state(api)["recording"]["active"]

    listing = api.ok(api.get("/api/recordings"))
    assert [e["episode_index"] for e in listing["episodes"]] == [0]
    row = listing["episodes"][0]
    assert row["operator"] == "Dr Ada" and row["notes"] == "round trip, saved" and row["length"] == 5

    ds = DatasetReader(api.srv.config.dataset_root)
    assert ds.num_episodes == 1 and ds.num_frames == 5
    # small data files, so that a save late in a lab day rewrites a few MB, not 100
    assert ds.info["data_files_size_in_mb"] == DATA_FILE_MB <= 32
    ep = ds.episode(0)
    assert ep["subject_id"] == "S0001" and ep["start_condition"] == "good" and ep["operator"] == "Dr Ada"
    assert ep["success"] is bool(saved["success"])
    assert ep["stage2_start_frame"] == 3
    frames = ds.episode_frames(0)
    expected = [get_action("forward").index, get_action("forward").index, NO_ACTION, get_action("yaw+").index,
                NO_ACTION]
    assert frames["action"].ravel().tolist() == expected
    assert frames["label.stop"].ravel().tolist() == [0, 0, 1, 0, 1]
    assert frames["label.stage"].ravel().tolist() == [1, 1, 1, 2, 2]
    assert np.all(np.diff(frames["timestamp"].ravel()) > 0)
    img = ds.image("observation.images.ultrasound", 0)
    assert img.shape[:2] == (256, 256) and img.std() > 5  # a real B-mode frame, not a blank


def test_discard_leaves_dataset_unchanged(api):
    api.ok(api.post("/api/recordings/start", {"subject": "standard", "operator": "Dr Ada"}))
    api.ok(api.post("/api/teleop/action", {"action": "forward", "wait": True}))
    api.ok(api.post("/api/recordings/discard"))
    assert api.post("/api/recordings/save", {}).status_code == 409  # nothing to save now
    assert DatasetReader(api.srv.config.dataset_root).num_episodes == 1


def test_save_without_frames_is_refused(api):
    api.ok(api.post("/api/recordings/start", {"subject": "standard", "operator": "Dr Ada"}))
    r = api.post("/api/recordings/save", {})
    assert r.status_code == 409 and "no frames" in r.json()["detail"]
    api.ok(api.post("/api/recordings/discard"))


def test_recorded_autonomous_scan_is_saved_when_it_ends(api):
    api.ok(api.put("/api/mode", {"mode": "autonomous"}))
    scan = api.ok(api.post("/api/scans", {"policy": "rule-based", "subject": "standard", "record": True}))
    assert fresh_state(api)["recording"]["active"]
    # Abort it: an interrupted scan is never silently saved; it stays open for the operator.
    wait_until(lambda: (api.state().get("scan") or {}).get("decisions", 0) >= 2, 20, what="decisions")
    api.ok(api.post("/api/scans/abort"))
    s = fresh_state(api)
    assert s["scan"]["state"] == "aborted" and s["scan"]["scan_id"] == scan["scan_id"]
    assert s["recording"]["active"]
    api.ok(api.post("/api/recordings/discard"))
    api.ok(api.put("/api/mode", {"mode": "teleop"}))


CRASHING_CONSOLE = """
import os, signal, sys, time
sys.path[:0] = [{root!r}, {tests!r}]
from pathlib import Path
from console_helpers import Api, live_console, wait_until
with live_console(Path({tmp!r})) as srv:
    a = Api(srv, "crash")
    a.acquire()
    a.ok(a.post("/api/recordings/start", {{"subject": "standard", "operator": "Dr Crash"}}))
    for _ in range(3):
        a.ok(a.post("/api/teleop/action", {{"action": "forward", "wait": True}}))
    a.ok(a.post("/api/estop", {{}}, auth=False))  # flushes the episode to the journal
    wait_until(lambda: a.state()["recording"].get("interrupted"), 10)
    time.sleep(0.5)
    print("KILLING", flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
"""


def test_crash_recovered_recording_is_listed_at_once_after_restart(tmp_path):
    """A console SIGKILLed while recording: on the next start the episode is in the list at
    once (recovered, saved as a failure), not only after the next recording starts."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    code = CRASHING_CONSOLE.format(root=str(root), tests=str(root / "tests"), tmp=str(tmp_path))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240, cwd=root)
    assert "KILLING" in p.stdout and p.returncode == -9, p.stderr[-2000:]
    with live_console(tmp_path) as srv:
        a = Api(srv, "after")
        eps = a.ok(a.get("/api/recordings"))["episodes"]
        assert len(eps) == 1, eps
        assert eps[0]["recovered"] is True and eps[0]["success"] is False and eps[0]["operator"] == "Dr Crash"
        assert eps[0]["length"] == 3
        a.close()
