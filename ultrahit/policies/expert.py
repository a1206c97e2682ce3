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

Its rule is :func:`.expert_rule.decide` over the named state variables that
:class:`.expert_rule.StateReader` reads off the simulator; every decision carries them in
``Decision.extras["expert_state"]`` (recorded as ``label.expert_state``), so its label can be
recomputed from a dataset alone. It takes the routine action (Forward / +Yaw) whenever that
keeps the scan on track and corrects only when an error leaves its tolerance, so the routine/corrective labels mean what
the paper's Corrective Gate learns. Human-like variability: noisy error estimates, occasional
hesitation (a pause in the form of a small needless correction) and overshoot (one extra
correction step), each of which it then corrects.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.actions import OPPOSITE, ROUTINE, STOP
from ..core.decisions import Decision
from .expert_rule import RuleConfig, StateReader, decide, state_from_vector, state_vector


@dataclass(frozen=True)
class ExpertConfig(RuleConfig):
    """The rule's tolerances (:class:`~.expert_rule.RuleConfig`) plus the demonstrating
    expert's stop target and human-like variability."""

    stage2_stop: float = 0.7  # ICA-longitudinal score that ends a reached stage 2 (margin over 0.6)
    noise: float = 0.10  # relative noise on error estimates
    p_hesitate: float = 0.03  # chance per step of a needless small correction
    p_overshoot: float = 0.15  # chance that a correction is repeated once too often
    seed: int = 0

    @classmethod
    def labelling(cls, **overrides: Any) -> "ExpertConfig":
        """The deterministic labelling mode DAgger asks at states the learned policy visited:
        exact error estimates, no hesitation, no overshoot, so a label depends only on the
        state (the same state always gets the same action) and carries no follow-up plan."""
        return cls(**{"noise": 0.0, "p_hesitate": 0.0, "p_overshoot": 0.0, **overrides})


class Expert:
    """Ground-truth expert policy; needs ``context['anatomy']`` at reset."""

    name = "expert"
    description = "Privileged expert (ground truth): sonographer-like two-stage scan"
    privileged = True

    def __init__(self, config: ExpertConfig | None = None, **kwargs: Any):
        self.config = config or ExpertConfig(**kwargs)
        self.rng = np.random.default_rng(self.config.seed)
        self.reader: StateReader | None = None

    def reset(self, context: dict[str, Any] | None = None) -> None:
        if not context or "anatomy" not in context:
            raise ValueError("the expert is privileged: reset(context) needs context['anatomy']")
        seed = context.get("seed", 0)
        self.rng = np.random.default_rng([self.config.seed, int(seed)])
        self._pending: list[str] = []
        self._stage = 1
        self._stage_steps = 0
        # The environment's thresholds, so the expert stops where the success test passes.
        self.reader = StateReader(context["anatomy"], context.get("scoring"), self.config.stage2_stop)

    def _noisy(self, v: float) -> float:
        return v * (1.0 + self.config.noise * self.rng.standard_normal())

    def act(self, obs: dict[str, Any], info: dict[str, Any] | None = None) -> Decision:
        if info is None:
            raise ValueError("the expert is privileged: act() needs the simulator's info")
        if self.reader is None:
            raise ValueError("the expert is privileged: call reset(context) with the anatomy before act()")
        stage = int(obs["stage"])
        if stage != self._stage:
            self._stage, self._stage_steps, self._pending = stage, 0, []
        self._stage_steps += 1
        # The rule decides on the variables exactly as they are stored (float32), so the label
        # recomputed from a dataset is the label given, to the last bit.
        vec = state_vector(self.reader.read(info, stage, self._stage_steps))
        extras = {"expert_state": vec}
        if self._pending:
            a = self._pending.pop(0)
            return Decision(a, gate=int(a != ROUTINE[stage]), note="follow-up", extras=extras)
        # (Noise is drawn even when it is zero, so every setting draws the same random stream.)
        choice = decide(state_from_vector(vec), stage, self.config, self._noisy)
        if not choice.varies:
            gate = 0 if choice.action == STOP else 1
            return Decision(choice.action, gate=gate, note=choice.note, extras=extras)
        dec = self._maybe_vary(choice.action, stage)
        dec.extras.update(extras)
        return dec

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
