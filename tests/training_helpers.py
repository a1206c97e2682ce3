"""A small synthetic expert dataset for the learning-stack tests (no simulation: seconds to write).

Frames are 64x64 with a bright blob whose position encodes the gate label and a stripe whose
brightness encodes the view score, so a tiny model can learn something; subjects are split
train / val as a population would be.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ultrahit.data import NO_ACTION, DatasetWriter, EpisodeMeta, ultrasound_schema

#: ``ultrahit train`` settings that make a ``--preset state`` run of every family take seconds.
TINY_HEADS = ["--set", "stop.epochs=1", "--set", "heads.epochs=1", "--set", "architecture.d_image=32",
              "--set", "architecture.d_action=32", "--set", "architecture.d_action_embed=16",
              "--set", "architecture.n_layers=1", "--set", "architecture.n_heads=4",
              "--set", "architecture.mlp_ratio=2"]


def synthetic_dataset(root: Path, size: int = 64, episodes: dict[str, int] | None = None,
                      frames_per_stage: int = 12, seed: int = 0, drop: tuple[str, ...] = ()) -> Path:
    """Write a dataset with both stages, one stop frame per stage, train and val subjects."""
    rng = np.random.default_rng(seed)
    schema = ultrasound_schema(size, size)
    if drop:
        from ultrahit.data import DatasetSchema
        schema = DatasetSchema({k: v for k, v in schema.features.items() if k not in drop})
    episodes = episodes or {"train": 4, "val": 2}
    with DatasetWriter(root, schema, fps=1.5) as w:
        n = 0
        for split, count in episodes.items():
            for e in range(count):
                w.start_episode(EpisodeMeta(split=split, subject_id=f"{split}-S{e // 2}"))
                for stage in (1, 2):
                    routine = 0 if stage == 1 else 10
                    for t in range(frames_per_stage):
                        last = t == frames_per_stage - 1
                        gate = int(not last and rng.random() < 0.35)
                        action = NO_ACTION if last else (int(rng.choice([2, 3, 4, 5])) if gate else routine)
                        img = rng.integers(0, 40, (size, size, 1)).astype(np.uint8)
                        c = size // 4 if gate else 3 * size // 4
                        img[c - 4:c + 4, c - 4:c + 4] = 220
                        score = t / (frames_per_stage - 1)
                        img[:, :3] = int(255 * score)
                        frame = {"observation.images.ultrasound": img,
                                 "observation.state": np.zeros(13, np.float32), "action": action,
                                 "label.stage": stage, "label.gate": gate, "label.stop": int(last),
                                 "label.distances": np.full(6, float(frames_per_stage - t), np.float32),
                                 "label.view_scores": np.array([score if stage == 1 else 0, score if stage == 2 else 0],
                                                               np.float32)}
                        w.add_frame({k: v for k, v in frame.items() if k not in drop})
                        n += 1
                w.save_episode(success=True)
    return root


def sim_size_dataset(root: Path, size: int = 256, episodes: dict[str, int] | None = None,
                     frames_per_stage: int = 7, seed: int = 0, expert_state: bool = False) -> Path:
    """Two-stage expert-like episodes at the environment's image size (256 px), so the run
    fits the simulator's frames; a blob marks corrective frames, a stripe the view score.
    ``expert_state``: also ``label.expert_state``, whose lateral error marks corrective frames
    and whose stop tests mark the stop frames (what a model on the expert's state can learn)."""
    from ultrahit.data.schema import EXPERT_STATE_NAMES, with_expert_state
    rng = np.random.default_rng(seed)
    schema = ultrasound_schema(size, size)
    if expert_state:
        schema = with_expert_state(schema)
    col = {n: i for i, n in enumerate(EXPERT_STATE_NAMES)}
    with DatasetWriter(root, schema, fps=1.5) as w:
        for split, count in (episodes or {"train": 4, "val": 2}).items():
            for e in range(count):
                w.start_episode(EpisodeMeta(split=split, subject_id=f"{split}-S{e // 2}"))
                for stage in (1, 2):
                    for t in range(frames_per_stage):
                        last = t == frames_per_stage - 1
                        gate = int(not last and rng.random() < 0.4)
                        action = NO_ACTION if last else (int(rng.choice([2, 3, 6, 9])) if gate else (0, 10)[stage - 1])
                        img = rng.integers(0, 40, (size, size, 1)).astype(np.uint8)
                        c = size // 4 if gate else 3 * size // 4
                        img[c - 16:c + 16, c - 16:c + 16] = 220
                        score = t / (frames_per_stage - 1)
                        img[:, :12] = int(255 * score)
                        frame = {
                            "observation.images.ultrasound": img, "observation.state": np.zeros(13, np.float32),
                            "action": action, "label.stage": stage, "label.gate": gate, "label.stop": int(last),
                            "label.distances": np.full(6, float(frames_per_stage - t), np.float32),
                            "label.view_scores": np.array([score * (stage == 1), score * (stage == 2)], np.float32),
                        }
                        if expert_state:
                            st = rng.normal(0, 0.5, len(EXPERT_STATE_NAMES)).astype(np.float32)
                            st[col["force_n"]], st[col["stage_steps"]] = 4.0, t + 1
                            st[col["s1_lateral_mm"]] = 9.0 if gate else 0.5
                            st[col["s1_reached"]] = float(last and stage == 1)
                            st[col["s2_reached"]] = float(last and stage == 2)
                            st[col["s2_score"]], st[col["s2_stop_score"]] = score, 0.7
                            if stage == 1:
                                st[col["s2_score_up"]] = st[col["s2_score_down"]] = np.nan
                            frame["label.expert_state"] = st
                        w.add_frame(frame)
                w.save_episode(success=True)
    return root
