"""A real writer process is SIGKILLed mid-episode and mid-save; nothing saved is lost, no file
is unreadable, and the next open recovers or discards the interrupted episode as documented."""
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ultrahit.data import DatasetReader, DatasetWriter, IncompleteEpisodeError
from ultrahit.data.layout import STAGING_DIR

REPO = Path(__file__).resolve().parents[2]
# The child scripts live in a temp folder: put this checkout first on their path, so that they
# run the code under test (not whichever checkout an editable install points at).
CHILD_ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}

# The child writes 2 episodes of 10 frames, then records episode 2 and, in mode "save", saves
# it. An os.fsync wrapper announces and blocks when a temp file whose path contains HOLD is
# about to be made durable (after SKIP earlier such files), i.e. in the middle of writing
# that file: the kill lands exactly there.
CHILD = textwrap.dedent("""
    import os, sys, time
    import numpy as np
    from ultrahit.data import DatasetWriter, EpisodeMeta, WriterConfig, ultrasound_schema

    root, mode, hold, skip = sys.argv[1], sys.argv[2], sys.argv[3], [int(sys.argv[4])]
    real_fsync = os.fsync
    def fsync(fd):
        try:
            path = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            path = ""
        if hold != "-" and hold in path and ".tmp-" in path:
            if skip[0] == 0:
                print("HOLDING", path, flush=True)
                time.sleep(120)
            skip[0] -= 1
        real_fsync(fd)

    def frame(ep, i):
        rng = np.random.default_rng(1000 * ep + i)
        return {"observation.images.ultrasound": rng.integers(0, 256, (16, 16, 1), dtype=np.uint8),
                "observation.state": rng.normal(size=13).astype(np.float32), "action": i % 12,
                "label.stage": 1 if i < 6 else 2, "label.gate": 0, "label.stop": int(i == 9),
                "label.distances": np.zeros(6, np.float32), "label.view_scores": np.zeros(2, np.float32)}

    w = DatasetWriter(root, ultrasound_schema(16, 16), fps=2.0, config=WriterConfig(flush_every_frames=4))
    for ep in range(2):
        w.start_episode(EpisodeMeta(subject_id=f"s{ep}"))
        for i in range(10):
            w.add_frame(frame(ep, i))
        w.save_episode(success=True)
    os.fsync = fsync
    w.start_episode(EpisodeMeta(subject_id="s2"))
    for i in range(10):
        w.add_frame(frame(2, i))
    if mode == "record":
        print("RECORDING", flush=True)
        time.sleep(120)
    w.save_episode(success=True)
    print("DONE", flush=True)
""")


def expected_frame(ep, i):
    rng = np.random.default_rng(1000 * ep + i)
    return rng.integers(0, 256, (16, 16, 1), dtype=np.uint8), rng.normal(size=13).astype(np.float32)


