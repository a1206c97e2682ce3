"""``ultrahit dagger``: learn from the policy's own mistakes (Ross, Gordon & Bagnell 2011).

Behaviour cloning only ever sees the expert's states; the learned policy then drifts into
states nobody showed it (the ICA not fully aligned, lost after patient motion) and its errors
compound. In simulation the privileged expert can label any state, so each round:

1. **roll out** the current policy (round 0: the behaviour-cloned run) on train subjects, every
   start x motion condition, with the beta-mixture of :mod:`.rollout` (beta_k = beta0^k:
   round 1 executes the expert's action half the time, which keeps the first rollouts near
   useful states while the policy is still poor; later rounds hand control to the policy, whose
   own state distribution DAgger must cover);
2. **aggregate** the labelled frames into the DAgger dataset (LeRobot v3.0, rollout schema,
   :mod:`.aggregate`), which starts as a copy of the expert demonstrations: episodes marked
   ``operator = policy-rollout`` with ``dagger-round:K`` in their notes, on train subjects only;
3. **retrain**: the frozen shared encoder of the base run encodes the new frames once; the
   Stop Model's final layer is refit and the gates and correctors of the run's ``T`` are
   fine-tuned from the previous round on the whole aggregate, selected on the val demonstrations;
   a composed run's heads train on the expert's state (or, trained on a perception's
   estimates, on the round's perception's), and its perception is carried over or fine-tuned
   on the aggregate's state labels (:mod:`.perception`);
4. **measure** the round's policy closed loop on val subjects (every condition, :mod:`.evaluate`).

Output folder::

    OUT/dagger.json          state (resumable) and every round's figures
    OUT/data/                the aggregated dataset
    OUT/round-00/            closed-loop figures of the base run (val)
    OUT/round-KK/            a run folder (loadable by the ``ultrahit`` policy) + README.md card
    OUT/learning_curve.png   Final-ICA and Pass-ICA per round, by condition
"""
from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ...anatomy import Population
from ...anatomy.params import ICA_VARIANTS
from ...core.atomic import atomic_write_json
from ...core.paths import recorded_path, resolve_recorded
from ...core.settings import added_later, override, setting_changes, values_before
from ...models import StopModel, load_pretrained, save_pretrained
from ...models.stop import select_stage
from ...policies.learned.config import FORCE_BAND_N, LOOP_ESCAPE_STEPS, STOP_THRESHOLD_S2, LearnedPolicyConfig
from ...policies.learned.run_folder import PERCEPTION_DIR
from ...rollout.executors import Executor
from ...rollout.scan import check_counts
from ...training.data import FrameTable
from ...training.loop import peak_rss_mb, pick_device
from ...training.metrics import binary_metrics
from ...training.perceived import PERCEIVED_CACHE, PRETRAINED, perceived_table
from ...training.presets import TrainPreset
from ...training.recipes import _fit_linear, dense_stop_target, encode_all, stop_thresholds, train_policy
from ...training.run import git_commit, recorded_preset
from .aggregate import ROLLOUT_OPERATOR, collect_rollouts, open_aggregate
from .evaluate import evaluate_round
from .perception import composed_entry, heads_record, is_composed, perception_round, require_image_policy
from .report import write_learning_curve, write_round_card

STATE = "dagger.json"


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


# ----------------------------------------------------------------------------- training

def _copy_models(src: Path, dst: Path, names: list[str]) -> None:
    for n in names:
        s = src / n / "pretrained_model"
        if not (dst / n / "pretrained_model" / "config.json").is_file():
            (dst / n).mkdir(parents=True, exist_ok=True)
            tmp = dst / n / "pretrained_model.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(s, tmp)
            tmp.rename(dst / n / "pretrained_model")


