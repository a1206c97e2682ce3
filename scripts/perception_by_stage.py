"""How well a composed run's perception estimates each state feature on the frames of each stage.

``ultrahit pretrain`` trains each stage's targets on that stage's frames only, while heads
trained on the exact state read every feature on every frame. This measures, on a dataset with
``label.expert_state`` (its val frames and every ``--every``-th train episode), the R² and RMSE
of the run's estimate of every feature separately on stage-1 and stage-2 frames: what the heads
are fed in each stage (``stage_features`` runs never see the other stage's columns). Prints a
Markdown table and writes it with the figures as JSON.

    python scripts/perception_by_stage.py models/ultrahit-cpu --data runs/scale --out by-stage.json
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ultrahit.core.atomic import atomic_write_json  # noqa: E402
from ultrahit.data.schema import EXPERT_STATE_FEATURES  # noqa: E402


def measure(run: Path, data: Path, every: int = 10, threads: int = 1, batch: int = 512) -> dict[str, Any]:
    """``{feature: {stage: {"r2", "rmse", "std", "n"}}}`` of the run's perception on ``data``."""
    import torch

    from ultrahit.policies.learned.run import load_perception
    from ultrahit.training import FrameTable
    torch.set_num_threads(threads)
    perception = load_perception(run, torch.device("cpu"), torch.float32)
    if perception is None:
        raise ValueError(f"{run} has no perception/pretrained_model: give a composed run (`ultrahit compose`)")
    pick = lambda r: r["split"] == "val" or (r["split"] == "train" and r["episode_index"] % every == 0)  # noqa: E731
    images = FrameTable.load(data, perception.img_size, decode_episode=pick)
    state = FrameTable.load(data, 8, inputs="expert_state")
    rows = np.zeros(len(state.frames), dtype=bool)
    for r in state.reader.all_episode_rows:
        if pick(r):
            rows[r["dataset_from_index"]:r["dataset_to_index"]] = True
    idx = np.flatnonzero(rows)
    exact = state.frames[idx]
    est = np.concatenate([perception.batch_features(images.tensor(idx[lo:lo + batch]), exact[lo:lo + batch])
                          for lo in range(0, len(idx), batch)])
    stage = state.stage[idx]
    out: dict[str, Any] = {"run": str(run), "data": str(data), "frames": int(len(idx)), "features": {}}
    for j, name in enumerate(EXPERT_STATE_FEATURES):
        per: dict[str, Any] = {}
        for s in (1, 2):
            m = stage == s
            y, e = exact[m, j].astype(np.float64), est[m, j].astype(np.float64)
            mse, var = float(((e - y) ** 2).mean()) if m.any() else 0.0, float(y.var()) if m.any() else 0.0
            per[str(s)] = {"n": int(m.sum()), "std": round(var ** 0.5, 4), "rmse": round(mse ** 0.5, 4),
                           "r2": round(1 - mse / var, 4) if var > 1e-8 else None}
        out["features"][name] = per
    return out


def table(res: dict[str, Any]) -> str:
    """The figures as Markdown: R² (RMSE / the feature's spread) per stage."""
    lines = ["| feature | stage-1 frames: R² (RMSE / std) | stage-2 frames: R² (RMSE / std) |", "|---|---|---|"]
    for name, per in res["features"].items():
        cells = []
        for s in ("1", "2"):
            c = per[s]
            cells.append("constant" if c["r2"] is None else f"{c['r2']:.3f} ({c['rmse']:.2f} / {c['std']:.2f})")
        lines.append(f"| {name} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a composed run folder (heads + perception/)")
    ap.add_argument("--data", type=Path, required=True, help="a dataset with label.expert_state")
    ap.add_argument("--out", type=Path, required=True, help="the JSON to write")
    ap.add_argument("--every", type=int, default=10, help="use every N-th train episode (default 10) and all val")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    if a.every < 1:
        ap.error("--every must be a positive integer")
    if not (a.data / "meta" / "info.json").is_file():
        ap.error(f"--data {a.data} is not a dataset folder (no meta/info.json)")
    try:
        res = measure(a.run, a.data, a.every, a.threads)
    except ValueError as e:
        ap.error(str(e))
    atomic_write_json(a.out, res)
    print(f"{res['frames']} frames of {a.data}, perception of {a.run}\n")
    print(table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
