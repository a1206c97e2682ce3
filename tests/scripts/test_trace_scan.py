"""``scripts/trace_scan.py``: a composed run's scan replayed with the perception's estimate and
the simulator's truth logged at every decision; the replay is the image policy's own scan."""
import importlib.util
import json
from pathlib import Path

import pytest

from ultrahit.anatomy import Population
from ultrahit.data.schema import EXPERT_STATE_FEATURES
from ultrahit.env import EnvConfig, ScanEnv
from ultrahit.policies import make_policy
from ultrahit.rollout.scan import run_scan

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "trace_scan.py"
_spec = importlib.util.spec_from_file_location("trace_scan", SCRIPT)
trace_scan = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(trace_scan)

SUBJECT = Population().split("val")[0]


def test_the_trace_replays_the_image_policys_scan_and_logs_estimate_and_truth(composed_run, tmp_path):
    scan = (SUBJECT, "good", "still", 3)
    t = trace_scan.trace(str(composed_run), scan, env=ScanEnv(EnvConfig(max_scan_time_s=6.0)))
    actions: list[str] = []
    run_scan(ScanEnv(EnvConfig(max_scan_time_s=6.0)), make_policy("ultrahit", run=str(composed_run)),
             Population().subject(SUBJECT), "good", None, seed=3, render_seed=3,
             on_step=lambda o, i, d: actions.append(d.action))
    rows = t["decisions"]
    assert rows and [r["action"] for r in rows] == actions[:len(rows)]  # the image policy's own decisions
    idx = EXPERT_STATE_FEATURES.index("stage_steps")
    for r in rows:
        assert len(r["exact"]) == len(r["estimate"]) == len(EXPERT_STATE_FEATURES)
        assert r["exact"][idx] == pytest.approx(r["estimate"][idx])  # the same decision of the same stage
        assert 0.0 <= r["score_stage2"] <= 1.0 and isinstance(r["vessels_in_view"], list)
    s = trace_scan.summary(t)
    assert s["stage1"]["decisions"] == sum(r["stage"] == 1 for r in rows)
    png = trace_scan.plot(t, ["s1_lateral", "s2_score"], tmp_path / "t.png")
    assert png.stat().st_size > 1000


def test_scans_come_from_a_per_scan_json_and_bad_input_is_refused(composed_run, state_run, tmp_path):
    f = tmp_path / "val.json"
    f.write_text(json.dumps({"scans": [
        {"subject_id": "S0006", "start": "good", "motion": None, "seed": 7919, "final_ica": True},
        {"subject_id": "S0006", "start": "poor", "motion": "moderate", "seed": 7950, "final_ica": False}]}))
    assert trace_scan.scans_from_file(f, failed=True) == [("S0006", "poor", "moderate", 7950)]
    assert len(trace_scan.scans_from_file(f, failed=False)) == 2
    with pytest.raises(ValueError, match="SUBJECT:START:MOTION:SEED"):
        trace_scan.parse_scan("S0006:good")
    with pytest.raises(ValueError, match="start must be one of"):
        trace_scan.parse_scan("S0006:fine:still:1")
    with pytest.raises(SystemExit):  # a run without perception/
        trace_scan.main([str(state_run), "--out", str(tmp_path / "o"), "--scan", "S0006:good:still:1"])
    with pytest.raises(SystemExit):  # an unknown feature to plot
        trace_scan.main([str(composed_run), "--out", str(tmp_path / "o"), "--scan", "S0006:good:still:1",
                         "--features", "s2_nope"])


def _fake_trace(final_ica: bool, pairs: list[tuple[float, float]]) -> dict:
    """A trace whose stage-2 decisions hold s2_dx (truth, estimate) pairs, every other feature 0."""
    i = EXPERT_STATE_FEATURES.index("s2_dx")
    rows = []
    for true, est in pairs:
        exact, estimate = [0.0] * len(EXPERT_STATE_FEATURES), [0.0] * len(EXPERT_STATE_FEATURES)
        exact[i], estimate[i] = true, est
        rows.append({"stage": 2, "exact": exact, "estimate": estimate})
    n = len(EXPERT_STATE_FEATURES)
    rows.append({"stage": 1, "exact": [9.0] * n, "estimate": [0.0] * n})
    return {"result": {"final_ica": final_ica}, "features": list(EXPERT_STATE_FEATURES), "decisions": rows}


def test_on_policy_errors_score_the_estimates_where_the_policy_went_by_outcome(tmp_path):
    good = _fake_trace(True, [(2.0, 2.0), (-2.0, -2.0), (0.5, -0.5)])    # exact where it matters
    bad = _fake_trace(False, [(2.0, -2.0), (-2.0, 2.0), (0.5, 0.5)])     # both large errors mis-signed
    e = trace_scan.on_policy_errors([good, bad])
    g, b = e["Final-ICA"]["features"]["s2_dx"], e["failed"]["features"]["s2_dx"]
    assert g["decisions"] == b["decisions"] == 3 and e["all"]["decisions"] == 6  # stage-1 rows left out
    assert g["sign_decisions"] == 2 and g["wrong_sign"] == 0.0 and b["wrong_sign"] == 1.0
    assert g["r2"] > 0.8 and b["r2"] < 0.0
    assert e["all"]["features"]["s2_dx"]["wrong_sign"] == 0.5
    table = trace_scan.errors_table(e)
    assert "| s2_dx |" in table and "failed (1 scans)" in table
    # --errors-only reads the traces already written, and says when there are none
    (tmp_path / "a.json").write_text(json.dumps(good))
    (tmp_path / "b.json").write_text(json.dumps(bad))
    assert trace_scan.main(["unused", "--out", str(tmp_path), "--errors-only"]) == 0
    assert json.loads((tmp_path / "on_policy_errors.json").read_text())["failed"]["scans"] == 1
    with pytest.raises(SystemExit):
        trace_scan.main(["unused", "--out", str(tmp_path / "empty"), "--errors-only"])
