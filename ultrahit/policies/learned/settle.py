"""Settle: before the stage-2 stop, a short local search for a better view.

A sonographer who has found the ICA does not freeze at the first acceptable image: they rock
and slide the probe a little and keep the position where the vessel looks best. The learned
policy can do the same with its own Stop Model as the judge. When the stage-2 stop rule fires,
:class:`Settle` tries the small probe motions one at a time: a motion after which P(stop)
rises by more than ``margin`` is kept (and tried again), one after which it does not is undone
by its opposite motion. The scan stops when every motion has been tried from the current pose
without a gain, or after ``max_steps`` motions (an unfinished trial is undone first).

Why: a stop that fails the success test often stops on a view just below it, and the Stop
Model's probability orders two successive views the way their true scores do in most steps.
Closed loop it loses more good views than it gains near misses, so it is off by default
(docs/experiments/runtime-guards.md has the figures).
Only what a real robot has is used: the image (through the Stop Model) and the policy's own
motions. Depth stays with the contact-force guard, which may act between the trials.
"""
from __future__ import annotations

from ...core.actions import get_action

# The probe motions tried, in order: the rotations and the in-plane slide that align a
# longitudinal view first, the along-vessel translation last.
SETTLE_MOTIONS = ("yaw+", "yaw-", "right", "left", "roll+", "roll-", "pitch+", "pitch-", "forward", "back")


class Settle:
    """Hill-climb on P(stop) over single probe motions, one search per stage-2 stop.

    Args:
        max_steps: probe motions the search may take (undoing the last trial may add one).
        margin: the rise of P(stop) a motion must bring to be kept.
    """

    def __init__(self, max_steps: int, margin: float = 0.0) -> None:
        if max_steps < 1:
            raise ValueError(f"settle max_steps must be >= 1, got {max_steps!r}")
        self.max_steps, self.margin = int(max_steps), float(margin)
        self.reset()

    def reset(self) -> None:
        self.active = False
        self.taken = 0
        self.ref_prob = 0.0  # P(stop) at the pose the search stands on
        self.ref_seen = 0  # observations averaged into ref_prob
        self.trial: str | None = None  # the motion just tried, awaiting its P(stop)
        self.undoing = False  # the last motion was an undo: this observation is the reference pose again
        self.tried: set[str] = set()
        self.kept: list[str] = []  # motions kept, in order (for the decision note and tests)

    def begin(self, prob: float) -> None:
        """The stop rule fired with ``prob`` at the current pose: start the search there."""
        self.reset()
        self.active, self.ref_prob, self.ref_seen = True, float(prob), 1

    def next_motion(self, prob: float) -> str | None:
        """Given P(stop) of the newest frame, the next motion of the search, or ``None``: stop here."""
        if self.undoing:
            # back on the reference pose: one more look at it makes its P(stop) less noisy
            self.ref_prob = (self.ref_prob * self.ref_seen + prob) / (self.ref_seen + 1)
            self.ref_seen += 1
            self.undoing = False
        elif self.trial is not None:
            if prob > self.ref_prob + self.margin:
                self.kept.append(self.trial)
                self.ref_prob, self.ref_seen = float(prob), 1
                self.tried = {get_action(self.trial).opposite.name}  # never straight back
                again, self.trial = self.trial, None
                return self._take(again)
            undo, self.trial = get_action(self.trial).opposite.name, None
            self.undoing = True
            self.taken += 1  # the undo is always taken, even past the budget
            return undo
        return self._take(next((m for m in SETTLE_MOTIONS if m not in self.tried), None))

    def _take(self, motion: str | None) -> str | None:
        if motion is None or self.taken >= self.max_steps:
            self.active = False
            return None
        self.tried.add(motion)
        self.trial = motion
        self.taken += 1
        return motion
