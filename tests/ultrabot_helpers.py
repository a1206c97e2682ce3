"""An UltraBot training CSV with its images, shared by the dataset and the CLI tests."""
import csv

import cv2
import numpy as np

from ultrahit.data.ultrabot_csv import CSV_COLUMNS


def write_csv(folder, rows):
    """rows: (subfolder, key, stage, supervise, d-value). Writes 256x256 PNGs and meta.csv."""
    rng = np.random.default_rng(0)
    images = []
    with open(folder / "meta.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for n, (sub, key, stage, sup, d) in enumerate(rows):
            (folder / sub).mkdir(parents=True, exist_ok=True)
            img = rng.integers(0, 256, (256, 256), dtype=np.uint8)
            cv2.imwrite(str(folder / sub / f"{n:04d}.png"), img)
            images.append(img)
            w.writerow([f"{sub}/{n:04d}.png", key, stage, sup, *[d + k / 10 for k in range(6)]])
    return folder / "meta.csv", images


ROWS = [
    ("traj_a", "i", 1, 1, 0.5), ("traj_a", "i", 1, 1, 0.25), ("traj_a", "l", 1, 0, 0.0), ("traj_a", "x", 1, 1, 0.0),
    ("traj_a", "9", 2, 1, 1.5), ("traj_a", "7", 2, 1, 1.0), ("traj_a", "x", 2, 1, 0.0),   # two-stage episode
    ("traj_b", "i", 1, 1, 2.0), ("traj_b", "x", 1, 1, 0.0),                               # new folder
    ("traj_b", "k", 1, 1, 3.0), ("traj_b", "i", 1, 1, 3.5),                               # after a stop: new episode
]
