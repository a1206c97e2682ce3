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
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ...anatomy import Population
from ...core.atomic import atomic_write_json
from ...core.paths import recorded_path, resolve_recorded
from ...core.settings import override, setting_changes, values_before
from ...models import StopModel, load_pretrained, save_pretrained
from ...models.stop import select_stage
from ...policies.learned.run_folder import PERCEPTION_DIR
from ...rollout.executors import Executor
from ...training.data import FrameTable
from ...training.loop import peak_rss_mb, pick_device
from ...training.metrics import binary_metrics
from ...training.perceived import PERCEIVED_CACHE, PRETRAINED, perceived_table
from ...training.presets import TrainPreset
from ...training.recipes import _fit_linear, dense_stop_target, encode_all, stop_thresholds, train_policy
from ...training.run import git_commit, recorded_preset
from .aggregate import ROLLOUT_OPERATOR, collect_rollouts, open_aggregate
from .config import DAGGER_PRESETS, DaggerConfig, get_dagger_preset
from .evaluate import evaluate_round
from .perception import composed_entry, heads_record, is_composed, perception_round, require_image_policy
from .report import write_learning_curve, write_round_card

STATE = "dagger.json"
__all__ = ["DAGGER_PRESETS", "DaggerConfig", "get_dagger_preset", "run_dagger"]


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