def refit_stop(table: FrameTable, round_dir: Path, device: torch.device, method: str,
               log: Callable[[str], None]) -> tuple[dict[str, Any], torch.Tensor]:
    """Refit the Stop Model's final layer on the aggregate (frozen encoder); keep it only if
    val F1 does not drop. Returns the val metrics and every frame's features."""
    folder = round_dir / "stop" / "pretrained_model"
    model = load_pretrained(folder, expected_type=StopModel.model_type).to(device).float()
    feats = encode_all(model.encoder, table, device)
    tr, va = table.indices("train"), table.indices("val")
    st = torch.from_numpy(table.stage).to(device)
    with torch.no_grad():
        before = binary_metrics(table.stop[va], select_stage(model.head(feats[va]), st[va], 2).argmax(-1).cpu().numpy())
    soft = dense_stop_target(table, np.arange(len(table.frames)), stop_thresholds(table))
    with torch.enable_grad():
        lin = _fit_linear(feats[tr], st[tr], table.stop[tr], soft[tr], method, model.head, steps=600)
    with torch.no_grad():
        after = binary_metrics(table.stop[va], select_stage(lin(feats[va]), st[va], 2).argmax(-1).cpu().numpy())
    kept = after["f1"] >= before["f1"]
    if kept:
        model.head.load_state_dict(lin.state_dict())
        tc_path = folder / "train_config.json"
        tc = json.loads(tc_path.read_text()) if tc_path.is_file() else {}
        save_pretrained(model, folder, {**tc, "stop_head": f"{method}, refit on the DAgger aggregate"})
    log(f"[stop] head refit ({method}): val F1 {before['f1']:.3f} -> {after['f1']:.3f} "
        f"({'kept' if kept else 'previous kept'})")
    return {"before": before, "after": after, "kept": kept, "method": method}, feats


def train_round(table: FrameTable, base_run: Path, prev_dir: Path, round_dir: Path, preset: TrainPreset,
                seq_len: int, cfg: DaggerConfig, device: torch.device, log: Callable[[str], None]) -> dict[str, Any]:
    """The round's run folder: Stop Model head refit, gates and correctors fine-tuned."""
    heads = [f"{t}_s{s}_T{seq_len}" for t in ("gate", "corrector") for s in cfg.stages]
    kept = [f"{t}_s{s}_T{seq_len}" for t in ("gate", "corrector") for s in (1, 2) if s not in cfg.stages]
    # Gates and correctors of other window lengths (the single-frame T = 1 ablation that
    # `ultrahit-single` runs) are not trained by DAgger; they travel unchanged, so a round folder
    # runs every policy its base run runs (in a composed run they read the round's perception).
    kept += sorted({p.parent.parent.name for pat in ("gate_s[12]_T*", "corrector_s[12]_T*")
                    for p in prev_dir.glob(f"{pat}/pretrained_model/config.json")} - set(heads) - set(kept))
    # The E2E baseline is not part of the hierarchy DAgger trains; it travels along unchanged
    # so that a round folder is a complete run (the shipped model carries it).
    _copy_models(prev_dir, round_dir, ["stop"] + (["e2e"] if (prev_dir / "e2e" / "pretrained_model").is_dir() else [])
                 + kept)
    base_json = heads_record(base_run, json.loads((base_run / "run.json").read_text()))
    method = (base_json.get("models", {}).get("stop", {}).get("imbalance", {}) or {}).get("chosen", "dense")
    if cfg.refit_stop:
        stop_res, feats = refit_stop(table, round_dir, device, "dense" if method == "trained_head" else method, log)
    else:
        stop_res = {"kept": "not refit (refit_stop off)"}
        log("[stop] kept as it is (refit_stop off)")
        if not heads:  # nothing reads the features: a perception-only round
            return {"stop": stop_res, **{n: "carried over" for n in kept}}
        stop_model = load_pretrained(round_dir / "stop" / "pretrained_model", expected_type=StopModel.model_type)
        feats = encode_all(stop_model.encoder.to(device).float(), table, device)
    tuned = override(preset, {"heads.epochs": cfg.epochs, "optimiser.batch_size": cfg.batch_size,
                              "optimiser.lr": cfg.lr}, flag="DaggerConfig")
    train_cfg = {"preset": preset.name, "dataset": recorded_path(table.root), "dataset_fingerprint": table.fingerprint,
                 "source_size": list(table.source_size), "img_size": preset.img_size, "dagger_round": round_dir.name}
    # Outside the force band the runtime's force guard acts, not the heads: those frames'
    # up/down labels follow a force the image does not show, so they are no targets.
    keep = table.in_force_band(cfg.force_band_n)
    out: dict[str, Any] = {"stop": stop_res, "targets_kept": float(keep.mean()), **{n: "carried over" for n in kept}}
    for name in heads:
        task, s, _ = name.split("_")
        resume = (round_dir / name / "training_state" / "latest.json").exists()
        res = train_policy(table, tuned, task, int(s[1:]), seq_len, round_dir, device, resume,
                           {**train_cfg, "targets": f"frames with contact force in {list(cfg.force_band_n)} N"},
                           feats, log, init_from=prev_dir / name / "pretrained_model", keep=keep,
                           history_dropout=cfg.history_dropout)
        out[name] = res["best"]
    return out


