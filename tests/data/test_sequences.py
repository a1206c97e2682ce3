"""History windows for sequence models: padding, episode boundaries, filters, caches."""
import numpy as np
import pytest

from ultrahit.data import (
    NO_ACTION,
    DatasetReader,
    DatasetWriter,
    EpisodeMeta,
    SequenceConfig,
    SequenceSampler,
    ultrasound_schema,
)

SCHEMA = ultrasound_schema(8, 8)


def build(root, episodes):
    """episodes: list of (split, stages, actions, success). Image pixel value = global index."""
    g = 0
    with DatasetWriter(root, SCHEMA, fps=1.5) as w:
        for split, stages, actions, success in episodes:
            w.start_episode(EpisodeMeta(split=split))
            for stage, action in zip(stages, actions, strict=True):
                w.add_frame({
                    "observation.images.ultrasound": np.full((8, 8, 1), g, np.uint8),
                    "observation.state": np.full(13, g, np.float32),
                    "action": action, "label.stage": stage, "label.gate": int(action not in (0, 10)),
                    "label.stop": int(action == NO_ACTION), "label.distances": np.full(6, g, np.float32),
                    "label.view_scores": np.zeros(2, np.float32)})
                g += 1
            w.save_episode(success=success)
    return root


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("seq") / "ds"
    return build(root, [
        ("train", [1, 1, 1, 2, 2, 2], [0, 3, NO_ACTION, 10, 11, 10], True),   # index 0..5
        ("val", [1, 1, 1, 1], [0, 0, 2, 0], False),                            # index 6..9
        ("train", [2, 2, 2, 2, 2, 2, 2], [10, 10, 4, 10, 10, 5, 10], True),    # index 10..16
    ])


def test_window_pads_at_episode_start_and_never_crosses_episodes(ds):
    s = SequenceSampler(ds, SequenceConfig(length=5))
    assert len(s) == 17
    first_of_ep1 = s[6]
    assert first_of_ep1["index"] == 6 and first_of_ep1["episode_index"] == 1
    # frames: the first frame repeated, never frames 2..5 of episode 0
    assert first_of_ep1["observation.images.ultrasound"][:, 0, 0, 0].tolist() == [6, 6, 6, 6, 6]
    assert first_of_ep1["frame_mask"].tolist() == [False, False, False, False, True]
    assert first_of_ep1["action_history"].tolist() == [12, 12, 12, 12]
    assert first_of_ep1["action_history_mask"].tolist() == [False] * 4
    mid = s[8]
    assert mid["observation.images.ultrasound"][:, 0, 0, 0].tolist() == [6, 6, 6, 7, 8]
    assert mid["frame_mask"].tolist() == [False, False, True, True, True]
    assert mid["action_history"].tolist() == [12, 12, 0, 0]  # actions taken at frames 6 and 7
    assert mid["action"] == 2  # target: the action taken at step t
    assert mid["observation.state"][:, 0].tolist() == [6, 6, 6, 7, 8]


def test_full_window_and_labels_of_step_t(ds):
    s = SequenceSampler(ds, SequenceConfig(length=5))
    item = s[15]
    assert item["observation.images.ultrasound"][:, 0, 0, 0].tolist() == [11, 12, 13, 14, 15]
    assert item["frame_mask"].all() and item["action_history_mask"].all()
    assert item["action_history"].tolist() == [10, 4, 10, 10]
    assert item["action"] == 5 and item["label.gate"] == 1 and item["label.stage"] == 2
    assert item["label.distances"].tolist() == [15.0] * 6
    assert item["frame_index"] == 5


def test_stop_frames_in_history_use_the_pad_action(ds):
    s = SequenceSampler(ds, SequenceConfig(length=3))
    item = s[3]  # window frames 1, 2, 3; frame 2 is the stage-1 stop frame
    assert item["action_history"].tolist() == [3, 12]
    assert item["action_history_mask"].tolist() == [True, True]
    assert s[2]["action"] == NO_ACTION and s[2]["label.stop"] == 1


