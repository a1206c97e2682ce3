"""The settings of one ``ultrahit dagger`` run (:class:`DaggerConfig`) and its named presets.

Every field that changes what a run does is part of its recipe (:meth:`DaggerConfig.recipe`),
which ``dagger.json`` saves and a resumed run must match; fields added since a run started
count with the value that reproduces what it did before they existed.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from ...anatomy.params import ICA_VARIANTS
from ...core.settings import added_later
from ...policies.learned.config import FORCE_BAND_N, LOOP_ESCAPE_STEPS, STOP_THRESHOLD_S2, LearnedPolicyConfig
from ...rollout.scan import check_counts


@dataclass(frozen=True)
class DaggerConfig:
    """One DAgger run. Presets: ``cpu`` (this 2-core machine), ``paper`` (GPU-sized), ``tiny`` (tests).

    Attributes:
        rounds: DAgger rounds after the base run (round 0).
        train_subjects: first N train subjects of the population rolled out each round.
        rollouts_per_subject: rollouts per subject per round (conditions cycle over subjects
            and rounds, so every condition is covered evenly).
        beta0: mixture schedule beta_k = beta0 ** k for round k >= 1 (Ross et al.'s
            ``beta_i = p^(i-1)`` with the base run as their round 1, which was pure expert).
        val_subjects: first N val subjects of the closed-loop measurement after each round
            (every start x motion condition, one scan each).
        epochs / batch_size / lr: fine-tuning of the gates and correctors per round (cosine to
            1e-6, Adam, weight decay from the base preset).
        workers: rollout and evaluation processes.
        threads: torch threads while training (the rollouts use one per worker).
        seed: rollout and evaluation seeds.
        max_scan_time_s: scan timeout of rollouts and evaluation (``None``: the environment's,
            the paper's 180 s; the ``tiny`` preset shortens it for tests).
        force_band_n: the runtime policy's contact-force guard band
            (:class:`~ultrahit.policies.learned.LearnedPolicyConfig`); frames outside it are not
            targets of the gates and correctors.
        history_dropout: chance per past action of a training window to be replaced by the
            pad token while fine-tuning (against copying the previous action).
        loop_escape_steps: the runtime policy's motion-loop escape in rollouts and the val
            check (:class:`~ultrahit.policies.learned.LearnedPolicyConfig`; ``None``: off), so
            the rollouts visit the states the deployed policy visits.
        stop_threshold_s2: the runtime policy's stage-2 Stop Model threshold in rollouts and
            the val check (``None``: stage 1's, 0.5), for the same reason.
        stages: the stages whose gate and corrector each round fine-tunes; the others are
            carried over unchanged (e.g. ``(2,)`` when stage 1 already works and stage 2's
            alignment is what fails). Empty: no gate or corrector is fine-tuned, for a
            composed run whose heads were trained on the exact state and stay so while its
            perception rounds (``perception_epochs``) learn the states the policy reaches.
            The heads of a run trained on a perception's estimates (``perceived_by``) are
            fine-tuned on what the round's perception estimates from each aggregate frame.
        refit_stop: refit the Stop Model's final layer on the aggregate each round (kept only
            when its val F1 does not drop); ``False`` keeps the Stop Model as it is, so that a
            round changes only the heads it trains.
        perception_epochs: a composed run's perception rounds (:mod:`.perception`): epochs of
            fine-tuning the previous round's perception on the aggregate's privileged state
            labels each round; 0: off (the perception is carried over unchanged).
        perception_lr: that fine-tuning's learning rate (``None``: its pre-training's).
        perception_data: further datasets with ``label.expert_state`` (e.g. the perception's
            own view datasets) that the perception rounds also train on.
        perception_shares: the share of each perception epoch drawn from the aggregate and
            from each ``perception_data`` dataset, in that order (empty: every frame as likely),
            so a view dataset ten times the aggregate does not drown the policy's own states.
        perception_epoch_frames: frames per perception epoch (``None``: all of them).
        cohort_subjects: training anatomies of the cohort (:mod:`ultrahit.anatomy.cohort`, the
            ``C`` ids of ``ultrahit generate --cohort``) rolled out each round besides the first
            ``train_subjects`` train subjects (which may then be 0): round k takes the k-th block
            of that many, so every round meets anatomies no earlier round rolled out on.
        cohort_seed: that cohort's seed (the demonstrations' ``GenerateConfig.cohort_seed``).
        variants: roll out only subjects of these ICA variants (``SubjectParams.ica_variant``:
            none, kink, coil, medial take-off), among the train subjects and the cohort; empty:
            every subject. For rounds that rehearse the variations the policy fails on.
    """

    name: str = "cpu"
    rounds: int = 4
    train_subjects: int = 96
    rollouts_per_subject: int = 1
    beta0: float = 0.5
    val_subjects: int = 8
    epochs: int = 4
    batch_size: int = 128
    lr: float = 2e-4
    workers: int = 2
    threads: int = 2
    seed: int = 0
    max_scan_time_s: float | None = None
    force_band_n: tuple[float, float] = FORCE_BAND_N
    history_dropout: float = 0.0
    # runs saved before these two existed rolled out without the escape and with stage 1's threshold
    loop_escape_steps: int | None = added_later(LOOP_ESCAPE_STEPS, before=None)
    stop_threshold_s2: float | None = added_later(STOP_THRESHOLD_S2, before=None)
    stages: tuple[int, ...] = (1, 2)
    refit_stop: bool = True
    perception_epochs: int = 0
    perception_lr: float | None = None
    perception_data: tuple[str, ...] = ()
    perception_shares: tuple[float, ...] = ()
    perception_epoch_frames: int | None = None
    cohort_subjects: int = 0
    cohort_seed: int = 1
    variants: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        stages = tuple(self.stages)
        if len(set(stages)) != len(stages) or not set(stages) <= {1, 2}:
            raise ValueError(f"DaggerConfig.stages must be a subset of (1, 2), got {self.stages!r}")
        object.__setattr__(self, "stages", tuple(sorted(stages)))
        zero_ok = ("rounds", "val_subjects", "perception_epochs", "train_subjects", "cohort_subjects", "cohort_seed")
        for k in ("rounds", "train_subjects", "rollouts_per_subject", "val_subjects", "epochs", "batch_size",
                  "workers", "threads", "perception_epochs", "cohort_subjects", "cohort_seed"):
            v, lo = getattr(self, k), (0 if k in zero_ok else 1)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"DaggerConfig.{k} must be an integer of at least {lo}, got {v!r}")
        if self.train_subjects + self.cohort_subjects < 1:
            raise ValueError("DaggerConfig: no subjects to roll out on (train_subjects and cohort_subjects are both 0)")
        variants = tuple(str(v) for v in self.variants)
        unknown = sorted(set(variants) - set(ICA_VARIANTS))
        if unknown or len(set(variants)) != len(variants):
            raise ValueError(f"DaggerConfig.variants must be distinct ICA variants of {list(ICA_VARIANTS)}, "
                             f"got {list(self.variants)!r}")
        object.__setattr__(self, "variants", variants)
        check_counts(workers=self.workers)  # the same [1, 64] as every other trial runner
        if not 0.0 <= self.beta0 <= 1.0:
            raise ValueError(f"DaggerConfig.beta0 must be in [0, 1], got {self.beta0!r}")
        if not 0.0 <= self.history_dropout < 1.0:
            raise ValueError(f"DaggerConfig.history_dropout must be in [0, 1), got {self.history_dropout!r}")
        LearnedPolicyConfig(**self.policy_kwargs())  # the policy's own checks of its runtime options
        for k in ("lr", "perception_lr"):
            v = getattr(self, k)
            if (v is not None or k == "lr") and not 0.0 < v < 1.0:
                raise ValueError(f"DaggerConfig.{k} must be in (0, 1), got {v!r}")
        object.__setattr__(self, "perception_data", tuple(str(d) for d in self.perception_data))
        object.__setattr__(self, "perception_shares", tuple(float(x) for x in self.perception_shares))
        e = self.perception_epoch_frames
        if e is not None and (isinstance(e, bool) or not isinstance(e, int) or e < 1):
            raise ValueError(f"DaggerConfig.perception_epoch_frames must be a positive integer or None, got {e!r}")
        for k in ("perception_data", "perception_shares", "perception_epoch_frames"):
            if getattr(self, k) and not self.perception_epochs:
                raise ValueError(f"DaggerConfig.{k} is read only by perception rounds (perception_epochs > 0)")
        if not self.stages and not self.perception_epochs and not self.refit_stop:
            raise ValueError("DaggerConfig: with no stages to fine-tune, no perception rounds (perception_epochs 0) "
                             "and refit_stop off a round would change nothing; set stages, perception_epochs or "
                             "refit_stop")
        if self.perception_shares and len(self.perception_shares) != 1 + len(self.perception_data):
            raise ValueError(f"DaggerConfig.perception_shares takes one share for the aggregate and one for each "
                             f"perception_data dataset ({1 + len(self.perception_data)}), got "
                             f"{list(self.perception_shares)}")

    def beta(self, round_: int) -> float:
        """Probability that the expert's action is executed in round ``round_`` (>= 1)."""
        return float(self.beta0 ** round_)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def policy_kwargs(self) -> dict[str, Any]:
        """The runtime options of the learned policy in rollouts and the val check."""
        return {"force_band_n": None if self.force_band_n is None else tuple(self.force_band_n),
                "loop_escape_steps": self.loop_escape_steps, "stop_threshold_s2": self.stop_threshold_s2}

    def recipe(self) -> dict[str, Any]:
        """What changes the result (not where it runs)."""
        return {k: v for k, v in asdict(self).items() if k not in ("workers", "threads", "rounds")}


DAGGER_PRESETS: dict[str, DaggerConfig] = {
    "cpu": DaggerConfig(),
    "paper": DaggerConfig("paper", rounds=8, train_subjects=140, rollouts_per_subject=2, val_subjects=30,
                          epochs=10, batch_size=256, lr=1e-4, workers=8, threads=8),
    "tiny": DaggerConfig("tiny", rounds=1, train_subjects=1, val_subjects=1, epochs=1, batch_size=32,
                         lr=1e-3, workers=1, threads=1, max_scan_time_s=30.0),
}


def get_dagger_preset(name: str, **overrides: Any) -> DaggerConfig:
    """A DAgger preset by name, with field overrides (``None`` values are ignored)."""
    if name not in DAGGER_PRESETS:
        raise ValueError(f"unknown DAgger preset {name!r}; choose one of {', '.join(DAGGER_PRESETS)}")
    return replace(DAGGER_PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})
