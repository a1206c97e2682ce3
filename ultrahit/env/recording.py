"""Turning scan steps into dataset frames: one place for the expert generator and the console.

A frame pairs the observation at a decision step with the decision taken on it: the motion
action (index 0..11) or a stop (``NO_ACTION`` with ``label.stop = 1``), its routine/corrective
flag (the Corrective Gate's target), the stage, UltraBot's d1..d6 to the stage's target pose
and the ground-truth view scores.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ..anatomy import Subject
from ..core.actions import ROUTINE, STOP, get_action
from ..core.decisions import Decision
from ..data import NO_ACTION, DatasetWriter, EpisodeMeta


def scan_frame(obs: dict[str, Any], info: dict[str, Any], decision: Decision | str) -> dict[str, Any]:
    """The dataset frame of one decision (schema ``ultrahit.data.DEFAULT_SCHEMA``)."""
    dec = decision if isinstance(decision, Decision) else Decision(str(decision))
    stage = int(obs["stage"])
    if obs.get("image") is None:
        raise ValueError("cannot record a frame without an image (EnvConfig.render is False)")
    stop = dec.action == STOP
    if stop:
        action, gate = NO_ACTION, 0
    else:
        a = get_action(dec.action)
        action = a.index
        gate = dec.gate if dec.gate is not None else int(a.name != ROUTINE[stage])
    state = np.concatenate([obs["pose"], obs["force_torque"]]).astype(np.float32)
    return {
        "observation.images.ultrasound": obs["image"][:, :, None],
        "observation.state": state,
        "action": np.array([action], dtype=np.int64),
        "label.stage": np.array([stage], dtype=np.int64),
        "label.gate": np.array([int(gate)], dtype=np.int64),
        "label.stop": np.array([int(stop)], dtype=np.int64),
        "label.distances": np.asarray(info["pose_error"][stage], dtype=np.float32),
        "label.view_scores": np.array([info["scores"]["stage1"], info["scores"]["stage2"]], dtype=np.float32),
    }
    # No explicit timestamp: the writer stamps frame_index / fps (LeRobot's convention), which
    # stays strictly increasing across a stop decision, which takes no scan time.


class EpisodeRecorder:
    """Records scan steps of one episode at a time into a ``DatasetWriter``."""

    def __init__(self, writer: DatasetWriter):
        self.writer = writer
        self.active = False
        self.frames = 0
        self._stage2_frame: int | None = None

    def start(self, subject: Subject, start_condition: str, motion_json: str = "[]", operator: str = "expert-sim",
              split: str = "train", notes: str = "") -> int:
        """Begin an episode; returns its index."""
        if self.active:
            raise RuntimeError("an episode is already being recorded: save or discard it first")
        meta = EpisodeMeta(subject_id=subject.subject_id, subject_json=subject.to_json(indent=None),
                           start_condition=start_condition, motion_json=motion_json, operator=operator,
                           split=split, notes=notes)
        ep = self.writer.start_episode(meta)
        self.active, self.frames, self._stage2_frame = True, 0, None
        return ep

    def record(self, obs: dict[str, Any], info: dict[str, Any], decision: Decision | str) -> None:
        if not self.active:
            raise RuntimeError("no episode is being recorded: call start() first")
        if int(obs["stage"]) == 2 and self._stage2_frame is None:
            self._stage2_frame = self.frames
        self.writer.add_frame(scan_frame(obs, info, decision))
        self.frames += 1

    def save(self, success: bool, notes: str | None = None) -> int:
        if not self.active:
            raise RuntimeError("no episode is being recorded")
        ep = self.writer.save_episode(success=bool(success), stage2_start_frame=self._stage2_frame, notes=notes)
        self.active = False
        return ep

    def discard(self) -> None:
        if self.active:
            self.writer.discard_episode()
        self.active = False