def _round_run_json(base_run: Path, round_dir: Path, table: FrameTable, models: dict[str, Any], extra: dict) -> None:
    base = json.loads((base_run / "run.json").read_text())
    if "perceived_by" in extra and isinstance(base.get("preset"), dict):
        # the round's heads learned on the round's perception, not on the one the base run names
        base["preset"] = {**base["preset"], "perceived_by": extra["perceived_by"]}
    atomic_write_json(round_dir / "run.json", {
        # the run's runtime recommendation (e.g. stop-refit's stop rule) travels with its heads
        **{k: base[k] for k in ("preset", "source_size", "runtime") if k in base}, "dataset": recorded_path(table.root),
        "dataset_fingerprint": table.fingerprint, "base_run": recorded_path(base_run), "models": models, **extra})


# ----------------------------------------------------------------------------- the loop

def _load_state(out: Path, cfg: DaggerConfig, base_run: Path, data: Path) -> dict[str, Any]:
    path = out / STATE
    if path.is_file():
        st = json.loads(path.read_text())
        # Fields added since the run started count with the value that reproduces what the
        # run did before they existed (the default, unless the field declares another).
        saved = {**json.loads(json.dumps(DaggerConfig().recipe())), **values_before(DaggerConfig),
                 **st["config"]["recipe"]}
        now = json.loads(json.dumps(cfg.recipe()))
        diff = setting_changes(saved, now)
        if Path(st["base_run"]) != base_run.resolve():
            diff.insert(0, f"base run (saved {st['base_run']}, now {base_run.resolve()})")
        if diff:
            raise ValueError(f"{out} holds a DAgger run made differently (preset {st['config']['name']}): "
                             f"{'; '.join(diff)}; use another --out, or the saved settings to continue it")
        return st
    return {"config": {**cfg.to_dict(), "recipe": cfg.recipe()}, "base_run": str(base_run.resolve()),
            "base_data": str(data.resolve()), "rounds": {}}


