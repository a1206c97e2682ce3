"""``scripts/perception_curve.py``: each point pre-trains a perception on a nested part of the
training anatomies with the same step budget, composes it with fixed heads, scans the val
check closed loop, and writes the curve; a second call resumes from what is there."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "perception_curve.py"
sys.path.insert(0, str(SCRIPT.parent))

import perception_curve as pc  # noqa: E402


def _run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=900)


def test_the_counts_are_those_the_pretraining_keeps(state_data):
    from ultrahit.training.pretrain import load_data
    d = load_data([state_data, state_data], 16)
    anatomies, frames = pc.train_counts([state_data, state_data], 1)
    kept = d.keep_train_subjects(1)
    assert anatomies == len(kept) == 1 and frames == int((d.split == "train").sum())
    every = pc.train_counts([state_data], None)
    assert every[1] == int((load_data([state_data], 16).split == "train").sum())
    assert pc.epochs_for(100, 128 * 100) == 1 and pc.epochs_for(100, 128 * 10) == 10  # the same batches per point
    assert pc.epochs_for(10**9, 1) == pc.MAX_EPOCHS and np.isfinite(pc.epochs_for(1, 0))


def test_the_curve_has_one_point_per_count_and_resumes(state_data, state_run, tmp_path):
    out = tmp_path / "pc"
    args = ["--data", str(state_data), "--heads", str(state_run), "--out", str(out), "--subjects", "1,all",
            "--steps", "2", "--val-subjects", "1", "--preset", "tiny", "--threads", "1"]
    r = _run(*args)
    assert r.returncode == 0, r.stderr[-2000:]
    pts = json.loads((out / "curve.json").read_text())["points"]
    assert [p["anatomies"] for p in pts][0] == 1 and pts[0]["frames"] < pts[-1]["frames"]
    assert all(p["closed_loop"]["n"] == 4 and np.isfinite(p["r2"]) for p in pts)  # 1 subject x 4 conditions
    assert (out / "curve.png").stat().st_size > 1000 and "| training anatomies |" in (out / "README.md").read_text()
    again = _run(*args)
    assert again.returncode == 0 and "pretrain:" not in again.stdout  # nothing trained twice


def test_bad_input_is_a_clear_error(state_data, tmp_path):
    r = _run("--data", str(state_data), "--heads", str(tmp_path), "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "is not a run folder" in r.stderr
