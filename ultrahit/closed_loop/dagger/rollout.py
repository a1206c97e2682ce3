"""DAgger rollouts: the learned policy scans a train subject, the privileged expert labels every
state it visits, and a beta-mixture decides who actually moves the probe.

At each decision the learned policy decides from the image and its own history (``info=None``,
as on a real robot), the expert in its deterministic labelling mode
(:meth:`~ultrahit.policies.expert.ExpertConfig.labelling`) says what it would do from the
ground truth, and with probability ``beta`` the expert's action is executed instead of the
policy's (Ross et al. 2011, "pi_i = beta_i pi* + (1 - beta_i) pi_hat_i", drawn per decision).
The policy is told what was executed (:meth:`~ultrahit.policies.learned.UltraHiTPolicy.override_last`),
so its action history and stage are always the executed ones, as they will be in training.

A recorded frame pairs the observation with the executed ``action`` (the history the sequence
models read) and the expert's labels (``label.gate``, ``label.stop``, ``label.action``), in the
rollout schema (:func:`~ultrahit.data.rollout_schema`), and the expert's state variables
(``label.expert_state``) when the aggregate records them.

A run trained on the expert's state (the privileged decision ceiling) rolls out through
``ultrahit-state``, which is handed the simulator's state as it needs; every other run through
the image policy ``ultrahit``, which never is: a composed run too (state heads fed the image's
estimate of the state, :mod:`.perception`), whose rollouts are the states its perception must
learn to read.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...anatomy import Population, Subject
from ...anatomy.cohort import COHORT_PREFIX, Cohort, check_separation, is_cohort_id
from ...anatomy.subject import MAX_POPULATION
from ...core.actions import STOP, get_action
from ...data import LABEL_ACTION_KEY, NO_ACTION
from ...data.schema import EXPERT_STATE_KEY
from ...env import ScanEnv
from ...env.recording import scan_frame
from ...policies.expert import Expert, ExpertConfig
from ...rollout.executors import batch_cache
from ...rollout.scan import ScanTally

CONDITIONS = (("good", "still"), ("good", "moderate"), ("poor", "still"), ("poor", "moderate"))


@dataclass(frozen=True)
class RolloutJob:
    """One rollout: a train subject under one start x motion condition, in one round."""

    job_id: str
    round: int
    subject_id: str
    start: str
    motion: str
    seed: int
    beta: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def rollout_jobs(round_: int, subject_ids: list[str], per_subject: int, beta: float, seed: int = 0) -> list[RolloutJob]:
    """The round's deterministic job list: every subject ``per_subject`` times, the four start x
    motion conditions cycled over subjects and rounds so every condition is visited evenly."""
    rng = np.random.default_rng([seed, round_])
    jobs = []
    for i, sid in enumerate(subject_ids):
        for k in range(per_subject):
            start, motion = CONDITIONS[(i + k + round_) % len(CONDITIONS)]
            jobs.append(RolloutJob(f"r{round_:02d}-{sid}-{k}", round_, sid, start, motion,
                                   int(rng.integers(2**31)), float(beta)))
    return jobs


def expert_label_frame(obs: dict[str, Any], info: dict[str, Any], label, executed: str,
                       expert_state: bool = False) -> dict[str, Any]:
    """A rollout frame: the expert's labels, the executed action (and, with ``expert_state``,
    the expert's state variables at the decision)."""
    frame = scan_frame(obs, info, label)
    frame[LABEL_ACTION_KEY] = frame["action"].copy()
    frame["action"] = np.array([NO_ACTION if executed == STOP else get_action(executed).index], dtype=np.int64)
    if expert_state:
        frame[EXPERT_STATE_KEY] = label.extras["expert_state"]
    return frame


def rollout_subject(subject_id: str, population: Population, cohort_seed: int = 1) -> Subject:
    """The subject a rollout scans: a population id (``S0007``) or a training anatomy of the
    cohort of seed ``cohort_seed`` (``C0007``, :mod:`ultrahit.anatomy.cohort`)."""
    if is_cohort_id(subject_id):
        return Cohort(seed=cohort_seed, size=int(subject_id[1:]) + 1).subject(subject_id)
    return population.subject(subject_id)


def run_rollout(env: ScanEnv, policy: Any, job: RolloutJob, population: Population,
                expert_config: ExpertConfig | None = None, expert_state: bool = False,
                cohort_seed: int = 1) -> dict[str, Any]:
    """Roll one job out; returns its frames, the scan's outcome and labelling statistics
    (``expert_state``: the frames carry ``label.expert_state``; ``cohort_seed``: the cohort
    whose ``C`` ids the job may name)."""
    subject = rollout_subject(job.subject_id, population, cohort_seed)
    obs, info = env.reset(subject, start=job.start, motion=None if job.motion == "still" else job.motion,
                          seed=job.seed, render_seed=job.seed)  # (whichever worker runs the job)
    expert = Expert(expert_config or ExpertConfig.labelling())
    expert.reset({"anatomy": env.anatomy, "seed": job.seed, "scoring": env.config.scoring})
    privileged = bool(getattr(policy, "privileged", False))
    context = {"subject_id": subject.subject_id, "start": job.start, "seed": job.seed}
    if privileged:  # (the decision-ceiling policy; an image policy is never handed the anatomy)
        context.update(anatomy=env.anatomy, scoring=env.config.scoring)
    policy.reset(context)
    rng = np.random.default_rng([job.seed, job.round, 7])
    tally = ScanTally()
    frames: list[dict[str, Any]] = []
    by_expert = agree = 0
    while True:
        stage = int(obs["stage"])
        if getattr(policy, "stage", stage) != stage:
            raise RuntimeError(f"policy stage {policy.stage} out of step with the scan's stage {stage}")
        mine = policy.act(obs, info if privileged else None)
        label = expert.act(obs, info)
        executed = label.action if rng.random() < job.beta else mine.action
        if executed != mine.action:
            policy.override_last(executed)
        by_expert += executed == label.action and executed != mine.action
        agree += mine.action == label.action
        frames.append(expert_label_frame(obs, info, label, executed, expert_state))
        tally.note_action(executed, stage)
        obs, info = env.step(executed)
        if tally.note_outcome(info):
            info.update(done=True, reason="aborted")
        if info["done"]:
            break
    res = tally.result("dagger-mixture", subject.subject_id, job.start, job.motion, job.seed,
                       env.episode_summary(info), info)
    return {"job": job, "frames": frames, "result": res.to_dict(), "subject_json": subject.to_json(indent=None),
            "motion_json": env.motion.to_json(), "stats": {"decisions": len(frames), "expert_executed": int(by_expert),
                                                           "agreement": agree / max(len(frames), 1)}}


