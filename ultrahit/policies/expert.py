"""Privileged expert: scans like an experienced sonographer, from the ground truth.

It sees the subject's vessel geometry and the probe pose (never the image) and follows the
paper's two stages:

- **Stage 1** (transverse): advance ``forward`` along the CCA while keeping it centred
  (``right``/``left``), the image plane across the vessel (``yaw±``), the beam perpendicular to
  the skin (``roll±``/``pitch±``) and the contact force in a comfortable band (``down``/``up``);
  stop when the bifurcation is on screen.
- **Stage 2**: rotate ``yaw+`` toward the longitudinal view, then correct position and tilt
  for the subject's ICA course until the ICA longitudinal view is reached, then stop. Aligned
  but with a shallow ICA pressed out of focus (tissue compresses under the probe), it eases
  the pressure (``up``); with a deep one it presses (``down``), within the force band.

It takes the routine action (Forward / +Yaw) whenever that keeps the scan on track and
corrects only when an error leaves its tolerance, so the routine/corrective labels mean what
the paper's Corrective Gate learns. Human-like variability: noisy error estimates, occasional
hesitation (a pause in the form of a small needless correction) and overshoot (one extra
correction step), each of which it then corrects.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..anatomy import Anatomy, transverse_view
from ..env.scan_env import pose_error
from ..env.scoring import stage_reached
from ..robot.actions import STOP
from .base import Decision
from .rule_based import OPPOSITE, ROUTINE

MM = 1e-3


@dataclass
class ExpertConfig:
    """Tolerances (mm, degrees, newtons) and variability of the expert."""

    force_band_n: tuple[float, float] = (2.0, 6.5)
    s1_lateral_tol_mm: float = 3.0  # CCA centre off the image centre line
    s1_yaw_tol_deg: float = 7.0  # image plane vs perpendicular to the CCA
    s1_tilt_tol_deg: float = 7.0  # beam vs skin normal
    s2_offplane_tol_mm: float = 0.8  # ICA out of the image plane
    s2_inplane_tol_mm: float = 4.0  # ICA segment off the image centre, along the plane
    s2_tilt_tol_deg: float = 4.0
    s2_yaw_tol_deg: float = 3.0
    s2_rotate_first_deg: float = 25.0  # while further than this from the target yaw, just rotate
    stage2_stop: float = 0.7  # ICA-longitudinal score that ends a reached stage 2 (margin over 0.6)
    noise: float = 0.10  # relative noise on error estimates
    p_hesitate: float = 0.03  # chance per step of a needless small correction
    p_overshoot: float = 0.15  # chance that a correction is repeated once too often
    max_stage2_steps: int = 150
    seed: int = 0

    @classmethod
    def labelling(cls, **overrides: Any) -> "ExpertConfig":
        """The deterministic labelling mode DAgger asks at states the learned policy visited:
        exact error estimates, no hesitation, no overshoot, so a label depends only on the
        state (the same state always gets the same action) and carries no follow-up plan."""
        return cls(**{"noise": 0.0, "p_hesitate": 0.0, "p_overshoot": 0.0, **overrides})


def _argmax_abs(errs: dict[str, float]) -> tuple[str, float]:
    k = max(errs, key=lambda n: abs(errs[n]))
    return k, errs[k]


class Expert:
    """Ground-truth expert policy; needs ``context['anatomy']`` at reset."""

    name = "expert"
    description = "Privileged expert (ground truth): sonographer-like two-stage scan"
    privileged = True

    def __init__(self, config: ExpertConfig | None = None, **kwargs: Any):
        self.config = config or ExpertConfig(**kwargs)
        self.rng = np.random.default_rng(self.config.seed)
        self.anat: Anatomy | None = None

    def reset(self, context: dict[str, Any] | None = None) -> None:
        if not context or "anatomy" not in context:
            raise ValueError("the expert is privileged: reset(context) needs context['anatomy']")
        self.anat = context["anatomy"]
        seed = context.get("seed", 0)
        self.rng = np.random.default_rng([self.config.seed, int(seed)])
        self._pending: list[str] = []
        self._stage = 1
        self._stage_steps = 0
        from ..env.scoring import ViewScoring, ica_target_view, score_view
        self._scoring = context.get("scoring") or ViewScoring()  # the environment's thresholds
        self._t2 = ica_target_view(self.anat, self._scoring)
        # Stop on a view nearly as good as the best reachable one (never below success).
        best = score_view(self.anat, self._t2, self._scoring).stage2
        self._stop2 = max(0.62, min(self.config.stage2_stop, best - 0.05))

    # --- helpers -------------------------------------------------------------------------
    def _noisy(self, v: float) -> float:
        return v * (1.0 + self.config.noise * self.rng.standard_normal())

    def _force_fix(self, force: float) -> str | None:
        lo, hi = self.config.force_band_n
        if force < lo:
            return "down"
        if force > hi:
            return "up"
        return None

    def _stage1_errors(self, T: np.ndarray) -> dict[str, float]:
        """Errors to the transverse view of the CCA point under the current image plane."""
        cca = self.anat.vessels["CCA"]
        local = (cca.centerline - T[:3, 3]) @ T[:3, :3]
        i = int(np.argmin(np.abs(local[:, 0]) + 10.0 * (local[:, 2] < 0)))
        ahead = min(cca.length, cca.s[i] + 0.002)
        Tref = transverse_view(self.anat, cca.point_at(ahead))
        e = pose_error(T, Tref)
        # Lateral offset of the vessel in the image, not of the reference pose (the beam may
        # be tilted): a sonographer centres what they see.
        return {"lateral_mm": float(local[i, 1] / MM), "yaw_deg": e[5], "roll_deg": e[3], "pitch_deg": e[4],
                "past_bif_mm": float(-(np.dot(T[:3, 0], self.anat.bifurcation - T[:3, 3]))
                                     - self.anat.lumen_separation()) / MM}

    def _pressure_for_focus(self, T: np.ndarray, score: float, force: float) -> str | None:
        """"up"/"down" when easing or adding ~1 mm of indentation would raise the view score
        clearly (the vessel's depth in the image follows the compression), within the force
        band with a margin of one step (~0.7 N); else None."""
        from ..env.scoring import score_view
        lo, hi = self.config.force_band_n
        for action, sign, allowed in (("up", -1.0, force > lo + 0.7), ("down", 1.0, force < hi - 0.7)):
            if not allowed:
                continue
            Tm = T.copy()
            Tm[:3, 3] += sign * MM * T[:3, 2]  # the beam axis points into the patient
            if score_view(self.anat, Tm, self._scoring).stage2 > score + 0.05:
                return action
        return None

    # --- policy --------------------------------------------------------------------------
    def act(self, obs: dict[str, Any], info: dict[str, Any] | None = None) -> Decision:
        if info is None:
            raise ValueError("the expert is privileged: act() needs the simulator's info")
        stage = int(obs["stage"])
        if stage != self._stage:
            self._stage, self._stage_steps, self._pending = stage, 0, []
        self._stage_steps += 1
        if self._pending:
            a = self._pending.pop(0)
            return Decision(a, gate=int(a != ROUTINE[stage]), note="follow-up")
        fix = self._force_fix(float(info["contact_force_n"]))
        if fix is not None:
            return Decision(fix, gate=1, note="force")
        T = info["T_patient_probe"]
        if stage == 1:
            return self._act_stage1(T, info)
        return self._act_stage2(T, info)

    def _maybe_vary(self, action: str, stage: int) -> Decision:
        """Corrective action with human-like overshoot; rare hesitations on routine steps."""
        c = self.config
        if action == ROUTINE[stage]:
            if self.rng.random() < c.p_hesitate:
                a = str(self.rng.choice(["left", "right", "roll+", "roll-"] if stage == 1 else ["forward", "back"]))
                self._pending = [OPPOSITE[a]]
                return Decision(a, gate=1, note="hesitation")
            return Decision(action, gate=0)
        if self.rng.random() < c.p_overshoot:
            self._pending = [action, OPPOSITE[action]] if self.rng.random() < 0.5 else [action]
            return Decision(action, gate=1, note="overshoot")
        return Decision(action, gate=1, note="correction")

    def _act_stage1(self, T: np.ndarray, info: dict[str, Any]) -> Decision:
        c = self.config
        if stage_reached(info, 1):
            return Decision(STOP, gate=0, note="bifurcation on screen")
        e = self._stage1_errors(T)
        if e["past_bif_mm"] > 5.0:  # overshot the divider (scoring window ends at +6 mm)
            return self._maybe_vary("back", 1)
        norm = {
            "lateral": self._noisy(e["lateral_mm"]) / c.s1_lateral_tol_mm,
            "yaw": self._noisy(e["yaw_deg"]) / c.s1_yaw_tol_deg,
            "roll": self._noisy(e["roll_deg"]) / c.s1_tilt_tol_deg,
            "pitch": self._noisy(e["pitch_deg"]) / c.s1_tilt_tol_deg,
        }
        k, v = _argmax_abs(norm)
        if abs(v) <= 1.0:
            return self._maybe_vary("forward", 1)
        action = {"lateral": ("right", "left"), "yaw": ("yaw+", "yaw-"), "roll": ("roll+", "roll-"),
                  "pitch": ("pitch+", "pitch-")}[k][0 if v > 0 else 1]
        return self._maybe_vary(action, 1)

    def _act_stage2(self, T: np.ndarray, info: dict[str, Any]) -> Decision:
        c = self.config
        score = info["scores"]["stage2"]
        if stage_reached(info, 2) and (score >= self._stop2 or self._stage_steps > c.max_stage2_steps):
            return Decision(STOP, gate=0, note="ICA longitudinal view")
        e = pose_error(T, self._t2)
        yaw = self._noisy(e[5])
        if yaw > c.s2_rotate_first_deg:
            return self._maybe_vary("yaw+", 2)
        norm = {
            "x": self._noisy(e[0]) / c.s2_offplane_tol_mm,
            "y": self._noisy(e[1]) / c.s2_inplane_tol_mm,
            "roll": self._noisy(e[3]) / c.s2_tilt_tol_deg,
            "pitch": self._noisy(e[4]) / c.s2_tilt_tol_deg,
            "yaw": yaw / c.s2_yaw_tol_deg,
        }
        k, v = _argmax_abs(norm)
        if abs(v) <= 1.0:
            press = self._pressure_for_focus(T, score, float(info["contact_force_n"]))
            if press is not None:
                return Decision(press, gate=1, note="pressure for focus")
            # Everything within tolerance but the score is not there yet: tighten on the
            # largest remaining error (fine adjustment).
            k, v = _argmax_abs({n: x for n, x in norm.items()})
            if abs(v) < 0.25:
                return Decision(STOP, gate=0, note="aligned") if stage_reached(info, 2) else self._maybe_vary("yaw+" if yaw > 0 else "yaw-", 2)
        action = {"x": ("forward", "back"), "y": ("right", "left"), "roll": ("roll+", "roll-"),
                  "pitch": ("pitch+", "pitch-"), "yaw": ("yaw+", "yaw-")}[k][0 if v > 0 else 1]
        return self._maybe_vary(action, 2)
