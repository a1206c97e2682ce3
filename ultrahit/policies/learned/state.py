"""``ultrahit-state``: the UltraHiT hierarchy fed the privileged expert's state instead of the image.

A diagnostic, never a policy that could scan a patient: it reads the simulator's ground truth
(``info`` and the anatomy, through the expert's own :class:`~..expert_rule.StateReader`) at
every decision and gives its Stop Model, Corrective Gates and Adaptive Correctors the expert's
state features (:func:`~..expert_rule.state_features`) where the image policy gives encoder
features. Everything else is the image policy's: the window ``T``, the stage tracked from its
own stops, the force guard, the loop escape, the revisit.

What it reaches closed loop is the decision ceiling of the learned hierarchy: how well these
heads, trained by the same recipe (``ultrahit train --preset state``), decide when perception is
perfect. ``state_noise`` adds Gaussian noise to the state variables at each decision (standard
deviations in the variables' own units, by name), which models an image encoder that estimates
them with that error; the gap between the two runs splits the imitation gap into perception and
decision.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ...data.schema import EXPERT_STATE_NAMES
from ...models.families import LEARNED_POLICIES
from ..expert_rule import StateReader, mask_other_stage, state_features, state_vector
from .policy import UltraHiTPolicy
from .run_folder import RunFolderError

__all__ = ["UltraHiTStatePolicy"]


class UltraHiTStatePolicy(UltraHiTPolicy):
    """The hierarchy on the expert's state features (privileged; needs ``context['anatomy']``).

    Args:
        config / kwargs: as :class:`~.policy.UltraHiTPolicy` (the run must be trained with the
            ``state`` preset).
        state_noise: ``{variable of EXPERT_STATE_NAMES: standard deviation}`` added to the exact
            state at each decision (``None``: exact).
        noise_seed: seeds the noise (with the scan's seed), so a trial repeats exactly.
    """

    name = "ultrahit-state"
    description = LEARNED_POLICIES[name].description
    privileged = True
    _kind = LEARNED_POLICIES[name].runtime
    _inputs = "expert_state"

    def __init__(self, config: Any = None, state_noise: Mapping[str, float] | None = None,
                 noise_seed: int = 0, **kwargs: Any) -> None:
        noise = dict(state_noise or {})
        bad = sorted(set(noise) - set(EXPERT_STATE_NAMES))
        if bad:
            raise ValueError(f"state_noise names unknown state variables {', '.join(bad)}; "
                             f"allowed: {', '.join(EXPERT_STATE_NAMES)}")
        neg = [k for k, v in noise.items() if not float(v) >= 0]
        if neg:
            raise ValueError(f"state_noise standard deviations must be >= 0, got {', '.join(neg)}")
        self._noise_std = np.array([float(noise.get(n, 0.0)) for n in EXPERT_STATE_NAMES])
        self.noise_seed = int(noise_seed)
        self.reader: StateReader | None = None
        self._rng = np.random.default_rng(self.noise_seed)
        super().__init__(config, **kwargs)

    def reset(self, context: dict[str, Any] | None = None) -> None:
        """As the image policy's, plus the subject's state reader (``context['anatomy']``); reset
        without a context (at construction, or idle between scans) it holds no subject and must
        be reset with one before acting."""
        super().reset(context)
        self._info: Mapping[str, Any] | None = None
        if context is None:
            self.reader = None
            return
        if "anatomy" not in context:
            raise ValueError("ultrahit-state is privileged: reset(context) needs context['anatomy']")
        self.reader = StateReader(context["anatomy"], context.get("scoring"))
        self._rng = np.random.default_rng([self.noise_seed, int(context.get("seed", 0))])

    def act(self, obs: dict[str, Any], info: dict[str, Any] | None = None) -> Any:
        """One decision from the simulator's state (``info`` is required)."""
        if info is None:
            raise ValueError("ultrahit-state is privileged: act() needs the simulator's info")
        if self.reader is None:
            raise ValueError("ultrahit-state is privileged: call reset(context) with the anatomy before act()")
        self._info = info
        return super().act(obs, info)

    def _push(self, obs: dict[str, Any]) -> None:
        self._stage_steps += 1
        vec = state_vector(self.reader.read(self._info, self.stage, self._stage_steps))
        if self._noise_std.any():
            vec = (vec + self._noise_std * self._rng.standard_normal(len(vec))).astype(np.float32)
        f = state_features(vec[None])[0]
        if self._stage_masked:
            f = mask_other_stage(f, self.stage)
        self.history.push_features({k: f for k in self.models.encoder_sizes})
        self._obs = obs
        t = obs.get("time")
        if t is not None and self._t_start is None:
            self._t_start = float(t)

    def _check_inputs(self) -> None:
        if not all(self.models.privileged(k) for k in self.models.encoder_sizes):
            raise RunFolderError(f"run {self.models.root} was trained on images; ultrahit-state needs a run trained "
                                 f"on the expert's state (`ultrahit train --preset state`)")
