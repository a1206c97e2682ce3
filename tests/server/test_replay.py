"""Recorded episodes, replayed: what the console replays is exactly what the dataset reader reads.

Two levels: :class:`server.replay.ReplayLibrary` on a dataset written here (NaN labels, a stop
frame, a second episode saved while a reader is open), and the REST API on an episode recorded
through the live console (teleop), compared frame for frame and byte for byte with
:class:`ultrahit.data.DatasetReader`.
"""
from __future__ import annotations

import base64

import numpy as np
import pytest
from console_helpers import Api, live_console, wait_until

from server.errors import NotFound
from server.replay import ReplayLibrary, action_name
from ultrahit.core.actions import get_action
from ultrahit.data import DEFAULT_SCHEMA, NO_ACTION, ULTRASOUND_IMAGE_KEY, DatasetReader, DatasetWriter, EpisodeMeta
from ultrahit.data.images import decode_png

KEY = ULTRASOUND_IMAGE_KEY


def _frame(rng: np.random.Generator, action: int, stage: int, stop: int) -> dict:
    return {KEY: rng.integers(0, 256, (256, 256, 1), dtype=np.uint8),
            "observation.state": rng.normal(size=13).astype(np.float32),
            "action": np.array([action]), "label.stage": np.array([stage]),
            "label.gate": np.array([int(action not in (0, 10, NO_ACTION))]), "label.stop": np.array([stop]),
            "label.distances": np.array([1.5, np.nan, 0.25, -3.0, 0.0, 7.0], np.float32),
            "label.view_scores": np.array([0.5, np.nan], np.float32)}


def _write_episode(root, rng, plan, notes: str) -> None:
    writer = DatasetWriter.open(root) if (root / "meta" / "info.json").exists() else \
        DatasetWriter(root, DEFAULT_SCHEMA, fps=1.5)
    try:
        writer.start_episode(EpisodeMeta(subject_id="S0001", start_condition="good", operator="Dr Ada", notes=notes))
        for action, stage, stop in plan:
            writer.add_frame(_frame(rng, action, stage, stop))
        writer.save_episode(success=False, stage2_start_frame=None, notes=notes)
    finally:
        writer.close()


