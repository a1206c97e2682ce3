"""``ultrahit stop-refit``: refit the stage-2 Stop Model on the policy's own scans, against the
success test, with its operating point chosen by exact replay.

Why: the stage-2 stop decides Final-ICA, and a Stop Model trained on expert scans (and refit on
DAgger frames with the expert's stop labels) is under-confident on the good views the policy
reaches its own way and fires on some views that score 0: the policy passes the success test at
some stage-2 decision in far more scans than it stops on a passing view
(docs/experiments/runtime-guards.md).

How (:mod:`.stop_replay` has the traces and the replay):

1. roll the run's ``ultrahit`` policy out on train subjects (its runtime options, its stage-2
   stop switched off) and record every stage-2 decision's Stop Model features and the success
   test at that pose;
2. fit the stage-2 logit of the Stop Model's final layer on those frozen features (logistic
   regression, target = the success test, the environment's own Final-ICA criterion), the
   encoder and the stage-1 logits untouched, so the gates and correctors that share the
   encoder are unchanged;
3. choose the rule "stop once P >= threshold for ``consecutive`` decisions" that maximises the
   replayed Final-ICA on the train traces, and shift the logit's bias so that the rule's
   threshold becomes the runtime's stage-2 threshold (the policy's ``stop_threshold_s2``),
   and record the rule's ``stop_consecutive_s2`` in the run's ``run.json`` (``runtime``),
   which the policy reads: the new run needs no runtime option at all;
4. report the replay on val traces (the val check's scans) beside the run's own head, write the
   run folder with its card and a PNG, and run the closed-loop val check.
"""
from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..anatomy import Population
from ..core.atomic import atomic_write_json
from ..core.paths import recorded_path
from ..models import StopConfig, StopModel, load_pretrained, save_pretrained
from ..policies.learned.config import LearnedPolicyConfig
from ..policies.learned.run import resolve_run
from ..rollout.executors import Executor
from ..rollout.scan import check_counts
from ..training.run import git_commit
from .stop_replay import StopTrace, choose_rule, collect_traces, replay, threshold_grid, trace_jobs

STATE = "stop_refit.json"


@dataclass(frozen=True)
class StopRefitConfig:
    """How ``ultrahit stop-refit`` rolls out, fits and chooses.

    Attributes:
        train_subjects: train subjects rolled out (``None``: all of them).
        scans_per_subject: rollouts per train subject (start x motion conditions cycled).
        val_subjects: val subjects of the replay report and the closed-loop check (every
            condition, the DAgger round check's scans: the first ``val_subjects``).
        consecutive: the ``stop_consecutive_s2`` values the rule may use.
        weight_decay: L2 penalty of the logistic regression (on standardised features).
        epochs: passes of the logistic regression over the train decisions.
        workers: rollout processes.
        seed: seed of the rollout jobs and of the fit.
        closed_loop: run the closed-loop val check of the written run.
        max_scan_time_s: the scans' timeout (``None``: the environment's, 180 s; tests shorten it).
        fine_tune_epochs: 0: refit the Stop Model's stage-2 logits on its frozen features. More:
            also train a stage-2 Stop Model of its own (``stop_s2/``: the Stop Model's encoder and
            the refit logits as the start, fine-tuned on the traces' frames for this many
            epochs; every fifth train subject held out to pick the epoch and the rule), which
            the policy then asks in stage 2 while the gates and correctors keep their encoder.
        fine_tune_lr: its learning rate (Adam, cosine schedule).
        fine_tune_img_size: input side of that stage-2 Stop Model in pixels (``None``: the Stop
            Model's own). Larger than the shared encoder's (48 px in the ``cpu`` preset) lets it
            see the fine in-plane detail of the success test; the ResNet's convolutions start
            from the Stop Model's weights whatever the size, and the policy encodes each frame
            at this size once for it.
    """

    train_subjects: int | None = None
    scans_per_subject: int = 2
    val_subjects: int = 8
    consecutive: tuple[int, ...] = (1, 2, 3)
    weight_decay: float = 1e-3
    epochs: int = 100
    workers: int = 2
    seed: int = 0
    closed_loop: bool = True
    max_scan_time_s: float | None = None
    fine_tune_epochs: int = 0
    fine_tune_lr: float = 3e-4
    fine_tune_img_size: int | None = None

    def __post_init__(self) -> None:
        if self.train_subjects is not None and self.train_subjects < 1:
            raise ValueError(f"train_subjects must be at least 1 (or None: all), got {self.train_subjects}")
        for k, lo in (("scans_per_subject", 1), ("val_subjects", 0), ("epochs", 1)):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{k} must be an integer of at least {lo}, got {v!r}")
        check_counts(workers=self.workers)
        if self.fine_tune_epochs < 0 or self.fine_tune_lr <= 0:
            raise ValueError("fine_tune_epochs must be >= 0 and fine_tune_lr > 0")
        if self.fine_tune_img_size is not None and not 32 <= self.fine_tune_img_size <= 512:
            raise ValueError(f"fine_tune_img_size must be in 32..512 pixels (or None: the Stop Model's), "
                             f"got {self.fine_tune_img_size}")
        if not self.consecutive or any(not 1 <= k <= 10 for k in self.consecutive):
            raise ValueError(f"consecutive must list values in 1..10, got {self.consecutive!r}")


