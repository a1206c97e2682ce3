#!/usr/bin/env python
"""Check that a dataset written by ``ultrahit.data`` loads with LeRobot's own ``LeRobotDataset``.

lerobot is NOT a dependency of this project: run this in a side virtual environment, e.g.::

    python3 -m venv ../venv-lerobot        # any folder outside the repository
    ../venv-lerobot/bin/pip install "lerobot==0.4.*"

    # 1. make a small synthetic dataset with the project's interpreter
    .venv/bin/python scripts/check_lerobot_compat.py --make outputs/uh-compat
    # 2. load it with LeRobot (the side venv also finds ultrahit.data through this repo,
    #    which lets it compare every value with ultrahit's own reader)
    ../venv-lerobot/bin/python scripts/check_lerobot_compat.py outputs/uh-compat

With both packages importable, ``--make`` followed by the check runs in one call. Exit status
0 means LeRobot loaded the dataset and every compared value matched.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def make_dataset(root: Path, episodes: int = 5, frames: int = 12, fps: float = 1.5) -> None:
    """A small dataset of the default ultrasound schema (random images, two stages).

    Small file limits make it span several data files, chunk folders and episodes files.
    """
    import numpy as np

    from ultrahit.data import DEFAULT_SCHEMA, DatasetWriter, EpisodeMeta, WriterConfig

    rng = np.random.default_rng(0)
    cfg = WriterConfig(data_files_size_in_mb=1.0, chunks_size=2, episodes_per_meta_file=2)
    with DatasetWriter(root, DEFAULT_SCHEMA, fps=fps, config=cfg) as w:
        for ep in range(episodes):
            w.start_episode(EpisodeMeta(subject_id=f"subject-{ep:03d}", split="val" if ep == episodes - 1 else "train"))
            for i in range(frames):
                stage = 1 if i < frames // 2 else 2
                w.add_frame({
                    "observation.images.ultrasound": rng.integers(0, 256, (256, 256, 1), dtype=np.uint8),
                    "observation.state": rng.normal(size=13).astype(np.float32),
                    "action": int(rng.integers(0, 12)),
                    "label.stage": stage,
                    "label.gate": int(rng.integers(0, 2)),
                    "label.stop": int(i == frames // 2 - 1 or i == frames - 1),
                    "label.distances": rng.normal(size=6).astype(np.float32),
                    "label.view_scores": rng.random(2).astype(np.float32),
                })
            w.save_episode(success=True)
    print(f"made {episodes} episodes x {frames} frames at {root}")


def check(root: Path) -> int:
    """Load ``root`` with LeRobotDataset, print what it sees, compare with ultrahit's reader."""
    os.environ.setdefault("HF_HOME", tempfile.mkdtemp(prefix="hf-home-"))  # keep HF caches out of ~
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import lerobot
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/ultrahit-compat", root=root)
    print(f"lerobot {getattr(lerobot, '__version__', '?')}: LeRobotDataset loaded {root}")
    print(f"  num_frames={ds.num_frames} num_episodes={ds.num_episodes} fps={ds.fps}")
    item = ds[len(ds) // 2]
    for k, v in item.items():
        desc = f"{tuple(v.shape)} {v.dtype}" if hasattr(v, "shape") else repr(v)
        print(f"  {k}: {desc}")
    fps = ds.fps
    cams = ds.meta.camera_keys
    dts = {cams[0]: [-4 / fps, -3 / fps, -2 / fps, -1 / fps, 0.0], "action": [-4 / fps, -3 / fps, -2 / fps, -1 / fps]}
    ds_hist = LeRobotDataset("local/ultrahit-compat", root=root, delta_timestamps=dts)
    first = ds_hist[0]
    print(f"  with delta_timestamps: {cams[0]} {tuple(first[cams[0]].shape)}, "
          f"is_pad {first[cams[0] + '_is_pad'].tolist()}")

    failures = 0
    try:
        from ultrahit.data import DatasetReader
    except ImportError as e:
        print(f"  (ultrahit.data not importable here, values not compared: {e})")
        return 0
    ours = DatasetReader(root)
    if (ours.num_frames, ours.num_episodes) != (ds.num_frames, ds.num_episodes):
        print(f"  MISMATCH counts: ultrahit {ours.num_frames}/{ours.num_episodes}")
        failures += 1
    for pos in range(len(ds)):
        theirs, mine = ds[pos], ours.frame(pos)
        for key in ours.schema.image_keys:
            img = (theirs[key].numpy() * 255.0).round().astype(np.uint8)
            if not np.array_equal(img.transpose(1, 2, 0), mine[key]):
                print(f"  MISMATCH image {key} at {pos}")
                failures += 1
        for key, ft in ours.schema.all_features().items():
            if ft.is_image:
                continue
            if not np.allclose(np.asarray(theirs[key].numpy()), np.asarray(mine[key]), equal_nan=True):
                print(f"  MISMATCH {key} at {pos}: {theirs[key]} vs {mine[key]}")
                failures += 1
        if theirs["task"] != mine["task"]:
            print(f"  MISMATCH task at {pos}")
            failures += 1
    sub = LeRobotDataset("local/ultrahit-compat", root=root, episodes=[ours.episode_indices[-1]])
    if sub.num_frames != ours.episodes[-1]["length"] or int(sub[0]["index"]) != ours.episodes[-1]["dataset_from_index"]:
        print(f"  MISMATCH episode subset: {sub.num_frames} frames")
        failures += 1
    files = sorted(p.relative_to(root).as_posix() for p in root.glob("*/**/*.parquet") if ".ultrahit" not in p.parts)
    print(f"  parquet files: {', '.join(files)}")
    print(f"  all {len(ds)} frames compared with ultrahit.data.DatasetReader:",
          "OK" if not failures else f"{failures} mismatches")
    failures += check_tools(root, ours)
    return 1 if failures else 0


def _same_frames(a, b, pos_a: int, pos_b: int, keys) -> bool:
    """Frame ``pos_a`` of ultrahit reader ``a`` equals frame ``pos_b`` of reader ``b``."""
    import numpy as np
    fa, fb = a.frame(pos_a), b.frame(pos_b)
    return all(np.array_equal(np.asarray(fa[k]), np.asarray(fb[k])) for k in keys)


def check_tools(root: Path, ours) -> int:
    """LeRobot's editing tools on the dataset: each result is checked with LeRobot and with
    ultrahit's reader (frames compared value for value, images pixel for pixel). Returns the
    number of failed tools."""
    import shutil
    import traceback

    import numpy as np
    from lerobot.datasets import dataset_tools as tools
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, MultiLeRobotDataset
    from PIL import Image

    from ultrahit.data import DatasetReader

    work = Path(tempfile.mkdtemp(prefix="uh-lerobot-tools-"))
    ds = LeRobotDataset("local/ultrahit-compat", root=root)
    n_ep, n_fr = ours.num_episodes, ours.num_frames
    keys = [k for k in ours.schema.all_features() if k not in ("episode_index", "index")]
    cam = ours.schema.image_keys[0]

    def multi() -> str:
        for name in ("a", "b"):
            shutil.copytree(root, work / "multi" / "local" / name)
        m = MultiLeRobotDataset(["local/a", "local/b"], root=work / "multi")
        assert len(m) == 2 * n_fr, len(m)
        assert tuple(np.shape(m.stats[cam]["mean"])) == (3, 1, 1)
        img = (m[n_fr][cam].numpy() * 255).round().astype(np.uint8).transpose(1, 2, 0)
        assert np.array_equal(img, ours.frame(0)[cam])
        return f"{len(m)} frames from 2 datasets"

    def delete() -> str:
        out = tools.delete_episodes(ds, [0], output_dir=work / "deleted", repo_id="local/deleted")
        r = DatasetReader(work / "deleted")
        assert out.num_episodes == r.num_episodes == n_ep - 1
        first_kept = ours.episodes[1]["dataset_from_index"]
        assert all(_same_frames(r, ours, i, first_kept + i, keys) for i in range(r.num_frames))
        return f"{r.num_episodes} episodes left, all frames equal"

    def split() -> str:
        k = max(1, n_ep // 2)
        parts = tools.split_dataset(ds, {"a": list(range(k)), "b": list(range(k, n_ep))}, output_dir=work / "split")
        readers = {k: DatasetReader(work / "split" / k) for k in parts}
        assert sum(r.num_episodes for r in readers.values()) == n_ep
        assert sum(r.num_frames for r in readers.values()) == n_fr
        b = readers["b"]
        start = n_fr - b.num_frames
        assert all(_same_frames(b, ours, i, start + i, keys) for i in range(b.num_frames))
        return ", ".join(f"{k}: {r.num_episodes} episodes" for k, r in readers.items())

    def merge() -> str:
        shutil.copytree(root, work / "copy")
        other = LeRobotDataset("local/copy", root=work / "copy")
        out = tools.merge_datasets([ds, other], output_repo_id="local/merged", output_dir=work / "merged")
        r = DatasetReader(work / "merged")
        assert out.num_episodes == r.num_episodes == 2 * n_ep and r.num_frames == 2 * n_fr
        assert all(_same_frames(r, ours, n_fr + i, i, keys) for i in range(0, n_fr, 7))
        return f"{r.num_episodes} episodes"

    def add_frame() -> str:
        # LeRobot's recording path: reopen the dataset, add_frame x3, save_episode, finalize.
        # LeRobot 0.4.4's image writer takes a one-channel frame as a PIL image (mode "L");
        # a numpy array must have 3 channels there. Either way the PNG it writes is lossless.
        shutil.copytree(root, work / "added")
        d = LeRobotDataset("local/added", root=work / "added")
        rng = np.random.default_rng(5)
        images = []
        for i in range(3):
            frame = {}
            for k, ft in d.features.items():
                if k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
                    continue
                if ft["dtype"] == "image":
                    images.append(rng.integers(0, 256, tuple(ft["shape"][:2]), dtype=np.uint8))
                    frame[k] = Image.fromarray(images[-1], mode="L")
                else:
                    frame[k] = np.full(tuple(ft["shape"]), i % 2, dtype=ft["dtype"])
            frame["task"] = ours.frame(0)["task"]
            d.add_frame(frame)
        d.save_episode()
        d.finalize()
        again = LeRobotDataset("local/added", root=work / "added")
        r = DatasetReader(work / "added")
        assert again.num_episodes == r.num_episodes == n_ep + 1 and r.num_frames == n_fr + 3
        for i in range(3):
            assert np.array_equal(r.frame(n_fr + i)[cam][:, :, 0], images[i])
            theirs = (again[n_fr + i][cam].numpy() * 255).round().astype(np.uint8)[0]
            assert np.array_equal(theirs, images[i])
        assert all(_same_frames(r, ours, i, i, keys) for i in range(n_fr))
        return f"episode {n_ep} added (3 frames), read back losslessly by both"

    failures = 0
    for name, fn in (("MultiLeRobotDataset", multi), ("delete_episodes", delete), ("split_dataset", split),
                     ("merge_datasets", merge), ("add_frame/save_episode", add_frame)):
        try:
            print(f"  tool {name}: OK ({fn()})")
        except Exception as e:  # report every tool, then fail
            failures += 1
            print(f"  tool {name}: FAILED {type(e).__name__}: {e}")
            traceback.print_exc()
    shutil.rmtree(work, ignore_errors=True)
    return failures


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", nargs="?", type=Path, help="dataset root (default: a new temp dataset)")
    p.add_argument("--make", type=Path, metavar="ROOT", help="create a small synthetic dataset at ROOT first")
    args = p.parse_args()
    root = args.make or args.dataset
    if args.make is not None or root is None:
        root = root or Path(tempfile.mkdtemp(prefix="uh-compat-")) / "ds"
        make_dataset(root)
    try:
        import lerobot  # noqa: F401
    except ImportError:
        print("lerobot is not importable in this interpreter; run this script with the side venv's python")
        return 0 if args.make is not None else 2
    return check(root)


if __name__ == "__main__":
    sys.exit(main())
