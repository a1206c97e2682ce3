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

``perceived`` goes one step further on a composed run (one with ``perception/``): the named
features come from the perception's estimate from the image, the rest stay exact, so the
closed-loop cost of each estimate's error can be measured one feature (or one stage) at a time.
``perceived=["all"]`` decides as the image policy ``ultrahit`` does on the same run.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ...data.schema import EXPERT_STATE_FEATURES, EXPERT_STATE_NAMES
from ...models.families import LEARNED_POLICIES
from ..expert_rule import OTHER_STAGE_FEATURES, StateReader, mask_other_stage, state_features, state_vector
from .perception import MEASURED_FEATURES
from .policy import UltraHiTPolicy, axial_force
from .run_folder import PERCEPTION_DIR, RunFolderError

__all__ = ["PERCEIVED_GROUPS", "UltraHiTStatePolicy", "perceived_masks"]

_ESTIMATED = tuple(f for f in EXPERT_STATE_FEATURES if f not in MEASURED_FEATURES)

#: Names of feature groups ``perceived`` accepts beside single features: every estimated
#: feature, one stage's, or the stage the policy is in / is not in at each decision.
PERCEIVED_GROUPS = ("all", "stage1", "stage2", "own-stage", "other-stage")


def _group(token: str, stage: int) -> set[str]:
    if token == "all":
        return set(_ESTIMATED)
    if token in ("stage1", "stage2"):
        return {f for f in _ESTIMATED if f.startswith(f"s{token[-1]}_")}
    if token == "other-stage":
        return set(OTHER_STAGE_FEATURES[stage])
    if token == "own-stage":
        return set(OTHER_STAGE_FEATURES[3 - stage])
    return {token}


def perceived_masks(perceived: Sequence[str]) -> dict[int, np.ndarray]:
    """For each stage, which of the ``EXPERT_STATE_FEATURES`` come from the image: the tokens
    (estimated features or :data:`PERCEIVED_GROUPS`) are taken in order, a leading ``-`` removes
    what it names (``["all", "-s2_dx"]``: every estimate but the ICA's out-of-plane offset).

    Raises:
        ValueError: an unknown token, or one that names a feature the robot measures.
    """
    tokens = [str(t).strip() for t in perceived]
    for t in tokens:
        name = t[1:] if t.startswith("-") else t
        if name in MEASURED_FEATURES:
            raise ValueError(f"perceived: {name} is measured by the robot, not estimated from the image")
        if name not in PERCEIVED_GROUPS and name not in _ESTIMATED:
            raise ValueError(f"perceived: unknown feature or group {t!r}; allowed: {', '.join(PERCEIVED_GROUPS)}, "
                             f"or an estimated feature ({', '.join(_ESTIMATED)}), each optionally prefixed by '-'")
    masks = {}
    for stage in (1, 2):
        chosen: set[str] = set()
        for t in tokens:
            if t.startswith("-"):
                chosen -= _group(t[1:], stage)
            else:
                chosen |= _group(t, stage)
        masks[stage] = np.array([f in chosen for f in EXPERT_STATE_FEATURES])
    return masks


class UltraHiTStatePolicy(UltraHiTPolicy):
    """The hierarchy on the expert's state features (privileged; needs ``context['anatomy']``).

    Args:
        config / kwargs: as :class:`~.policy.UltraHiTPolicy` (the run must be trained with the
            ``state`` preset).
        state_noise: ``{variable of EXPERT_STATE_NAMES: standard deviation}`` added to the exact
            state at each decision (``None``: exact).
        noise_seed: seeds the noise (with the scan's seed), so a trial repeats exactly.
        perceived: features (or groups, :func:`perceived_masks`) taken from the run's perception
            estimate from the image instead of the simulator (``None``: all exact); needs a
            composed run (``perception/``). Noise, if any, is added to the exact ones only;
            the measured features (force, step count, stage) are then the robot's own, as the
            image policy reads them.
    """

    name = "ultrahit-state"
    description = LEARNED_POLICIES[name].description
    privileged = True
    _kind = LEARNED_POLICIES[name].runtime
    _inputs = "expert_state"

    def __init__(self, config: Any = None, state_noise: Mapping[str, float] | None = None,
                 noise_seed: int = 0, perceived: Sequence[str] | None = None, **kwargs: Any) -> None:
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
        if isinstance(perceived, str):
            raise ValueError("perceived must be a list of features or groups, not a string")
        self.perceived = list(perceived or [])
        self._perceived = perceived_masks(self.perceived) if self.perceived else None
        self._measured = np.array([f in MEASURED_FEATURES for f in EXPERT_STATE_FEATURES])
        super().__init__(config, **kwargs)
        if self._perceived is not None and self.models.perception is None:
            raise RunFolderError(f"perceived needs a run whose heads read a perception ({PERCEPTION_DIR}/, written "
                                 f"by `ultrahit compose`); {self.models.root} has none")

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
        if self._perceived is not None:
            img = obs.get("image") if isinstance(obs, dict) else None
            if img is None:
                raise ValueError("perceived features need obs['image'] (an environment with render=True)")
            est = self.models.perception.features(img, axial_force(obs), self.stage, self._stage_steps)
            # The measured features are then the robot's own (the F/T sensor's force), as the
            # image policy reads them, so that the estimates are the only difference.
            f = np.where(self._perceived[self.stage] | self._measured, est, f).astype(np.float32)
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