def test_the_library_replays_what_the_reader_reads(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "ds"
    lib = ReplayLibrary(root)
    assert lib.episodes() == []
    with pytest.raises(NotFound, match="no recordings yet"):
        lib.frame(0, 0)
    _write_episode(root, rng, [(0, 1, 0), (3, 1, 0), (NO_ACTION, 1, 1), (10, 2, 0), (NO_ACTION, 2, 1)], "first")
    assert [e["episode_index"] for e in lib.episodes()] == [0]
    _ = lib.frame(0, 0)  # a reader is open now ...
    _write_episode(root, rng, [(2, 1, 0), (NO_ACTION, 1, 1)], "second")  # ... and another episode is saved
    assert [e["notes"] for e in lib.episodes()] == ["first", "second"]  # reopened on the change

    reader = DatasetReader(root)
    for ep in (0, 1):
        positions = reader.episode_positions(ep)
        steps = lib.episode(ep)["steps"]
        assert steps["action"] == reader.column("action")[positions.start:positions.stop].tolist()
        assert steps["stop"] == reader.column("label.stop")[positions.start:positions.stop].tolist()
        for i, p in enumerate(positions):
            got, want = lib.frame(ep, i), reader.frame(p)
            assert got.png == reader.image_bytes(KEY, reader.global_index(p))  # the stored bytes themselves
            assert np.array_equal(got.image, want[KEY][:, :, 0])
            assert np.array_equal(got.pose, want["observation.state"][:7].astype(np.float64))
            assert np.array_equal(got.force_torque, want["observation.state"][7:].astype(np.float64))
            assert got.action == int(want["action"]) and got.timestamp == float(want["timestamp"])
            assert got.labels["stage"] == int(want["label.stage"]) and got.labels["stop"] == int(want["label.stop"])
            assert got.labels["distances"]["d2"] is None  # NaN: not available, and JSON can carry it
            assert got.labels["distances"]["d1"] == float(want["label.distances"][0])
            pub = got.public()
            assert base64.b64decode(pub["image"]["png_base64"]) == got.png
            assert pub["action"]["name"] == action_name(got.action)
    stop = lib.frame(0, 2).public()["action"]
    assert stop == {"index": NO_ACTION, "name": "stop", "stop": True, "routine": None}
    assert lib.frame(0, 0).public()["action"]["routine"] is True  # forward in stage 1
    assert lib.frame(0, 1).public()["action"]["routine"] is False
    with pytest.raises(NotFound, match="frames 0..4"):
        lib.frame(0, 5)
    with pytest.raises(NotFound, match="no episode 7"):
        lib.episode(7)


def test_a_recorded_episode_replays_frame_for_frame_over_rest(tmp_path):
    """Record through the console (teleop), then replay every frame over REST: the PNG is the
    dataset's byte for byte, the pose, action and labels are the reader's values."""
    with live_console(tmp_path) as srv:
        api = Api(srv, "replay-test")
        api.acquire()
        assert api.get("/api/recordings/0").status_code == 404  # nothing saved yet
        api.ok(api.post("/api/recordings/start", {"subject": "standard", "start": "good", "operator": "Dr Ada"}))
        plan = ["forward", "l", "stop", "yaw+", "x"]
        for a in plan:
            api.ok(api.post("/api/teleop/action", {"action": a, "wait": True}))
        wait_until(lambda: api.state()["recording"]["frames"] == len(plan), 10, what="5 frames")
        api.ok(api.post("/api/recordings/save", {"notes": "to replay"}))

        episode = api.ok(api.get("/api/recordings/0"))
        assert episode["length"] == len(plan) and episode["notes"] == "to replay"
        assert episode["steps"]["action_name"] == ["forward", "right", "stop", "yaw+", "stop"]
        assert episode["steps"]["stage"] == [1, 1, 1, 2, 2]

        reader = DatasetReader(srv.config.dataset_root)
        positions = reader.episode_positions(0)
        for i, p in enumerate(positions):
            want = reader.frame(p)
            got = api.ok(api.get(f"/api/recordings/0/frames/{i}"))
            stored = reader.image_bytes(KEY, reader.global_index(p))
            assert base64.b64decode(got["image"]["png_base64"]) == stored
            png = api.get(got["image"]["url"])
            assert png.status_code == 200 and png.headers["content-type"] == "image/png"
            assert png.content == stored
            assert np.array_equal(decode_png(png.content, 1), want[KEY])
            assert got["pose"]["position_m"] == [float(v) for v in want["observation.state"][:3]]
            assert got["pose"]["wxyz"] == [float(v) for v in want["observation.state"][3:7]]
            assert got["action"]["index"] == int(want["action"])
            assert got["labels"]["stage"] == int(want["label.stage"])
            assert got["labels"]["gate"] == int(want["label.gate"])
            assert got["labels"]["stop"] == int(want["label.stop"])
            assert list(got["labels"]["distances"].values()) == [float(v) for v in want["label.distances"]]
            assert list(got["labels"]["view_scores"].values()) == [float(v) for v in want["label.view_scores"]]
        assert got["action"]["name"] == "stop" and got["action"]["index"] == NO_ACTION
        first = api.ok(api.get("/api/recordings/0/frames/0", params={"image": "false"}))
        assert "png_base64" not in first["image"] or first["image"]["png_base64"] is None
        assert first["action"]["index"] == get_action("forward").index and first["action"]["routine"] is True

        # Refusals: the one error body, a 405 where the path is a POST, 404s that say what exists.
        r = api.get("/api/recordings/0/frames/5")
        assert r.status_code == 404 and "frames 0..4" in r.json()["detail"]
        r = api.get("/api/recordings/3")
        assert r.status_code == 404 and "saved episodes: 0..0" in r.json()["detail"]
        r = api.get("/api/recordings/start")
        assert r.status_code == 405 and r.headers["allow"] == "POST"
        assert api.get("/api/recordings/-1").status_code == 404
        api.close()
