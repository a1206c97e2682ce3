"""``scripts/perception_by_stage.py``: a composed run's perception scored on each stage's frames
separately, per state feature; a run without a perception is a clear error."""
import json
import subprocess
import sys
from pathlib import Path

from ultrahit.data.schema import EXPERT_STATE_FEATURES

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "perception_by_stage.py"


def test_every_feature_is_scored_on_each_stages_frames(composed_run, state_data, tmp_path):
    out = tmp_path / "by-stage.json"
    r = subprocess.run([sys.executable, str(SCRIPT), str(composed_run), "--data", str(state_data), "--out", str(out),
                        "--every", "1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert list(res["features"]) == list(EXPERT_STATE_FEATURES) and res["frames"] > 0
    force = res["features"]["force"]  # measured by the robot, not estimated: exact in both stages
    assert all(force[s]["rmse"] < 1e-5 and force[s]["n"] > 0 for s in ("1", "2"))
    assert "| s1_lateral |" in r.stdout


def test_a_run_without_a_perception_is_refused(state_run, state_data, tmp_path):
    r = subprocess.run([sys.executable, str(SCRIPT), str(state_run), "--data", str(state_data), "--out",
                        str(tmp_path / "x.json")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "has no perception" in r.stderr
