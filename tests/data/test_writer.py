"""Writing and reading datasets: lossless round trip, metadata, statistics, refusals, appends."""
import json
import logging

import numpy as np
import pyarrow.parquet as pq
import pytest

from ultrahit.data import (
    DatasetLockedError,
    DatasetReader,
    DatasetWriter,
    EpisodeMeta,
    Feature,
    SchemaError,
    WriterConfig,
    ultrasound_schema,
)
from ultrahit.data.layout import DatasetFormatError
from ultrahit.data.meta import read_tasks

SCHEMA = ultrasound_schema(32, 40)


def make_frame(rng, i, stage=1):
    return {
        "observation.images.ultrasound": rng.integers(0, 256, (32, 40, 1), dtype=np.uint8),
        "observation.state": rng.normal(size=13).astype(np.float32),
        "action": int(i % 12),
        "label.stage": stage,
        "label.gate": int(i % 2),
        "label.stop": 0,
        "label.distances": rng.normal(size=6).astype(np.float32),
        "label.view_scores": rng.random(2).astype(np.float32),
    }


def record(root, lengths, seed=0, open_existing=False, config=None, **meta):
    """Write episodes of the given lengths; return the frames written, per episode."""
    rng = np.random.default_rng(seed)
    w = (DatasetWriter.open(root, config=config) if open_existing
         else DatasetWriter(root, SCHEMA, fps=1.5, config=config))
    written = []
    with w:
        for n in lengths:
            w.start_episode(EpisodeMeta(**meta))
            frames = [make_frame(rng, i, 1 if i < n // 2 else 2) for i in range(n)]
            for f in frames:
                w.add_frame(f)
            w.save_episode(success=True)
            written.append(frames)
    return written


def test_round_trip_is_lossless_and_indexed(tmp_path):
    written = record(tmp_path / "ds", [5, 7])
    r = DatasetReader(tmp_path / "ds")
    assert (r.num_episodes, r.num_frames) == (2, 12)
    flat = [f for ep in written for f in ep]
    for pos, expect in enumerate(flat):
        got = r.frame(pos)
        assert np.array_equal(got["observation.images.ultrasound"], expect["observation.images.ultrasound"])
        assert np.array_equal(got["observation.state"], expect["observation.state"])
        assert got["action"] == expect["action"] and got["label.stage"] == expect["label.stage"]
        assert got["index"] == pos
    ep1 = r.episode_frames(1)
    assert ep1["frame_index"].tolist() == list(range(7))
    assert ep1["episode_index"].tolist() == [1] * 7
    assert np.allclose(ep1["timestamp"], np.arange(7) / 1.5)
    assert ep1["observation.images.ultrasound"].shape == (7, 32, 40, 1)


def test_episode_metadata_is_stored(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, SCHEMA, fps=1.5) as w:
        w.start_episode(EpisodeMeta(subject_id="S0007", subject_json={"cca_depth_mm": 18.0},
                                    start_condition="poor", motion_json=[{"t_s": 20.0, "shift_mm": 5}],
                                    operator="Dr. Example", notes="first try", split="val"))
        rng = np.random.default_rng(1)
        for i in range(6):
            w.add_frame(make_frame(rng, i, 1 if i < 4 else 2))
        w.save_episode(success=False, notes="probe slipped")
    ep = DatasetReader(root).episodes[0]
    assert ep["subject_id"] == "S0007" and json.loads(ep["subject_json"]) == {"cca_depth_mm": 18.0}
    assert ep["start_condition"] == "poor" and json.loads(ep["motion_json"])[0]["shift_mm"] == 5
    assert ep["operator"] == "Dr. Example" and ep["notes"] == "probe slipped"
    assert ep["success"] is False and ep["split"] == "val" and ep["recovered"] is False
    assert ep["stage2_start_frame"] == 4
    assert ep["software_version"].startswith("ultrahit")
    assert ep["tasks"] and ep["length"] == 6


def test_info_tasks_and_stats_follow_lerobot_v3(tmp_path):
    root = tmp_path / "ds"
    written = record(root, [4, 6])
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, 10, 1)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["fps"] == 1.5 and info["splits"] == {"train": "0:2"}
    assert info["features"]["observation.images.ultrasound"]["shape"] == [32, 40, 1]
    assert read_tasks(root) == [EpisodeMeta().task]

    stats = DatasetReader(root).stats
    flat = [f for ep in written for f in ep]
    state = np.stack([f["observation.state"] for f in flat]).astype(np.float64)
    assert np.allclose(stats["observation.state"]["mean"], state.mean(0), atol=1e-6)
    assert np.allclose(stats["observation.state"]["std"], state.std(0), atol=1e-5)
    assert np.allclose(stats["observation.state"]["min"], state.min(0))
    pixels = np.stack([f["observation.images.ultrasound"] for f in flat]).astype(np.float64) / 255.0
    img = stats["observation.images.ultrasound"]
    # a grey image's statistics per RGB channel, as LeRobot computes (and requires) them
    assert img["mean"].shape == (3, 1, 1) and img["count"].tolist() == [10]
    for c in range(3):
        assert np.isclose(img["mean"][c, 0, 0], pixels.mean()) and np.isclose(img["std"][c, 0, 0], pixels.std())
        assert np.isclose(img["max"][c, 0, 0], pixels.max())
    assert stats["index"]["max"][0] == 9
    for key in ("q01", "q50", "q99"):
        assert key in stats["action"]


def test_files_roll_over_by_size_and_chunk(tmp_path):
    cfg = WriterConfig(data_files_size_in_mb=0.001, chunks_size=2, episodes_per_meta_file=2)
    written = record(tmp_path / "ds", [3, 3, 3, 3, 3], config=cfg)
    data = sorted(p.relative_to(tmp_path / "ds").as_posix() for p in (tmp_path / "ds/data").rglob("*.parquet"))
    assert data[:3] == ["data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
                        "data/chunk-001/file-000.parquet"]
    assert len(list((tmp_path / "ds/meta/episodes").rglob("*.parquet"))) == 3
    r = DatasetReader(tmp_path / "ds")
    assert r.num_frames == 15
    assert np.array_equal(r.frame(14)["observation.images.ultrasound"], written[4][2]["observation.images.ultrasound"])


def test_episodes_pack_into_one_file_under_the_size_limit(tmp_path):
    record(tmp_path / "ds", [3, 4, 5])
    files = list((tmp_path / "ds/data").rglob("*.parquet"))
    assert len(files) == 1 and pq.read_metadata(files[0]).num_rows == 12


def test_append_with_open_keeps_earlier_episodes(tmp_path):
    root = tmp_path / "ds"
    first = record(root, [4])
    record(root, [3], seed=5, open_existing=True)
    r = DatasetReader(root)
    assert r.num_episodes == 2 and r.num_frames == 7
    assert np.array_equal(r.frame(0)["observation.images.ultrasound"], first[0][0]["observation.images.ultrasound"])
    assert r.episodes[1]["dataset_from_index"] == 4


def test_open_with_a_smaller_file_size_rolls_new_files_and_keeps_the_old_ones(tmp_path):
    """A dataset made with LeRobot's 100 MB files, reopened with a small limit (as the console
    does, so that a save never rewrites a large file): earlier files are untouched, the next
    episodes go to new files, info.json records the new limit, and every frame reads back."""
    root = tmp_path / "ds"
    first = record(root, [3, 3])
    old = (root / "data/chunk-000/file-000.parquet").read_bytes()
    rng = np.random.default_rng(9)
    later = []
    with DatasetWriter.open(root, data_files_size_in_mb=0.001) as w:
        for n in (3, 3):
            w.start_episode(EpisodeMeta())
            frames = [make_frame(rng, i, 1) for i in range(n)]
            for f in frames:
                w.add_frame(f)
            w.save_episode(success=True)
            later.append(frames)
    assert (root / "data/chunk-000/file-000.parquet").read_bytes() == old
    assert sorted(p.name for p in (root / "data/chunk-000").glob("*.parquet")) == \
        ["file-000.parquet", "file-001.parquet", "file-002.parquet"]
    assert json.loads((root / "meta/info.json").read_text())["data_files_size_in_mb"] == 0.001
    r = DatasetReader(root)
    flat = [f for ep in first + later for f in ep]
    assert r.num_frames == len(flat) == 12
    for pos, expect in enumerate(flat):
        assert np.array_equal(r.frame(pos)["observation.images.ultrasound"], expect["observation.images.ultrasound"])
    with pytest.raises(ValueError, match="data_files_size_in_mb must be a positive number"):
        DatasetWriter.open(root, data_files_size_in_mb=0)


def test_split_filtering(tmp_path):
    root = tmp_path / "ds"
    record(root, [2, 3], split="train")
    record(root, [4], open_existing=True, split="test")
    test = DatasetReader(root, splits="test")
    assert test.num_episodes == 1 and test.num_frames == 4 and test.episode_indices == [2]
    assert test.frame(0)["index"] == 5 and test.global_index(0) == 5
    assert DatasetReader(root, splits=("train", "test")).num_frames == 9
    with pytest.raises(ValueError, match="unknown splits"):
        DatasetReader(root, splits="holdout")
    with pytest.raises(KeyError):
        test.episode_frames(0)


def test_nothing_saved_is_ever_overwritten(tmp_path):
    root = tmp_path / "ds"
    record(root, [3])
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file() and ".ultrahit" not in p.parts}
    with pytest.raises(FileExistsError, match="DatasetWriter.open"):
        DatasetWriter(root, SCHEMA, fps=1.5)
    other = SCHEMA.extended({"label.extra": Feature("int64", (1,))})
    with pytest.raises(SchemaError, match="different schema"):
        DatasetWriter.open(root, other)
    with pytest.raises(ValueError, match="fps"):
        DatasetWriter.open(root, SCHEMA, fps=30)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        DatasetWriter(tmp_path / "busy", SCHEMA, fps=1.5)
    after = {p: p.read_bytes() for p in root.rglob("*") if p.is_file() and ".ultrahit" not in p.parts}
    assert before == after