def run_and_kill(tmp_path: Path, mode: str, hold: str = "-", skip: int = 0) -> Path:
    """Start the child, wait until it is at the announced point, SIGKILL it."""
    root = tmp_path / "ds"
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    proc = subprocess.Popen([sys.executable, str(script), str(root), mode, hold, str(skip)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=CHILD_ENV)
    try:
        line = proc.stdout.readline()
        assert line.startswith(("RECORDING", "HOLDING")), f"child said {line!r}: {proc.stderr.read()}"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return root


def assert_every_file_readable(root: Path) -> None:
    for p in root.rglob("*.parquet"):
        pq.read_table(p)  # raises on a torn file
    for p in root.rglob("*.json"):
        assert p.read_text().strip()


def assert_saved_episodes_intact(reader: DatasetReader, episodes=(0, 1)) -> None:
    for ep in episodes:
        frames = reader.episode_frames(ep)
        assert len(frames["frame_index"]) == 10
        for i in range(10):
            img, state = expected_frame(ep, i)
            assert np.array_equal(frames["observation.images.ultrasound"][i], img)
            assert np.array_equal(frames["observation.state"][i], state)


def test_kill_while_recording_then_save_recovers_staged_frames(tmp_path, caplog):
    root = run_and_kill(tmp_path, "record")
    assert_every_file_readable(root)
    before = DatasetReader(root)  # readable before any recovery, shows only saved episodes
    assert before.num_episodes == 2
    assert_saved_episodes_intact(before)
    with caplog.at_level(logging.WARNING):
        DatasetWriter.open(root).close()  # default on_incomplete="save"
    assert "episode 2 was being recorded" in caplog.text
    r = DatasetReader(root)
    assert r.num_episodes == 3
    ep = r.episodes[2]
    # flush_every_frames=4: frames 0..7 were staged, the 2 buffered ones died with the process
    assert ep["length"] == 8 and ep["recovered"] and not ep["success"] and "recovered" in ep["notes"]
    img, _ = expected_frame(2, 7)
    assert np.array_equal(r.episode_frames(2)["observation.images.ultrasound"][7], img)
    assert_saved_episodes_intact(r)
    assert r.info["total_frames"] == 28
    assert not any((root / STAGING_DIR).iterdir())


def test_kill_while_recording_then_discard_or_resume_or_raise(tmp_path):
    root = run_and_kill(tmp_path, "record")
    with pytest.raises(IncompleteEpisodeError, match="episode 2"):
        DatasetWriter.open(root, on_incomplete="raise")
    assert any((root / STAGING_DIR).iterdir())  # still there, nothing decided
    w = DatasetWriter.open(root, on_incomplete="resume")
    assert w.recording and w.current_num_frames == 8
    w.close()
    DatasetWriter.open(root, on_incomplete="discard").close()
    r = DatasetReader(root)
    assert r.num_episodes == 2 and r.num_frames == 20
    assert_saved_episodes_intact(r)


@pytest.mark.parametrize("hold, skip", [("/data/chunk-", 0), ("/meta/episodes/", 0), (".info.json", 0),
                                        (".part-", 1)])
def test_kill_inside_a_file_write_leaves_no_torn_file(tmp_path, hold, skip):
    """Killed while writing the data file, the episodes file, info.json or a journal part."""
    root = run_and_kill(tmp_path, "save", hold, skip)
    assert_every_file_readable(root)
    assert any(p.name.startswith(".") for p in root.rglob("*.tmp-*"))  # the kill hit a write
    before = DatasetReader(root)
    assert before.num_episodes in (2, 3)
    assert_saved_episodes_intact(before)
    DatasetWriter.open(root).close()
    r = DatasetReader(root)
    assert_saved_episodes_intact(r)
    assert not list(root.rglob("*.tmp-*"))  # temp files cleaned up by the writer
    if hold == ".part-":
        # killed while staging frames 4..7: the episode is recovered from frames 0..3
        assert r.num_episodes == 3 and r.episodes[2]["length"] == 4 and r.episodes[2]["recovered"]
    else:
        # the save had its commit plan: it is finished exactly as intended
        assert r.num_episodes == 3 and r.episodes[2]["length"] == 10
        assert r.episodes[2]["success"] and not r.episodes[2]["recovered"]
        assert_saved_episodes_intact(r, (0, 1, 2))
    assert r.info["total_episodes"] == r.num_episodes and r.info["total_frames"] == r.num_frames
    assert r.stats["index"]["count"][0] == r.num_frames


def test_random_kills_never_lose_saved_episodes(tmp_path):
    """Kill a bulk writer at arbitrary moments; after each kill the dataset reopens and every
    episode that was saved before is still there, unchanged."""
    script = tmp_path / "bulk.py"
    script.write_text(textwrap.dedent("""
        import sys
        import numpy as np
        from ultrahit.data import DatasetWriter, WriterConfig, ultrasound_schema
        from pathlib import Path
        root = Path(sys.argv[1])
        cfg = WriterConfig(flush_every_frames=3, data_files_size_in_mb=0.05)
        w = (DatasetWriter.open(root, config=cfg) if (root / "meta/info.json").exists()
             else DatasetWriter(root, ultrasound_schema(16, 16), fps=2.0, config=cfg))
        rng = np.random.default_rng()
        while True:
            w.start_episode()
            for i in range(7):
                w.add_frame({"observation.images.ultrasound": rng.integers(0, 256, (16, 16, 1), dtype=np.uint8),
                             "observation.state": np.full(13, w.num_episodes, np.float32), "action": i,
                             "label.stage": 1, "label.gate": 0, "label.stop": 0,
                             "label.distances": np.zeros(6, np.float32),
                             "label.view_scores": np.zeros(2, np.float32)})
            w.save_episode(success=True)
            print(w.num_episodes, flush=True)
    """))
    root = tmp_path / "ds"
    rng = np.random.default_rng(7)
    seen: dict[int, np.ndarray] = {}
    for _ in range(4):
        proc = subprocess.Popen([sys.executable, str(script), str(root)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=CHILD_ENV)
        if not proc.stdout.readline():  # wait until at least one episode is saved in this run
            proc.wait()
            pytest.fail(f"writer child failed: {proc.stderr.read()}")
        time.sleep(float(rng.uniform(0.0, 0.3)))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert_every_file_readable(root)
        DatasetWriter.open(root, on_incomplete="discard").close()
        r = DatasetReader(root)
        for ep, state in seen.items():
            assert np.array_equal(r.episode_frames(ep, decode_images=False)["observation.state"], state)
        for ep in r.episode_indices:
            seen[ep] = r.episode_frames(ep, decode_images=False)["observation.state"]
        assert all(e["length"] == 7 for e in r.episodes)


def test_an_error_midway_through_a_save_is_finished_by_the_next_open(tmp_path, monkeypatch):
    """E.g. the disk fills up while the episodes file is written: the writer closes itself,
    the saved episodes stay readable, and reopening completes the save from its plan."""
    from ultrahit.data import EpisodeMeta, ultrasound_schema
    from ultrahit.data import commit as commit_mod

    root = tmp_path / "ds"
    rng = np.random.default_rng(0)

    def frame(i):
        return {"observation.images.ultrasound": rng.integers(0, 256, (16, 16, 1), dtype=np.uint8),
                "observation.state": np.full(13, i, np.float32), "action": 0, "label.stage": 1,
                "label.gate": 0, "label.stop": 0, "label.distances": np.zeros(6, np.float32),
                "label.view_scores": np.zeros(2, np.float32)}

    w = DatasetWriter(root, ultrasound_schema(16, 16), fps=2.0)
    w.start_episode()
    w.add_frame(frame(0))
    w.save_episode(success=True)
    real = commit_mod.atomic_write_parquet

    def failing(path, table, **kw):
        if "meta/episodes" in str(path):
            raise OSError(28, "No space left on device")
        real(path, table, **kw)

    monkeypatch.setattr(commit_mod, "atomic_write_parquet", failing)
    w.start_episode(EpisodeMeta(notes="second"))
    w.add_frame(frame(1))
    w.add_frame(frame(2))
    with pytest.raises(RuntimeError, match="DatasetWriter.open"):
        w.save_episode(success=True)
    with pytest.raises(RuntimeError, match="closed"):
        w.start_episode()
    assert DatasetReader(root).num_episodes == 1  # data file already has the rows; not listed yet
    monkeypatch.setattr(commit_mod, "atomic_write_parquet", real)
    DatasetWriter.open(root).close()
    r = DatasetReader(root)
    assert r.num_episodes == 2 and r.episodes[1]["notes"] == "second" and r.episodes[1]["length"] == 2
    assert r.episode_frames(1, decode_images=False)["observation.state"][:, 0].tolist() == [1.0, 2.0]