def run_dagger(run: str | Path, out: str | Path, cfg: DaggerConfig, data: str | Path | None = None,
               command: str | None = None, progress: bool = True, log: Callable[[str], None] = print,
               executor: Executor | None = None) -> dict[str, Any]:
    """Run (or resume) DAgger from the run folder ``run``; returns the state with every round. The
    rollouts and val scans run on ``executor`` (a Dask cluster, say), else in ``cfg.workers`` local
    processes (the run folders they load must be at the same paths on its workers)."""
    base_run, out = Path(run).resolve(), Path(out)
    rj = base_run / "run.json"
    if not rj.is_file():
        raise ValueError(f"{base_run} is not a training run folder (no run.json): pass the --out of `ultrahit train`")
    base_json = json.loads(rj.read_text())
    preset = recorded_preset(base_json, base_run)
    if not preset.heads.shared_encoder:
        raise ValueError(f"DAgger fine-tunes on the frozen shared encoder's cached features; the run {base_run} "
                         f"(preset {preset.name}) trains its encoders end to end")
    seq_len = preset.seq_len
    composed = is_composed(base_json, base_run, cfg)
    # Heads trained on a perception's estimates go on learning on them: each round they are
    # fine-tuned on what the round's own perception reads from every aggregate frame.
    perceived = preset.perceived_by is not None and bool(cfg.stages)
    if perceived and not composed:
        raise ValueError(f"the heads of {base_run} were trained on a perception's estimates (perceived_by) and run "
                         f"only beside it: give the run `ultrahit compose` made of them and that perception")
    data = Path(data) if data else resolve_recorded(base_json["dataset"])  # recorded relative to the repository
    if not (data / "meta" / "info.json").is_file():
        raise ValueError(f"the expert dataset {data} is missing (pass --data DIR, the dataset the run trained on)")
    out.mkdir(parents=True, exist_ok=True)
    state = _load_state(out, cfg, base_run, data)
    state["command"] = command or " ".join(sys.argv)
    save = lambda: atomic_write_json(out / STATE, state)  # noqa: E731
    torch.set_num_threads(cfg.threads)
    device = pick_device("auto")
    pop = Population()
    r0 = out / "round-00"
    if "0" not in state["rounds"]:
        r0.mkdir(exist_ok=True)
        log(f"round 0: closed loop of the base run {base_run} on {cfg.val_subjects} val subjects x 4 conditions")
        ev = evaluate_round(base_run, cfg, pop, r0 / "closed_loop_val.json", progress, executor)
        state["rounds"]["0"] = {"run": str(base_run), "closed_loop": ev, "phase": "evaluated"}
        save()
        write_learning_curve(out, state)
    writer = open_aggregate(out / "data", data, progress)
    try:
        for k in range(1, cfg.rounds + 1):
            key = str(k)
            rec = state["rounds"].get(key, {})
            if rec.get("phase") == "evaluated":
                continue
            t0 = time.time()
            prev = base_run if k == 1 else out / f"round-{k - 1:02d}"
            rd = out / f"round-{k:02d}"
            rd.mkdir(exist_ok=True)
            if composed:
                require_image_policy(prev)
            stats = collect_rollouts(writer, k, cfg, prev, pop, progress, executor)
            t_roll = time.time() - t0
            log(f"round {k}: {stats['new']} new rollouts, {stats['frames']} frames, expert executed "
                f"{stats['expert_executed']}, policy-expert agreement {stats['agreement']}")
            table = FrameTable.load(out / "data", preset.img_size, expected_source_size=tuple(base_json["source_size"]),
                                    inputs=preset.inputs, stage_masked=preset.stage_features)
            t1 = time.time()
            perception = perception_round(prev, rd, out / "data", cfg, log) if composed else None
            read_by: dict[str, str] = {}
            if perceived:
                table, read_by = perceived_table(table, (rd / PERCEPTION_DIR / PRETRAINED).resolve(), device,
                                                 preset.stage_features, log=log, cache=rd / PERCEIVED_CACHE)
            models = train_round(table, base_run, prev, rd, preset, seq_len, cfg, device, log)
            t_train = time.time() - t1
            _round_run_json(base_run, rd, table, models, {"dagger_round": k, "beta": cfg.beta(k),
                                                          **composed_entry(prev, rd, perception), **read_by})
            t2 = time.time()
            ev = evaluate_round(rd, cfg, pop, rd / "closed_loop_val.json", progress, executor)
            n_roll = sum(1 for r in table.reader.all_episode_rows if r.get("operator") == ROLLOUT_OPERATOR)
            rec = {"run": str(rd), "beta": cfg.beta(k), "rollouts": {k2: v for k2, v in stats.items()},
                   "aggregate": {"frames": int(len(table.frames)), "rollout_episodes": n_roll},
                   "models": models, "closed_loop": ev, "phase": "evaluated",
                   "wall_s": {"rollouts": round(t_roll, 1), "train": round(t_train, 1),
                              "eval": round(time.time() - t2, 1)},
                   "peak_rss_mb": round(peak_rss_mb(), 1), "commit": git_commit(),
                   **({"perception": perception} if perception is not None else {})}
            state["rounds"][key] = rec
            save()
            write_round_card(rd, state, k)
            write_learning_curve(out, state)
            al = ev["by_condition"]["all/all"]
            check = (f"val Final-ICA {al['final_ica']:.0%}, Pass-ICA {al['pass_ica']:.0%}" if al["n"]
                     else "val not checked (no val subjects)")
            log(f"round {k}: {check} ({(time.time() - t0) / 60:.1f} min)")
    finally:
        writer.close()
    return state
