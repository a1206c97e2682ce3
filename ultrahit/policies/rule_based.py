"""The Standardized Path Executor of the paper and the "Rule-based + Explore" baseline.

Stage 1 repeats ``forward`` (+x, cranially along the neck), stage 2 repeats ``yaw+``
(clockwise about the probe axis, which meets the posterolateral ICA first). The paper's
rule-based baseline has no learned parts; stopping comes either from the simulator's ground
truth (an oracle Stop Model, ``stop="oracle"``) or from step budgets (``stop="budget"``).
The oracle stops exactly when the environment's view scoring says the stage's view is reached
(:func:`ultrahit.env.scoring.stage_reached`), the same verdict the success test uses.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..core.actions import OPPOSITE, ROUTINE, STOP
from ..core.decisions import Decision
from ..env.scoring import stage_reached

__all__ = ["ROUTINE", "EXPLORE_DIRECTIONS", "ExecutorConfig", "RuleBasedExplore",
           "StandardizedPathExecutor"]


@dataclass
class ExecutorConfig:
    """Stopping rule and budgets of the Standardized Path Executor."""

    stop: str = "oracle"  # "oracle": ground-truth stage completion; "budget": fixed step counts
    stage1_budget: int = 80  # decisions before a budget stop in stage 1 (80 mm at 1 mm steps)
    stage2_budget: int = 60  # decisions before a budget stop in stage 2 (120 deg at 2 deg steps)
    # (The oracle's thresholds are the environment's: ViewScoring.stage1_threshold,
    # stage2_threshold and ica_reached_length_mm.)

    def __post_init__(self) -> None:
        if self.stop not in ("oracle", "budget"):
            raise ValueError(f"stop must be 'oracle' or 'budget', got {self.stop!r}")


class StandardizedPathExecutor:
    """Routine actions only; the paper's 'Rule-based' baseline."""

    name = "rule-based"
    description = "Standardized Path Executor: Forward in stage 1, +Yaw in stage 2"

    def __init__(self, config: ExecutorConfig | None = None, **kwargs: Any):
        self.config = config or ExecutorConfig(**kwargs)
        self.privileged = self.config.stop == "oracle"
        self._steps = 0
        self._stage = 1

    def reset(self, context: dict[str, Any] | None = None) -> None:
        self._steps, self._stage = 0, 1

    def _should_stop(self, stage: int, info: dict[str, Any] | None) -> bool:
        c = self.config
        # Budgets bound both modes: a routine-only scan that has not found the view by then
        # ends (as the paper's rule-based scans did, well inside the 180 s timeout).
        if self._steps >= (c.stage1_budget if stage == 1 else c.stage2_budget):
            return True
        if c.stop == "oracle":
            if info is None:
                raise ValueError("oracle stopping needs the simulator's info (privileged policy)")
            return stage_reached(info, stage)
        return False

    def act(self, obs: dict[str, Any], info: dict[str, Any] | None = None) -> Decision:
        stage = int(obs["stage"])
        if stage != self._stage:
            self._stage, self._steps = stage, 0
        if self._should_stop(stage, info):
            return Decision(STOP, gate=0, note=f"stage {stage} complete")
        self._steps += 1
        return Decision(ROUTINE[stage], gate=0)


# "Rule-based + Explore": after 45 routine steps in stage 2, 12 directional searches in
# anatomically reasonable directions, two steps each (paper, Real-World Experiment). Each
# search returns to where it started before the next.
EXPLORE_DIRECTIONS = ("right", "left", "forward", "back", "yaw+", "yaw-",
                      "roll+", "roll-", "pitch+", "pitch-", "down", "up")


class RuleBasedExplore(StandardizedPathExecutor):
    """The paper's 'Rule-based + Explore' baseline."""

    name = "rule-based-explore"
    description = "Rule-based + Explore: routine path, then 12 directional searches"

    def __init__(self, routine_steps: int = 45, steps_per_direction: int = 2, **kwargs: Any):
        super().__init__(**kwargs)
        self.routine_steps = routine_steps
        plan: list[str] = []
        for d in EXPLORE_DIRECTIONS:
            plan += [d] * steps_per_direction + [OPPOSITE[d]] * steps_per_direction
        self._plan = plan
        self._i = 0

    def reset(self, context: dict[str, Any] | None = None) -> None:
        super().reset(context)
        self._i = 0

    def act(self, obs: dict[str, Any], info: dict[str, Any] | None = None) -> Decision:
        stage = int(obs["stage"])
        if stage == 1 or self._steps < self.routine_steps or (stage != self._stage):
            return super().act(obs, info)
        if self._should_stop(stage, info) or self._i >= len(self._plan):
            return Decision(STOP, gate=0, note="stage 2 complete" if self._i < len(self._plan) else "search exhausted")
        a = self._plan[self._i]
        self._i += 1
        self._steps += 1
        return Decision(a, gate=1, note="explore")
