#!/usr/bin/env python
"""Check that a dataset written by ``ultrahit.data`` loads with LeRobot's own ``LeRobotDataset``.

lerobot is NOT a dependency of this project: run this in a side virtual environment, e.g.::

    python3 -m venv /tmp/lerobot-venv
    /tmp/lerobot-venv/bin/pip install "lerobot==0.4.*"

    # 1. make a small synthetic dataset with the project's interpreter
    .venv/bin/python scripts/check_lerobot_compat.py --make /tmp/uh-compat
    # 2. load it with LeRobot (the side venv also finds ultrahit.data through this repo,
    #    which lets it compare every value with ultrahit's own reader)
    /tmp/lerobot-venv/bin/python scripts/check_lerobot_compat.py /tmp/uh-compat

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
    return 1 if failures else 0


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
