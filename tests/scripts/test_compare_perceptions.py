"""``scripts/compare_perceptions.py``: per-feature val R², throughput and closed loop of
pre-trained perceptions side by side, as a table and a PNG; a wrong folder is a clear error."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "compare_perceptions.py"
sys.path.insert(0, str(SCRIPT.parent))

import compare_perceptions as cp  # noqa: E402


@pytest.fixture(scope="module")
def two(state_data, tmp_path_factory):
    from ultrahit.training.pretrain import get_pretrain_preset, pretrain
    root = tmp_path_factory.mktemp("cmp")
    for name, size in (("a", 32), ("b", 48)):
        pretrain([state_data], get_pretrain_preset("tiny", {"epochs": 1, "img_size": size}), root / name,
                 log=lambda s: None)
    val = root / "val.json"
    val.write_text(json.dumps({"n": 4, "final": 3, "scans": [{"final_ica": x} for x in (True, True, True, False)]}))
    return root, val


def test_the_table_and_png_hold_every_perception_with_its_size_throughput_and_closed_loop(two, tmp_path):
    root, val = two
    png = tmp_path / "cmp.png"
    r = subprocess.run([sys.executable, str(SCRIPT), "--out", str(png), f"small={root / 'a'}@{val}",
                        f"large={root / 'b'}"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "| | small | large |" in r.stdout and "| input (px) | 32 | 48 |" in r.stdout
    assert "| closed loop Final-ICA | 3/4 | - |" in r.stdout
    items = [cp.load(*cp._entry(f"x={root / n}")) for n in ("a", "b")]
    assert all(i["frames_per_s"] and i["frames_per_s"] > 0 and i["mean_r2"] is not None for i in items)
    assert png.is_file() and png.stat().st_size > 5000


def test_a_folder_that_is_not_a_pretraining_is_refused(tmp_path):
    r = subprocess.run([sys.executable, str(SCRIPT), "--out", str(tmp_path / "x.png"), f"x={tmp_path}"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not a pretrain folder" in r.stderr
    with pytest.raises(ValueError, match="NAME=PRETRAIN_FOLDER"):
        cp._entry(str(tmp_path))