_ENV: ScanEnv | None = None
_POLICIES: dict[str, Any] = batch_cache({})  # per worker process and batch (a cluster's workers outlive a run)


def _worker_rollout(args: tuple) -> dict[str, Any]:
    """One rollout in a worker process (env and policy built once per worker and run folder)."""
    global _ENV
    job, run_dir, pop_seed, pop_size, max_time, policy_kwargs, expert_state, policy, cohort_seed = args
    from ...env import EnvConfig
    from ...policies import make_policy
    from ...policies.learned.run import hierarchy_policy_for
    try:
        if _ENV is None or _ENV.config.max_scan_time_s != (max_time or EnvConfig().max_scan_time_s):
            _ENV = ScanEnv(EnvConfig(max_scan_time_s=max_time) if max_time else None)
        key = repr((run_dir, policy, sorted(policy_kwargs.items())))
        if key not in _POLICIES:
            _POLICIES[key] = make_policy(policy or hierarchy_policy_for(run_dir), run=run_dir, device="cpu",
                                         **policy_kwargs)
        return run_rollout(_ENV, _POLICIES[key], job, Population(seed=pop_seed, size=pop_size),
                           expert_state=expert_state, cohort_seed=cohort_seed)
    except (ValueError, RuntimeError) as e:
        # One unreachable start pose must not end a round: report it and go on.
        return {"job": job, "error": f"{type(e).__name__}: {e}"}


def rollout_args(jobs: list[RolloutJob], run_dir: Path, population: Population,
                 max_scan_time_s: float | None = None, policy_kwargs: dict[str, Any] | None = None,
                 expert_state: bool = False, policy: str | None = None, cohort_seed: int = 1) -> list[tuple]:
    """Picklable worker arguments of :func:`_worker_rollout`; ``policy_kwargs`` are the learned
    policy's runtime options (:class:`~ultrahit.policies.learned.LearnedPolicyConfig`: the
    force guard band, the loop escape), the policy's defaults where absent; ``expert_state``:
    record the expert's state variables with every frame; ``policy``: the registered policy that
    rolls out (``None``: :func:`~ultrahit.policies.learned.run.hierarchy_policy_for` the run);
    ``cohort_seed``: the cohort of the jobs' ``C`` subject ids."""
    kw = dict(policy_kwargs or {})
    return [(j, str(run_dir), population.seed, population.size, max_scan_time_s, kw, expert_state, policy,
             int(cohort_seed)) for j in jobs]


def rollout_subject_ids(round_: int, population: Population, train_subjects: int, cohort_subjects: int = 0,
                        cohort_seed: int = 1, variants: tuple[str, ...] = ()) -> list[str]:
    """The subjects a round rolls out on: the population's first ``train_subjects`` train
    subjects, then ``cohort_subjects`` training anatomies of the cohort, the ``round_``-th block
    of them (C0000.. onward), so each round meets anatomies the previous ones did not. With
    ``variants`` (``SubjectParams.ica_variant`` values) only subjects of those ICA variants
    count, in both groups: rounds that rehearse the variations the policy fails on. The cohort
    subjects are checked against the held-out ones by their parameters (ValueError if equal)."""
    keep = (lambda s: s.params.ica_variant in variants) if variants else (lambda s: True)
    ids = [sid for sid in population.split("train")[:train_subjects] if keep(population.subject(sid))]
    if cohort_subjects:
        want, first = round_ * cohort_subjects, (round_ - 1) * cohort_subjects
        found: list[Subject] = []
        for i in range(MAX_POPULATION):
            sid = f"{COHORT_PREFIX}{i:04d}"
            s = rollout_subject(sid, population, cohort_seed)
            if keep(s):
                found.append(s)
                if len(found) == want:
                    break
        block = found[first:want]
        if len(block) < cohort_subjects:
            raise ValueError(f"the cohort of seed {cohort_seed} has {len(found)} subjects of variants "
                             f"{list(variants) or 'any'} in its {MAX_POPULATION} ids, fewer than round {round_} "
                             f"needs ({want})")
        check_separation(block, population)
        ids += [s.subject_id for s in block]
    return ids


def noted_stats(notes: str) -> tuple[int, float] | None:
    """``(expert_executed, agreement)`` noted on a rollout episode, or None if not noted."""
    found = dict(t.split(":", 1) for t in str(notes).split() if t.startswith(("expert-executed:", "agreement:")))
    try:
        return int(found["expert-executed"]), float(found["agreement"])
    except (KeyError, ValueError):
        return None
