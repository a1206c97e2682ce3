"""The files follow LeRobot v3.0's layout exactly where LeRobot reads them.

The structural checks run everywhere. The real check, loading with LeRobot's own
``LeRobotDataset``, needs lerobot, which is not a project dependency: set
``ULTRAHIT_LEROBOT_PYTHON`` to a side venv's python (see scripts/check_lerobot_compat.py).
"""
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ultrahit.data import DEFAULT_SCHEMA, DatasetWriter, EpisodeMeta

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("compat") / "ds"
    rng = np.random.default_rng(0)
    with DatasetWriter(root, DEFAULT_SCHEMA, fps=1.5) as w:
        for ep in range(2):
            w.start_episode(EpisodeMeta(split="train" if ep == 0 else "val"))
            for i in range(3):
                w.add_frame({
                    "observation.images.ultrasound": rng.integers(0, 256, (256, 256, 1), dtype=np.uint8),
                    "observation.state": rng.normal(size=13).astype(np.float32), "action": i,
                    "label.stage": 1, "label.gate": 0, "label.stop": 0,
                    "label.distances": np.zeros(6, np.float32), "label.view_scores": np.zeros(2, np.float32)})
            w.save_episode(success=True)
    return root


def test_paths_are_lerobot_v3(ds):
    files = sorted(p.relative_to(ds).as_posix() for p in ds.rglob("*") if p.is_file() and ".ultrahit" not in p.parts)
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/info.json", "meta/stats.json", "meta/tasks.parquet"]


def test_data_file_columns_are_what_hugging_face_datasets_writes(ds):
    pf = pq.ParquetFile(ds / "data/chunk-000/file-000.parquet")
    schema = pf.schema_arrow
    standard = ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    assert schema.names == list(DEFAULT_SCHEMA.features) + standard
    img = schema.field("observation.images.ultrasound").type
    assert [img.field(i).name for i in range(img.num_fields)] == ["bytes", "path"]
    state = schema.field("observation.state").type
    assert pa.types.is_fixed_size_list(state) and state.list_size == 13 and state.value_type == pa.float32()
    assert str(schema.field("action").type) == "int64" and str(schema.field("timestamp").type) == "float"
    hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.images.ultrasound"] == {"_type": "Image"}
    first = pf.read_row_group(0).slice(0, 1).to_pylist()[0]
    assert first["observation.images.ultrasound"]["bytes"][:8] == b"\x89PNG\r\n\x1a\n"  # lossless PNG
    assert first["observation.images.ultrasound"]["path"] == "frame-000000.png"


def test_episodes_table_has_lerobot_columns(ds):
    t = pq.read_table(ds / "meta/episodes/chunk-000/file-000.parquet")
    for col in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index",
                "stats/observation.images.ultrasound/mean", "stats/action/q50"):
        assert col in t.column_names
    row = t.slice(1, 1).to_pylist()[0]
    assert (row["dataset_from_index"], row["dataset_to_index"], row["length"]) == (3, 6, 3)
    assert np.asarray(row["stats/observation.images.ultrasound/mean"]).shape == (3, 1, 1)  # LeRobot's shape


def test_tasks_table_carries_pandas_index_metadata(ds):
    t = pq.read_table(ds / "meta/tasks.parquet")
    meta = json.loads(t.schema.metadata[b"pandas"])
    assert meta["index_columns"] == ["__index_level_0__"]
    assert t.column("task_index").to_pylist() == [0]


def test_stats_json_has_every_feature(ds):
    stats = json.loads((ds / "meta/stats.json").read_text())
    assert set(stats) == set(DEFAULT_SCHEMA.all_features())
    assert set(stats["observation.state"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    assert stats["observation.state"]["count"] == [6]


@pytest.mark.skipif(not os.environ.get("ULTRAHIT_LEROBOT_PYTHON"),
                    reason="needs ULTRAHIT_LEROBOT_PYTHON (side venv with lerobot)")
def test_lerobot_loads_the_dataset(ds):
    py = os.environ["ULTRAHIT_LEROBOT_PYTHON"]
    out = subprocess.run([py, str(REPO / "scripts/check_lerobot_compat.py"), str(ds)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "num_frames=6 num_episodes=2" in out.stdout and "OK" in out.stdout
    # LeRobot's own editing tools work on the dataset, results checked frame by frame
    for tool in ("MultiLeRobotDataset", "delete_episodes", "split_dataset", "merge_datasets",
                 "add_frame/save_episode"):
        assert f"tool {tool}: OK" in out.stdout, out.stdout


def test_grey_image_stats_have_lerobots_rgb_shape_everywhere(ds):
    """LeRobot's tools require image statistics of shape (3, 1, 1): in each episode row and in
    stats.json, a grey image's statistics are repeated over the three channels."""
    t = pq.read_table(ds / "meta/episodes/chunk-000/file-000.parquet")
    for stat in ("min", "max", "mean", "std", "q01", "q50", "q99"):
        v = np.asarray(t.column(f"stats/observation.images.ultrasound/{stat}").to_pylist()[0])
        assert v.shape == (3, 1, 1) and v[0] == v[1] == v[2]
    stats = json.loads((ds / "meta/stats.json").read_text())
    assert np.asarray(stats["observation.images.ultrasound"]["mean"]).shape == (3, 1, 1)


def test_opening_a_dataset_with_one_channel_image_stats_upgrades_it(ds, tmp_path, caplog):
    """A dataset written before the stats were per RGB channel gets them on the next open."""
    import logging
    import shutil
    old = tmp_path / "old"
    shutil.copytree(ds, old)
    path = old / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(path)
    for i, name in enumerate(t.column_names):
        if name.startswith("stats/observation.images.ultrasound/") and not name.endswith("/count"):
            col = pa.array([v[:1] for v in t.column(name).to_pylist()], type=t.schema.field(name).type)
            t = t.set_column(i, name, col)
    pq.write_table(t, path)
    with caplog.at_level(logging.WARNING):
        DatasetWriter.open(old).close()
    assert "per RGB channel" in caplog.text
    v = np.asarray(pq.read_table(path).column("stats/observation.images.ultrasound/mean").to_pylist()[1])
    assert v.shape == (3, 1, 1)
    assert json.loads((old / "meta/stats.json").read_text()) == json.loads((ds / "meta/stats.json").read_text())
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        DatasetWriter.open(old).close()  # nothing left to upgrade
    assert "per RGB channel" not in caplog.text