def test_a_second_writer_is_locked_out(tmp_path):
    root = tmp_path / "ds"
    w = DatasetWriter(root, SCHEMA, fps=1.5)
    with pytest.raises(DatasetLockedError, match="another writer"):
        DatasetWriter.open(root)
    w.close()
    DatasetWriter.open(root).close()


def test_episode_lifecycle_errors_and_discard(tmp_path):
    root = tmp_path / "ds"
    rng = np.random.default_rng(0)
    with DatasetWriter(root, SCHEMA, fps=1.5) as w:
        with pytest.raises(RuntimeError, match="start_episode"):
            w.add_frame(make_frame(rng, 0))
        w.start_episode()
        with pytest.raises(RuntimeError, match="still being recorded"):
            w.start_episode()
        with pytest.raises(ValueError, match="without frames"):
            w.save_episode(success=True)
        w.add_frame(make_frame(rng, 0))
        with pytest.raises(ValueError, match="timestamp"):
            w.add_frame({**make_frame(rng, 1), "timestamp": 0.0})
        with pytest.raises(SchemaError):
            w.add_frame({**make_frame(rng, 1), "action": 99})
        w.discard_episode()
        assert not w.recording and w.num_episodes == 0
        w.start_episode()
        w.add_frame(make_frame(rng, 0))
        with pytest.raises(ValueError, match="disagrees with label.stage"):
            w.save_episode(success=True, stage2_start_frame=0)
        assert w.save_episode(success=True) == 0
    with pytest.raises(ValueError, match="split"):
        EpisodeMeta(split="holdout").validated()
    with pytest.raises(ValueError, match="subject_json"):
        EpisodeMeta(subject_json="{not json").validated()


