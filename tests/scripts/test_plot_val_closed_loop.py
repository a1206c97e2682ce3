"""``scripts/plot_val_closed_loop.py``: one bar pair per labelled closed-loop result, from either
script's JSON; an entry that is not one is a one-line error naming it."""
import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "plot_val_closed_loop.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)


def test_a_png_from_val_closed_loop_and_learning_curve_results(tmp_path):
    a = tmp_path / "val.json"  # scripts/val_closed_loop.py
    a.write_text(json.dumps({"summary": {"n": 64, "final": 55, "pass": 58}, "scans": []}))
    b = tmp_path / "val-perception.json"  # scripts/learning_curve.py
    b.write_text(json.dumps({"policy": "ultrahit", "n": 64, "final": 43, "pass": 46, "scans": []}))
    png = tmp_path / "img" / "bars.png"
    r = _run("--out", str(png), f"shipped={a}", f"curve point={b}")
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_entry_that_is_not_a_result_is_refused_with_its_path(tmp_path):
    bad = tmp_path / "other.json"
    bad.write_text(json.dumps({"rows": []}))
    r = _run("--out", str(tmp_path / "x.png"), f"x={bad}")
    assert r.returncode != 0 and "other.json: not a val_closed_loop.py or learning_curve.py result" in r.stderr
    r = _run("--out", str(tmp_path / "x.png"), "no-equals-sign")
    assert r.returncode != 0 and "each entry is LABEL=PATH" in r.stderr
