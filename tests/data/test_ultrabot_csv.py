"""UltraBot CSV import/export: key mapping, episode grouping, lossless round trip."""
import csv

import cv2
import numpy as np
import pytest
from ultrabot_helpers import ROWS, write_csv

from ultrahit.data import NO_ACTION, DatasetReader, export_ultrabot_csv, import_ultrabot_csv
from ultrahit.data.ultrabot_csv import ACTION_OF_KEY, KEY_OF_ACTION, read_ultrabot_csv, split_episodes

LEAD_TABLE = {0: "i", 1: "k", 2: "l", 3: "j", 4: "o", 5: "u", 6: "6", 7: "4", 8: "8", 9: "5", 10: "9", 11: "7"}


def test_key_table_is_the_lead_action_order():
    assert dict(KEY_OF_ACTION) == LEAD_TABLE
    assert ACTION_OF_KEY["9"] == 10 and ACTION_OF_KEY["i"] == 0


def test_episode_grouping_rule(tmp_path):
    path, _ = write_csv(tmp_path, ROWS)
    eps = split_episodes(read_ultrabot_csv(path))
    assert [len(e) for e in eps] == [7, 2, 2]
    assert [r.stage for r in eps[0]] == [1, 1, 1, 1, 2, 2, 2]
    assert len(split_episodes(read_ultrabot_csv(path), group_by_folder=False)) == 3


def test_import_maps_keys_labels_and_images(tmp_path):
    path, images = write_csv(tmp_path, ROWS)
    assert import_ultrabot_csv(path, tmp_path / "ds") == [0, 1, 2]
    r = DatasetReader(tmp_path / "ds")
    ep0 = r.episode_frames(0)
    assert ep0["action"].tolist() == [0, 0, 2, NO_ACTION, 10, 11, NO_ACTION]
    assert ep0["label.stop"].tolist() == [0, 0, 0, 1, 0, 0, 1]
    assert ep0["label.gate"].tolist() == [0, 0, 1, 0, 0, 1, 0]  # routine: stage 1 forward, stage 2 yaw+
    assert ep0["label.supervise_distance"].tolist() == [1, 1, 0, 1, 1, 1, 1]
    assert np.allclose(ep0["label.distances"][0], [0.5, 0.6, 0.7, 0.8, 0.9, 1.0])
    assert np.array_equal(ep0["observation.images.ultrasound"][4, :, :, 0], images[4])
    assert r.episodes[0]["stage2_start_frame"] == 4 and r.episodes[0]["success"]
    assert not r.episodes[2]["success"]  # ends without a stop
    assert "observation.state" not in r.schema.features


def test_round_trip_csv_dataset_csv(tmp_path):
    (tmp_path / "src").mkdir()
    path, images = write_csv(tmp_path / "src", ROWS)
    import_ultrabot_csv(path, tmp_path / "ds")
    out_csv = export_ultrabot_csv(tmp_path / "ds", tmp_path / "out")
    with open(path) as f:
        src = list(csv.DictReader(f))
    with open(out_csv) as f:
        out = list(csv.DictReader(f))
    assert len(out) == len(src)
    for a, b in zip(src, out, strict=True):
        cols = ("action_key", "stage", "supervise_distance")
        assert [a[c] for c in cols] == [b[c] for c in cols]
        for c in ("d1", "d2", "d3", "d4", "d5", "d6"):
            assert np.float32(a[c]) == np.float32(b[c])
    for img, row in zip(images, out, strict=True):
        assert np.array_equal(cv2.imread(str(tmp_path / "out" / row["path"]), cv2.IMREAD_GRAYSCALE), img)
    # importing the export gives the same dataset content
    import_ultrabot_csv(out_csv, tmp_path / "ds2")
    r1, r2 = DatasetReader(tmp_path / "ds"), DatasetReader(tmp_path / "ds2")
    assert [e["length"] for e in r1.episodes] == [e["length"] for e in r2.episodes]
    for ep in r1.episode_indices:
        a, b = r1.episode_frames(ep), r2.episode_frames(ep)
        for k in a:
            assert np.array_equal(a[k], b[k]), k
    with pytest.raises(FileExistsError):
        export_ultrabot_csv(tmp_path / "ds", tmp_path / "out")


def test_bad_csvs_are_rejected_before_anything_is_written(tmp_path):
    path, _ = write_csv(tmp_path, ROWS[:3] + [("traj_a", "q", 1, 1, 0.0)])
    with pytest.raises(ValueError, match="action_key 'q'"):
        import_ultrabot_csv(path, tmp_path / "ds")
    assert not (tmp_path / "ds").exists()
    path, _ = write_csv(tmp_path, ROWS[:2] + [("traj_a", "i", 3, 1, 0.0)])
    with pytest.raises(ValueError, match="stages \\[3\\]"):
        import_ultrabot_csv(path, tmp_path / "ds")
    (tmp_path / "bad.csv").write_text("path,action_key\nx.png,i\n")
    with pytest.raises(ValueError, match="missing columns"):
        import_ultrabot_csv(tmp_path / "bad.csv", tmp_path / "ds")
    path, _ = write_csv(tmp_path, ROWS[:2])
    (tmp_path / "traj_a" / "0001.png").unlink()
    with pytest.raises(FileNotFoundError, match="0001.png"):
        import_ultrabot_csv(path, tmp_path / "ds")


def test_images_of_other_sizes_are_resized_or_kept(tmp_path):
    (tmp_path / "t").mkdir()
    cv2.imwrite(str(tmp_path / "t" / "a.png"), np.full((100, 120), 77, np.uint8))
    (tmp_path / "m.csv").write_text("path,action_key,stage,supervise_distance,d1,d2,d3,d4,d5,d6\n"
                                    "t/a.png,i,1,1,0,0,0,0,0,0\n")
    import_ultrabot_csv(tmp_path / "m.csv", tmp_path / "resized")
    assert DatasetReader(tmp_path / "resized").frame(0)["observation.images.ultrasound"].shape == (256, 256, 1)
    import_ultrabot_csv(tmp_path / "m.csv", tmp_path / "native", image_size=None)
    img = DatasetReader(tmp_path / "native").frame(0)["observation.images.ultrasound"]
    assert img.shape == (100, 120, 1) and (img == 77).all()


def test_importing_the_same_csv_twice_is_refused(tmp_path):
    path, _ = write_csv(tmp_path, ROWS)
    assert import_ultrabot_csv(path, tmp_path / "ds") == [0, 1, 2]
    with pytest.raises(ValueError, match=r"already imported .* \(episodes 0..2"):
        import_ultrabot_csv(path, tmp_path / "ds")
    assert DatasetReader(tmp_path / "ds").num_episodes == 3
    # an edited CSV is new data: it is appended
    text = path.read_text().splitlines()
    (tmp_path / "edited.csv").write_text("\n".join(text[:5]) + "\n")
    assert import_ultrabot_csv(tmp_path / "edited.csv", tmp_path / "ds") == [3]
