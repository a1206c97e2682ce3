"""`ultrahit dataset info | import-ultrabot | export-ultrabot` as a user runs them."""
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from ultrabot_helpers import ROWS, write_csv

from ultrahit.cli.main import main
from ultrahit.data import DEFAULT_SCHEMA, DatasetReader, DatasetWriter, EpisodeMeta
from ultrahit.data.info import dataset_summary


def make_ds(root, episodes=3, frames=6):
    rng = np.random.default_rng(0)
    with DatasetWriter(root, DEFAULT_SCHEMA, fps=1.5) as w:
        for ep in range(episodes):
            w.start_episode(EpisodeMeta(subject_id=f"S{ep:04d}", split="val" if ep == episodes - 1 else "train"))
            for i in range(frames):
                stage = 1 if i < frames // 2 else 2
                stop = i in (frames // 2 - 1, frames - 1)
                w.add_frame({
                    "observation.images.ultrasound": rng.integers(0, 256, (256, 256, 1), dtype=np.uint8),
                    "observation.state": rng.normal(size=13).astype(np.float32),
                    "action": -1 if stop else (0 if stage == 1 else 10) if i % 2 else 3,
                    "label.stage": stage, "label.gate": 0 if stop or i % 2 else 1, "label.stop": int(stop),
                    "label.distances": np.zeros(6, np.float32), "label.view_scores": np.zeros(2, np.float32)})
            w.save_episode(success=True)
    return root


@pytest.fixture
def ds(tmp_path):
    return make_ds(tmp_path / "ds")


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_info_summarises_checks_and_writes_the_png_beside_the_dataset(ds, capsys):
    code, out, err = run(capsys, "dataset", "info", str(ds))
    assert code == 0, err
    assert "3 episodes, 18 frames" in out and "stop frames: 6" in out and "routine" in out
    assert (ds.parent / "ds_summary.png").stat().st_size > 10_000
    s = dataset_summary(ds)
    assert s["stage_lengths"] == {1: [3, 3, 3], 2: [3, 3, 3]}


def test_info_works_on_dot(ds, capsys, monkeypatch):
    monkeypatch.chdir(ds)
    code, out, err = run(capsys, "dataset", "info", ".")
    assert code == 0, err
    assert (ds.parent / "ds_summary.png").is_file()


def test_info_never_overwrites_a_summary(ds, capsys):
    mine = ds.parent / "ds_summary.png"
    mine.write_bytes(b"my own file")
    code, out, err = run(capsys, "dataset", "info", str(ds))
    assert code == 0 and mine.read_bytes() == b"my own file"
    assert f"png: {ds.parent / 'ds_summary-2.png'}" in out and (ds.parent / "ds_summary-2.png").is_file()
    code, out, err = run(capsys, "dataset", "info", str(ds), "--png", str(mine))
    assert code == 2 and "never overwrites" in err and mine.read_bytes() == b"my own file"


def test_info_help_names_the_default_png_path(capsys):
    with pytest.raises(SystemExit):
        main(["dataset", "info", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    # the path the other tests find the PNG at
    assert "default: PATH_summary.png beside the dataset folder, e.g. datasets/expert_summary.png" in text


@pytest.mark.parametrize("content, message", [
    ([1, 2], "must hold a JSON object"),
    ({"codebase_version": "v3.0", "fps": 1.5}, "no 'features'"),
    ({"codebase_version": "v3.0", "fps": 1.5, "features": {"a": 3}}, "lack 'dtype' and 'shape'"),
    ({"codebase_version": "v3.0", "fps": "fast", "features": {"a": {"dtype": "float32", "shape": [1]}}},
     "'fps' must be a positive number"),
])
def test_info_rejects_a_malformed_info_json_with_a_message(tmp_path, capsys, content, message):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text(json.dumps(content))
    code, out, err = run(capsys, "dataset", "info", str(tmp_path))
    assert code == 2 and message in err and "Traceback" not in err


def test_info_rejects_a_non_dataset_and_a_file(tmp_path, capsys):
    code, _, err = run(capsys, "dataset", "info", str(tmp_path))
    assert code == 2 and "not a dataset" in err
    (tmp_path / "f").write_text("x")
    code, _, err = run(capsys, "dataset", "info", str(tmp_path / "f"))
    assert code == 2 and "not a folder" in err


def test_info_exits_non_zero_when_totals_disagree_with_the_data(ds, capsys):
    info = json.loads((ds / "meta/info.json").read_text())
    info["total_frames"] += 5
    (ds / "meta/info.json").write_text(json.dumps(info))
    code, out, err = run(capsys, "dataset", "info", str(ds))
    assert code == 1 and "total_frames = 23 but there are 18 frames" in err


def test_info_exits_non_zero_without_tasks_parquet(ds, capsys):
    (ds / "meta/tasks.parquet").unlink()
    code, out, err = run(capsys, "dataset", "info", str(ds))
    assert code == 1 and "meta/tasks.parquet is missing" in err
    assert "task_index 0 but meta/tasks.parquet has 0 tasks" in err


def test_info_reports_a_missing_data_file_without_a_traceback(ds, capsys):
    (ds / "data/chunk-000/file-000.parquet").unlink()
    code, out, err = run(capsys, "dataset", "info", str(ds))
    assert code == 1 and "data file data/chunk-000/file-000.parquet is missing" in err


def test_import_and_export_ultrabot_commands_refuse_a_duplicate_import(tmp_path, capsys):
    csv_path, images = write_csv(tmp_path, ROWS)
    dest = tmp_path / "ds"
    code, out, err = run(capsys, "dataset", "import-ultrabot", str(csv_path), str(dest))
    assert code == 0, err
    assert "imported 3 episodes (0..2)" in out
    code, out, err = run(capsys, "dataset", "import-ultrabot", str(csv_path), str(dest))
    assert code == 2 and "already imported" in err and "episodes 0..2" in err
    assert DatasetReader(dest).num_episodes == 3  # nothing added
    code, out, err = run(capsys, "dataset", "export-ultrabot", str(dest), str(tmp_path / "out"))
    assert code == 0, err
    lines = (tmp_path / "out" / "meta.csv").read_text().splitlines()
    assert len(lines) == 1 + len(ROWS)
    code, out, err = run(capsys, "dataset", "export-ultrabot", str(dest), str(tmp_path / "out"))
    assert code == 2 and "not empty" in err
    code, out, err = run(capsys, "dataset", "export-ultrabot", str(dest), str(tmp_path / "none"), "--split", "test")
    assert code == 2 and "no episodes in split(s) test" in err and not (tmp_path / "none").exists()
    # the exported CSV is a different file: importing it into a second dataset works
    code, out, err = run(capsys, "dataset", "import-ultrabot", str(tmp_path / "out" / "meta.csv"),
                         str(tmp_path / "ds2"))
    assert code == 0, err
    first = pq.read_table(dest / "data/chunk-000/file-000.parquet").column("action").to_pylist()
    again = pq.read_table(tmp_path / "ds2/data/chunk-000/file-000.parquet").column("action").to_pylist()
    assert first == again


def test_import_ultrabot_errors_are_messages(tmp_path, capsys):
    code, _, err = run(capsys, "dataset", "import-ultrabot", str(tmp_path / "nope.csv"), str(tmp_path / "ds"))
    assert code == 2 and "does not exist" in err
    code, _, err = run(capsys, "dataset", "export-ultrabot", str(tmp_path), str(tmp_path / "out"))
    assert code == 2 and "not a dataset" in err