def test_close_with_unsaved_episode_keeps_it_for_the_next_open(tmp_path, caplog):
    root = tmp_path / "ds"
    rng = np.random.default_rng(0)
    w = DatasetWriter(root, SCHEMA, fps=1.5)
    w.start_episode()
    for i in range(3):
        w.add_frame(make_frame(rng, i))
    with caplog.at_level(logging.WARNING):
        w.close()
    assert "not saved" in caplog.text
    with DatasetWriter.open(root, on_incomplete="resume") as w2:
        assert w2.recording and w2.current_num_frames == 3
        w2.add_frame(make_frame(rng, 3))
        w2.save_episode(success=True)
    assert DatasetReader(root).episodes[0]["length"] == 4


def test_custom_timestamps_and_tasks(tmp_path):
    root = tmp_path / "ds"
    rng = np.random.default_rng(0)
    with DatasetWriter(root, SCHEMA, fps=1.5) as w:
        w.start_episode(EpisodeMeta(task="stage one"))
        w.add_frame({**make_frame(rng, 0), "timestamp": 0.1})
        w.add_frame({**make_frame(rng, 1), "timestamp": 0.9, "task": "stage two"})
        w.save_episode(success=True)
    r = DatasetReader(root)
    assert r.tasks == ["stage one", "stage two"]
    assert r.frame(1)["task"] == "stage two" and np.isclose(r.frame(1)["timestamp"], 0.9)
    assert r.episodes[0]["tasks"] == ["stage one", "stage two"]


def test_reader_rejects_non_datasets(tmp_path):
    with pytest.raises(DatasetFormatError, match="info.json is missing"):
        DatasetReader(tmp_path)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text(json.dumps({"codebase_version": "v2.1", "features": {}}))
    with pytest.raises(DatasetFormatError, match="v3.0"):
        DatasetReader(tmp_path)


def test_extra_image_features_of_other_sizes_and_rgb(tmp_path):
    schema = SCHEMA.extended({"observation.images.small": Feature("image", (16, 16, 1)),
                              "observation.images.rgb": Feature("image", (12, 10, 3))})
    rng = np.random.default_rng(3)
    small = rng.integers(0, 256, (16, 16), dtype=np.uint8)
    rgb = rng.integers(0, 256, (12, 10, 3), dtype=np.uint8)
    with DatasetWriter(tmp_path / "ds", schema, fps=1.5) as w:
        w.start_episode()
        w.add_frame({**make_frame(rng, 0), "observation.images.small": small, "observation.images.rgb": rgb})
        w.save_episode(success=True)
    r = DatasetReader(tmp_path / "ds")
    f = r.frame(0)
    assert np.array_equal(f["observation.images.small"][:, :, 0], small)
    assert np.array_equal(f["observation.images.rgb"], rgb)  # channel order kept
    rgb_stats = r.stats["observation.images.rgb"]
    assert rgb_stats["mean"].shape == (3, 1, 1)
    assert np.allclose(rgb_stats["mean"][:, 0, 0], rgb.reshape(-1, 3).mean(0) / 255.0)
