"""``scripts/learning_curve.py``: each point trains the heads on a nested part of the training
anatomies, scans the val check closed loop, and the curve (JSON, PNG, README) is written; a
second call resumes from what is there."""
import json
import subprocess
import sys
from pathlib import Path

from training_helpers import TINY_HEADS

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "learning_curve.py"
TINY = TINY_HEADS


def _run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=900)


def test_the_curve_has_one_point_per_count_and_resumes(state_data, tmp_path):
    out = tmp_path / "lc"
    r = _run("--data", str(state_data), "--out", str(out), "--subjects", "1,all", "--val-subjects", "1", *TINY)
    assert r.returncode == 0, r.stderr[-2000:]
    curve = json.loads((out / "curve.json").read_text())
    pts = curve["points"]
    assert [p["anatomies"] for p in pts][0] == 1 and pts[0]["frames"] < pts[-1]["frames"]
    assert all(p["exact"]["n"] == 4 and 0 <= p["exact"]["final"] <= 4 for p in pts)  # 1 subject x 4 conditions
    assert (out / "curve.png").stat().st_size > 1000 and "| training anatomies |" in (out / "README.md").read_text()
    again = _run("--data", str(state_data), "--out", str(out), "--subjects", "1,all", "--val-subjects", "1", *TINY)
    assert again.returncode == 0 and "train stop" not in again.stdout  # nothing trained twice


def test_bad_counts_are_clear_errors(state_data, tmp_path):
    r = _run("--data", str(state_data), "--out", str(tmp_path / "x"), "--subjects", "ten")
    assert r.returncode == 2 and "neither a positive number of anatomies nor 'all'" in r.stderr
    r = _run("--data", str(state_data), "--out", str(tmp_path / "x"), "--val-subjects", "31")
    assert r.returncode == 2 and "--val-subjects must be in 1..30" in r.stderr  # the val split's 30 subjects