def test_filters_by_stage_split_success_and_restart_at_stage_change(ds):
    stage2 = SequenceSampler(ds, SequenceConfig(stages=(2,)))
    assert len(stage2) == 10 and set(stage2.get_batch(range(len(stage2)))["label.stage"].tolist()) == {2}
    # by default the history reaches back into stage 1 of the same episode ...
    assert stage2[0]["observation.images.ultrasound"][:, 0, 0, 0].tolist() == [0, 0, 1, 2, 3]
    # ... unless it restarts at the stage change
    restart = SequenceSampler(ds, SequenceConfig(stages=(2,), restart_at_stage_change=True))
    assert restart[0]["frame_mask"].tolist() == [False, False, False, False, True]
    assert restart[1]["observation.images.ultrasound"][:, 0, 0, 0].tolist() == [3, 3, 3, 3, 4]
    val = SequenceSampler(ds, SequenceConfig(splits=("val",)))
    assert len(val) == 4 and set(val.get_batch(range(4))["episode_index"].tolist()) == {1}
    assert len(SequenceSampler(ds, SequenceConfig(successful_only=True))) == 13
    assert len(SequenceSampler(ds, SequenceConfig(episodes=(2,)))) == 7
    # a split-filtered reader still gives correct windows
    assert len(SequenceSampler(DatasetReader(ds, splits="val"), SequenceConfig(splits=("val",)))) == 4


def test_batch_equals_items_and_index_errors(ds):
    s = SequenceSampler(ds, SequenceConfig(length=4))
    idx = [16, 0, 7, 7, 3]
    batch = s.get_batch(idx)
    assert batch["observation.images.ultrasound"].shape == (5, 4, 8, 8, 1)
    assert batch["action_history"].shape == (5, 3) and batch["action"].shape == (5,)
    for b, i in enumerate(idx):
        item = s[i]
        for k, v in item.items():
            assert np.array_equal(batch[k][b], v), k
    assert np.array_equal(s[-1]["index"], s[16]["index"])
    with pytest.raises(IndexError):
        s[17]
    with pytest.raises(IndexError):
        s.get_batch([0, 99])


def test_disk_cache_is_reused_and_rebuilt_when_episodes_are_added(tmp_path):
    root = build(tmp_path / "ds", [("train", [1, 1, 1], [0, 0, 0], True)])
    cache = tmp_path / "cache"
    s1 = SequenceSampler(root, SequenceConfig(cache="disk", cache_dir=cache))
    files = list(cache.glob("*.npy"))
    assert len(files) == 1 and s1[2]["observation.images.ultrasound"][-1, 0, 0, 0] == 2
    mtime = files[0].stat().st_mtime_ns
    SequenceSampler(root, SequenceConfig(cache="disk", cache_dir=cache))
    assert files[0].stat().st_mtime_ns == mtime  # reused, not rebuilt
    with DatasetWriter.open(root) as w:
        w.start_episode()
        w.add_frame({"observation.images.ultrasound": np.full((8, 8, 1), 99, np.uint8),
                     "observation.state": np.zeros(13, np.float32), "action": 0, "label.stage": 1,
                     "label.gate": 0, "label.stop": 0, "label.distances": np.zeros(6, np.float32),
                     "label.view_scores": np.zeros(2, np.float32)})
        w.save_episode(success=True)
    s2 = SequenceSampler(root, SequenceConfig(cache="disk", cache_dir=cache))
    assert len(list(cache.glob("*.npy"))) == 1  # stale cache replaced
    assert s2[3]["observation.images.ultrasound"][-1, 0, 0, 0] == 99


def test_config_errors():
    with pytest.raises(ValueError, match="collides"):
        SequenceConfig(pad_action=3)
    with pytest.raises(ValueError, match="length"):
        SequenceConfig(length=0)
    with pytest.raises(ValueError, match="splits"):
        SequenceConfig(splits=("holdout",))