def _rows(traces: Sequence[StopTrace], field: str = "features") -> tuple[np.ndarray, np.ndarray]:
    """The rows at which the Stop Model is asked, over every trace: ``field`` (features or
    images) and the success test."""
    asked = [t for t in traces if len(t.reached)]
    if any(getattr(t, field) is None for t in asked):
        raise ValueError(f"these traces were recorded without {field}; fine-tuning needs them (a fresh OUT.traces/)")
    if not asked:
        return np.zeros((0, 0), np.float32), np.zeros(0, bool)
    return (np.concatenate([getattr(t, field)[t.decided()] for t in asked]),
            np.concatenate([t.reached[t.decided()] for t in asked]))


def fit_logit(X: np.ndarray, y: np.ndarray, weight_decay: float, epochs: int,
              seed: int = 0) -> tuple[np.ndarray, float]:
    """Logistic regression ``P(reached) = sigmoid(w . x + b)`` on raw features; returns ``(w, b)``.
    Features are standardised for the fit (then folded back), so one penalty suits every width."""
    if len(y) == 0 or y.all() or not y.any():
        raise ValueError(f"the train traces hold {int(y.sum())} passing decisions of {len(y)}: both classes "
                         f"are needed (more train subjects, or a policy that reaches the ICA view)")
    g = torch.Generator().manual_seed(seed)
    mu, sd = X.mean(0), X.std(0) + 1e-6
    Xt = torch.from_numpy(((X - mu) / sd).astype(np.float32))
    yt = torch.from_numpy(y.astype(np.float32))
    lin = torch.nn.Linear(X.shape[1], 1)
    opt = torch.optim.Adam(lin.parameters(), lr=3e-3, weight_decay=weight_decay)
    for _ in range(epochs):
        perm = torch.randperm(len(Xt), generator=g)
        for i in range(0, len(Xt), 512):
            b = perm[i:i + 512]
            loss = F.binary_cross_entropy_with_logits(lin(Xt[b])[:, 0], yt[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
    w = lin.weight.detach().numpy()[0] / sd
    return w.astype(np.float64), float(lin.bias.detach().item() - float(w @ mu))


def _probs(traces: Sequence[StopTrace], w: np.ndarray, b: float) -> list[np.ndarray]:
    return [1.0 / (1.0 + np.exp(-(t.features.astype(np.float64) @ w + b))) if len(t.reached) else np.zeros(0)
            for t in traces]


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def copy_run(src: Path, dst: Path) -> Path:
    """Copy the run folder ``src`` to ``dst.partial`` (renamed to ``dst`` by the caller once complete)."""
    if dst.exists():
        raise FileExistsError(f"{dst} already exists; choose another --out (nothing was overwritten)")
    tmp = dst.with_name(dst.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("closed_loop", "*.partial", "training_state"))
    return tmp


def set_stage2_logits(run: Path, w: np.ndarray, b: float) -> None:
    """Replace the Stop Model's stage-2 logits of the run folder ``run`` by ``(0, w . f + b)``
    (softmax over them is ``sigmoid(w . f + b)``), in the weights' own dtype."""
    folder = run / "stop" / "pretrained_model"
    model = load_pretrained(folder, expected_type=StopModel.model_type)
    dtype = model.head.weight.dtype
    with torch.no_grad():
        s2 = slice(2, 4)  # stage 2's two logits
        model.head.weight[s2] = torch.from_numpy(np.stack([np.zeros_like(w), w])).to(dtype)
        model.head.bias[s2] = torch.tensor([0.0, b], dtype=dtype)
    tc_path = folder / "train_config.json"
    tc = json.loads(tc_path.read_text()) if tc_path.is_file() else {}
    save_pretrained(model, folder, {**tc, "stop_head_s2": "logistic regression on the policy's own stage-2 decisions, "
                                                          "target = the success test (ultrahit stop-refit)"})


@torch.no_grad()
def model_probs(model: StopModel, traces: Sequence[StopTrace], device: torch.device,
                batch: int = 512) -> list[np.ndarray]:
    """P(stop) of a stage-2 Stop Model on every row of every trace (from the traces' images)."""
    model.eval()
    out = []
    for t in traces:
        if not len(t.reached):
            out.append(np.zeros(0))
            continue
        ps = []
        for lo in range(0, len(t.images), batch):
            x = torch.from_numpy(t.images[lo:lo + batch]).to(device).float().div_(255.0)[:, None]
            logits = model(x, torch.full((len(x),), 2, device=device)).float()
            ps.append(torch.softmax(logits, -1)[:, 1].cpu().numpy())
        out.append(np.concatenate(ps))
    return out


def fine_tune_stage2(train: Sequence[StopTrace], hold: Sequence[StopTrace], source: StopModel, w: np.ndarray,
                     b: float, cfg: StopRefitConfig, folder: Path, consecutive: Sequence[int],
                     log: Callable[[str], None] = print) -> StopModel:
    """A stage-2 Stop Model of its own: ``source``'s encoder and the refit logits as the start,
    fine-tuned on the train traces' frames (target: the success test); the epoch with the best
    replayed Final-ICA on ``hold`` is kept (``folder/pretrained_model``; resumable)."""
    from ..training.loop import FitSpec, fit, pick_device
    from ..training.recipes import augment
    device = pick_device("auto")
    images, reached = _rows(train, "images")
    enc = replace(source.config.encoder, img_size=int(images.shape[-1]))
    model = StopModel(StopConfig(enc, num_stages=1, aux_dims=0, dropout=source.config.dropout))
    model.encoder.load_state_dict({k: v.float() for k, v in source.encoder.state_dict().items()})
    with torch.no_grad():
        model.head.weight.copy_(torch.from_numpy(np.stack([np.zeros_like(w), w])).float())
        model.head.bias.copy_(torch.tensor([0.0, b]))
    y = torch.from_numpy(reached.astype(np.int64))
    batch = 128
    two = torch.full((batch,), 2)

    def step(net: torch.nn.Module, idx: np.ndarray) -> tuple[torch.Tensor, int, int]:
        x = augment(torch.from_numpy(images[idx]).float().div_(255.0)[:, None]).to(device)
        logits = net(x, two[: len(idx)].to(device))
        t = y[idx].to(device)
        return F.cross_entropy(logits.float(), t), int((logits.argmax(-1) == t).sum()), len(idx)

    def validate(m: torch.nn.Module) -> dict[str, float]:
        probs = model_probs(m, hold, device)
        thr, k, res = choose_rule(hold, probs, consecutive)
        return {"replay_final_ica": res.final_ica / max(res.n, 1), "threshold": thr, "consecutive": k}

    spec = FitSpec("stop_s2", folder, len(images), cfg.fine_tune_epochs, batch, cfg.fine_tune_lr, 1e-3, 1e-6,
                   seed=cfg.seed, select="replay_final_ica",
                   train_config={"model": "stop_s2",
                                 "trained_on": "the policy's own stage-2 traces (ultrahit stop-refit)",
                                 "target": "the success test (ica_longitudinal)", "frames": int(len(images)),
                                 "hold_traces": len(hold)})
    resume = (folder / "training_state" / "latest.json").is_file()
    fit(model, spec, step, validate, device, resume, None, log)
    return load_pretrained(folder / "pretrained_model", expected_type=StopModel.model_type)


def replay_table(rows: dict[str, dict[str, Any]]) -> str:
    """Markdown table of replayed Final-ICA per head and split."""
    lines = [
        "| stage-2 stop | rule | split | Final-ICA (replayed) | never fired | fired on a failing view | reachable |",
        "|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        for split in ("train", "val"):
            if split in r:
                x = r[split]
                lines.append(f"| {name} | P >= {r['threshold']:.3f} x {r['consecutive']} | {split} | "
                             f"{x['final_ica']}/{x['n']} | {x['never']} | {x['wrong']} | {x['reachable']} |")
    return "\n".join(lines)


def plot_replay(path: Path, curves: dict[str, dict[int, list[int]]], n: int, reachable: int,
                split: str = "val") -> None:
    """Replayed Final-ICA of ``n`` traces against the threshold, per head and ``consecutive``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 4.2))
    grid = threshold_grid()
    dashes = ["-", "--", ":", "-."]
    for c, (name, per_k) in enumerate(curves.items()):
        for j, (k, ys) in enumerate(per_k.items()):
            ax.plot(grid, np.array(ys) / max(n, 1) * 100, dashes[j % len(dashes)], color=f"C{c}",
                    label=f"{name}, {k} in a row")
    ax.axhline(reachable / max(n, 1) * 100, color="k", lw=0.8, label="a perfect stop (reachable)")
    ax.set_xlabel("stage-2 stop threshold (each head's own probability)")
    ax.set_ylabel(f"replayed Final-ICA, % of {n} {split} scans")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_stop_refit(run: str | Path | None, out: str | Path, cfg: StopRefitConfig = StopRefitConfig(),
                   population: Population | None = None, progress: bool = True,
                   log: Callable[[str], None] = print, executor: Executor | None = None) -> dict[str, Any]:
    """Roll out, fit, choose, write ``out`` (a run folder) and report; resumable (the traces are
    kept per scan under ``out.traces/``). The scans run on ``executor`` (a Dask cluster, say),
    else in ``cfg.workers`` local processes (the run folder must be at the same path on its workers)."""
    src = resolve_run(run)
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists; choose another --out (nothing was overwritten)")
    pop = population or Population()
    work = out.with_name(out.name + ".traces")
    t0 = time.time()
    train_ids = pop.split("train")[: cfg.train_subjects]
    val_ids = pop.split("val")[: cfg.val_subjects]
    source = load_pretrained(src / "stop" / "pretrained_model", expected_type=StopModel.model_type)
    if cfg.fine_tune_epochs and source.encoder.privileged:
        raise ValueError(f"{src}'s Stop Model reads the expert's state (a state or composed run), not the image: "
                         "a stage-2 Stop Model cannot be fine-tuned from its encoder; refit its stage-2 head "
                         "(fine_tune_epochs=0) or give a run whose Stop Model reads the image")
    image_size = (cfg.fine_tune_img_size or source.config.encoder.img_size) if cfg.fine_tune_epochs else None
    kw = {"population": pop, "workers": cfg.workers, "progress": progress, "max_scan_time_s": cfg.max_scan_time_s,
          "image_size": image_size, "executor": executor}
    train = collect_traces(src, trace_jobs("train", train_ids, cfg.scans_per_subject, cfg.seed), work / "train",
                           desc="train traces", **kw)
    val = collect_traces(src, trace_jobs("val", val_ids), work / "val", desc="val traces", **kw) if val_ids else []
    t_roll = time.time() - t0
    X, y = _rows(train)
    w, b = fit_logit(X, y, cfg.weight_decay, cfg.epochs, cfg.seed)
    probs = {"run's own head": {"train": [t.stop_prob for t in train], "val": [t.stop_prob for t in val]},
             "refit head": {"train": _probs(train, w, b), "val": _probs(val, w, b)}}
    rows: dict[str, dict[str, Any]] = {}
    for name, p in probs.items():
        thr, k, res_tr = choose_rule(train, p["train"], cfg.consecutive)
        rows[name] = {"threshold": thr, "consecutive": k, "train": res_tr.to_dict()}
        if val:
            rows[name]["val"] = replay(val, p["val"], thr, k).to_dict()
    op = LearnedPolicyConfig().stop_threshold_s2 or LearnedPolicyConfig().stop_threshold
    tmp = copy_run(src, out)
    if cfg.fine_tune_epochs:
        # Every fifth train subject is held out: the epoch and the rule are chosen on scans the
        # model did not learn from (on its own train frames it is over-confident).
        held = set(train_ids[::5])
        fit_tr = [t for t in train if t.job.subject_id not in held]
        hold = [t for t in train if t.job.subject_id in held]
        ft = fine_tune_stage2(fit_tr, hold, source, w, b, cfg, work / "stop_s2", cfg.consecutive, log)
        device = next(ft.parameters()).device
        p = {"train": model_probs(ft, hold, device), "val": model_probs(ft, val, device)}
        probs["stage-2 Stop Model"] = p
        thr, k, res_h = choose_rule(hold, p["train"], cfg.consecutive)
        own = rows["run's own head"]
        # The same held-out scans under the run's own head, for a like-for-like comparison (its
        # rule was chosen on all train traces, the held-out ones included: if anything, optimistic).
        rows["run's own head, held-out train"] = {
            "threshold": own["threshold"], "consecutive": own["consecutive"],
            "train": replay(hold, [t.stop_prob for t in hold], own["threshold"], own["consecutive"]).to_dict()}
        name = "stage-2 Stop Model"
        rows[name] = {"threshold": thr, "consecutive": k, "train": res_h.to_dict(), "rule_chosen_on": "held-out train"}
        if val:
            rows[name]["val"] = replay(val, p["val"], thr, k).to_dict()
        chosen = rows[name]
        shift = _logit(op) - _logit(thr)
        with torch.no_grad():
            ft.head.bias[1] += shift
        tc = json.loads((work / "stop_s2" / "pretrained_model" / "train_config.json").read_text())
        save_pretrained(ft.cpu().float(), tmp / "stop_s2" / "pretrained_model",
                        {**tc, "bias_shift": shift, "operating_threshold": op,
                         "rule": {"threshold": thr, "consecutive": k}})
    else:
        chosen = rows["refit head"]
        shift = _logit(op) - _logit(chosen["threshold"])
        set_stage2_logits(tmp, w, b + shift)
    tmp.rename(out)
    run_json = out / "run.json"
    meta = json.loads(run_json.read_text()) if run_json.is_file() else {}
    commit = git_commit()
    meta["stop_refit"] = {"source_run": recorded_path(src), "commit": commit, "replay": rows}
    # What the policy reads: the rule's decisions in a row (its threshold is the runtime's own).
    meta["runtime"] = {**meta.get("runtime", {}), "stop_consecutive_s2": chosen["consecutive"]}
    atomic_write_json(run_json, meta)
    state: dict[str, Any] = {
        "source_run": recorded_path(src), "config": asdict(cfg), "commit": commit,
        "train": {"scans": len(train), "decisions": int(len(y)), "passing": int(y.sum())},
        "val": {"scans": len(val)}, "rollout_s": round(t_roll, 1), "replay": rows,
        "operating_threshold": op, "bias_shift": shift,
        "mode": "stage-2 Stop Model" if cfg.fine_tune_epochs else "refit head",
        "runtime": {"stop_threshold_s2": op, "stop_consecutive_s2": chosen["consecutive"]},
    }
    if val:
        curves = {name: {k: [replay(val, p["val"], float(t), k).final_ica for t in threshold_grid()]
                         for k in cfg.consecutive} for name, p in probs.items()}
        plot_replay(out / "stop_refit.png", curves, len(val), sum(bool(t.reached.any()) for t in val))
    if cfg.closed_loop and val_ids:
        from ..env import EnvConfig, ScanEnv
        from .dagger.evaluate import val_scans
        env = ScanEnv(EnvConfig(max_scan_time_s=cfg.max_scan_time_s)) if cfg.max_scan_time_s else None
        res = val_scans(out, [pop.subject(s) for s in val_ids], {}, workers=1 if env is not None else cfg.workers,
                        progress=progress, env=env, executor=None if env is not None else executor)
        state["closed_loop_val"] = {"n": len(res), "final_ica": int(sum(r.final_ica for r in res)),
                                    "pass_ica": int(sum(r.pass_ica for r in res)),
                                    "scan_time_s": float(np.mean([r.scan_time_s for r in res])),
                                    "corrections": float(np.mean([r.corrections for r in res]))}
    state["seconds"] = round(time.time() - t0, 1)
    atomic_write_json(out / STATE, state)
    (out / "STOP_REFIT.md").write_text(card(state))
    readme = out / "README.md"
    head = readme.read_text().rstrip() + "\n\n" if readme.is_file() else ""
    readme.write_text(head + card(state).replace("# Stage-2", "## Stage-2", 1))
    log(replay_table(rows))
    return state


def card(state: dict[str, Any]) -> str:
    """The refit's model-card section (``STOP_REFIT.md`` in the run folder)."""
    rt = state["runtime"]
    fine_tuned = state.get("mode") == "stage-2 Stop Model"
    lines = [
        "# Stage-2 Stop Model refit on the policy's own scans (`ultrahit stop-refit`)", "",
        f"Source run: `{state['source_run']}` (commit {state['commit']}). "
        "The encoder, the gates and the correctors are "
        "the source run's; " + ("a stage-2 Stop Model of its own (`stop_s2/`) was added." if fine_tuned
                                else "only the Stop Model's stage-2 logits changed."), "",
        f"- Train traces: {state['train']['scans']} scans of the source policy with its stage-2 stop off, "
        f"{state['train']['decisions']} stage-2 decisions, {state['train']['passing']} on a view passing the "
        f"success test (rollouts {state['rollout_s']:.0f} s in this run; traces already under `OUT.traces/` "
        "are loaded, not rolled out again).",
        ("- Fit: the Stop Model's encoder and the refit logits fine-tuned on the traces' frames, target = the success "
         "test; the epoch and the rule chosen on held-out train subjects by replayed Final-ICA"
         if fine_tuned else "- Fit: logistic regression on the frozen features, target = the success test; the rule "
                            "chosen on the train traces by replayed Final-ICA")
        + f"; the bias shifted by {state['bias_shift']:+.3f} so that the rule's threshold is the runtime's stage-2 "
          f"threshold {state['operating_threshold']}.",
        f"- Runtime: `stop_threshold_s2 = {rt['stop_threshold_s2']}` (the policy's default) and "
        f"`stop_consecutive_s2 = {rt['stop_consecutive_s2']}` (in `run.json` `runtime`, which the policy reads).", "",
        "Replay (exact up to the stop: the gates and correctors never read the Stop Model):", "",
        replay_table(state["replay"]), ""]
    cl = state.get("closed_loop_val")
    if cl:
        lines += [f"Closed-loop val check ({cl['n']} scans, the DAgger round check's): "
                  f"Final-ICA {cl['final_ica']}/{cl['n']}, "
                  f"Pass-ICA {cl['pass_ica']}/{cl['n']}, {cl['scan_time_s']:.1f} s per scan, "
                  f"{cl['corrections']:.1f} corrections.", ""]
    lines += ["![replayed val Final-ICA against the threshold](stop_refit.png)", ""]
    return "\n".join(lines)
