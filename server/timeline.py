"""The decision timeline of a scan: one small record per decision, kept as the scan goes.

The simulation thread notes each decision as it executes it (:meth:`ScanTimeline.note`: a
dict of a dozen numbers appended to a list, and a reference to the frame it was taken on, so
nothing is computed on the 1 kHz tick path). Everything else reads it from other threads: the
REST API (``GET /api/scans/{scan_id}/timeline``, which the operator page's plot polls for the
decisions it has not seen), the viser panel's plot and the end-of-scan report
(:mod:`server.scan_report`), which also takes the frames for the CLI's report figure.

A record holds what the pages show of the decision (:func:`server.scan_run.decision_view`):
the stage, the action and whether it was the stage's routine one, the axis a motion moves on,
the Stop Model's P(stop) and its threshold, the Corrective Gate's P(corrective), and the notes
a learned policy flags (force guard, loop escape, revisit, settle). The view scores of the
frame (``scores``) come from the simulator's privileged ``info``: a real robot has none, so they
are ``None`` there and the pages label them *simulation only*, like the vessel labels.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ultrahit.core.actions import ROUTINE, STOP, get_action

#: A motion's axis as the pages colour it: translations along probe x / y / z, rotations
#: about them (roll / pitch / yaw). Probe frame: docs/ARCHITECTURE.md.
AXIS_NAMES = {("translate", 0): "x", ("translate", 1): "y", ("translate", 2): "z",
              ("rotate", 0): "roll", ("rotate", 1): "pitch", ("rotate", 2): "yaw"}
AXES = tuple(AXIS_NAMES.values())

#: The notes a learned policy flags in ``Decision.extras`` (policies.learned.policy), in the
#: order the plots stack their markers.
NOTE_FLAGS = ("force_guard", "loop_escape", "revisit", "settle")

#: What in a record the simulator alone knows (``GET .../timeline`` says so).
SIMULATION_ONLY = ("scores",)


def action_axis(action: str) -> str | None:
    """``"x"`` .. ``"yaw"`` for a motion, ``None`` for a stop or a name that is no action."""
    if action == STOP:
        return None
    try:
        a = get_action(action)
    except ValueError:
        return None
    return AXIS_NAMES[(a.kind, a.axis)]


def action_kind(action: str, stage: int) -> str:
    """``stop``, ``routine`` (the stage's routine action: Forward in stage 1, +Yaw in stage 2)
    or ``corrective`` (any other motion), as the paper counts corrections."""
    if action == STOP:
        return "stop"
    return "routine" if ROUTINE.get(stage) == action else "corrective"


def stop_thresholds(policy: Any) -> dict[str, float] | None:
    """The Stop Model's threshold per stage (``{"1": p, "2": p}``) for a policy that stops on
    one (the ``ultrahit`` hierarchy: ``LearnedPolicyConfig.stop_threshold`` / ``_s2``), else
    ``None`` (the end-to-end policy stops on its argmax; rule-based and expert policies have
    no Stop Model)."""
    if not callable(getattr(policy, "stop_threshold", None)):
        return None
    cfg = getattr(policy, "config", None)
    s1 = getattr(cfg, "stop_threshold", None)
    if s1 is None:
        return None
    s2 = getattr(cfg, "stop_threshold_s2", None)
    return {"1": float(s1), "2": float(s1 if s2 is None else s2)}


def gate_threshold(policy: Any) -> float | None:
    """The Corrective Gate's threshold of a gated learned policy (``None`` for others)."""
    if not callable(getattr(policy, "stop_threshold", None)):
        return None
    v = getattr(getattr(policy, "config", None), "gate_threshold", None)
    return None if v is None else float(v)


def _num(v: Any) -> float | None:
    return None if v is None else round(float(v), 4)


@dataclass
class ScanTimeline:
    """The decisions of one scan (see the module docstring).

    Written by the simulation thread only (:meth:`note`, :meth:`note_final`); read from any
    thread: records are never changed once appended, and a list slice is atomic in CPython.
    """

    scan_id: str
    policy: str
    stop_threshold: dict[str, float] | None = None
    gate_threshold: float | None = None
    entries: list[dict[str, Any]] = field(default_factory=list)
    #: The frame each decision was taken on, by decision index (= the index of its
    #: observation in ``ScanEnv.trace``: the reset frame, then one per completed decision);
    #: the end-of-scan report takes them and :meth:`release_frames` lets them go.
    frames: dict[int, np.ndarray] = field(default_factory=dict)

    def note(self, view: dict[str, Any], obs: dict[str, Any] | None, info: dict[str, Any] | None) -> None:
        """Record one decision (simulation thread, as it executes it): ``view`` is its
        :func:`~server.scan_run.decision_view`, ``obs`` / ``info`` the observation it was
        taken on (``info`` only in simulation: the view scores)."""
        i = len(self.entries)
        stage = int(view.get("stage") or (obs or {}).get("stage") or 1)
        action = str(view.get("action"))
        extras = view.get("extras") or {}
        scores = (info or {}).get("scores")
        thr = self.stop_threshold.get(str(stage)) if self.stop_threshold else None
        self.entries.append({
            "i": i, "t": None if obs is None else round(float(obs.get("time", 0.0)), 3), "stage": stage,
            "action": action, "kind": action_kind(action, stage), "axis": action_axis(action),
            "gate": view.get("gate"), "stop_prob": _num(view.get("stop_prob")),
            "stop_threshold": thr, "gate_prob": _num(view.get("gate_prob")), "note": view.get("note") or "",
            "notes": [f for f in NOTE_FLAGS if extras.get(f)],
            "scores": None if scores is None else {k: _num(v) for k, v in scores.items()},
        })
        if obs is not None and obs.get("image") is not None:
            self.frames[i] = obs["image"]

    def note_final(self, obs: dict[str, Any] | None, index: int) -> None:
        """The frame the scan ended on, at its observation's index (simulation thread)."""
        if obs is not None and obs.get("image") is not None and index >= 0 and index not in self.frames:
            self.frames[index] = obs["image"]

    def release_frames(self) -> None:
        """Let the frames go (the report has drawn them): a day of scans keeps no images."""
        self.frames = {}

    def __len__(self) -> int:
        return len(self.entries)

    def public(self, since: int = 0) -> dict[str, Any]:
        """The JSON of ``GET /api/scans/{scan_id}/timeline``: the decisions from index
        ``since`` on (a client that has the first ``since`` asks only for the rest)."""
        rows = self.entries[max(0, int(since)):]
        return {"scan_id": self.scan_id, "policy": self.policy, "count": len(self.entries), "since": int(since),
                "learned": any(r["stop_prob"] is not None for r in self.entries),
                "stop_threshold": self.stop_threshold, "gate_threshold": self.gate_threshold,
                "simulation_only": list(SIMULATION_ONLY), "axes": list(AXES), "note_flags": list(NOTE_FLAGS),
                "decisions": rows}
