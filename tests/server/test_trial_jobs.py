"""Scripted trials: background batches with progress, a results table and cancellation, on
their own simulator (the live robot does not move)."""
from __future__ import annotations

import gc

import numpy as np
import pytest
from console_helpers import Api, fresh_state, live_console, wait_until

from ultrahit.env import ScanEnv


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with live_console(tmp_path_factory.mktemp("trials")) as srv:
        a = Api(srv, "trials-test")
        yield a
        a.close()


def test_batch_runs_in_background_and_reports(api):
    before = fresh_state(api)
    job = api.ok(api.post("/api/trials", {"policy": "rule-based", "subjects": ["standard"], "starts": ["good"],
                                          "seed": 1}))
    assert job["state"] in ("queued", "running") and job["total"] == 1
    done = wait_until(lambda: (lambda j: j if j["state"] in ("done", "failed") else None)(
        api.ok(api.get(f"/api/trials/{job['trial_id']}"))), 240, 0.5, "the batch to finish")
    assert done["state"] == "done", done.get("error")
    assert done["completed"] == 1 and done["progress"] == 1.0
    row = done["results"][0]
    for k in ("subject_id", "start", "motion", "final_ica", "pass_ica", "scan_time_s", "corrections", "failure"):
        assert k in row
    assert row["subject_id"] == "standard-X" and row["scan_time_s"] > 0 and row["corrections"] == 0
    assert done["summary"]["scans"] == 1 and 0.0 <= done["summary"]["final_ica"] <= 1.0
    listed = api.ok(api.get("/api/trials"))["trials"]
    assert job["trial_id"] in [t["trial_id"] for t in listed]
    # The live robot was not driven by the batch.
    after = fresh_state(api)
    np.testing.assert_allclose(after["robot"]["commanded"], before["robot"]["commanded"], atol=1e-9)
    assert after["episode"]["steps"] == before["episode"]["steps"]
    # The batch's own world (physics, renderer, its subject's anatomy) goes when the batch ends:
    # an idle console holds the robot's subject only.
    svc = api.srv.service
    wait_until(lambda: not [o for o in gc.get_objects() if type(o) is ScanEnv and o.config is svc.env_config
                            and o is not svc.backend.env], 30, 0.5, "the batch's environment to be let go")


def test_batch_can_be_cancelled(api):
    job = api.ok(api.post("/api/trials", {"policy": "rule-based", "split": "test", "count": 4}))
    wait_until(lambda: api.ok(api.get(f"/api/trials/{job['trial_id']}"))["state"] == "running", 60,
               what="the batch to start")
    api.ok(api.post(f"/api/trials/{job['trial_id']}/cancel", {}))
    end = wait_until(lambda: (lambda j: j if j["state"] != "running" else None)(
        api.ok(api.get(f"/api/trials/{job['trial_id']}"))), 60, 0.2, "the cancel")
    assert end["state"] == "cancelled" and end["completed"] < 4
    assert api.post(f"/api/trials/{job['trial_id']}/cancel", {}).status_code == 409
