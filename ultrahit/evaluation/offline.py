"""``ultrahit evaluate-offline RUN --split val``: the paper's Table II on held-out subjects.

Per stage: Corrective Gate accuracy / precision / recall / F1 (corrective = positive), Adaptive
Corrector accuracy and macro precision / recall / F1 (on corrective frames), Stop Model accuracy
/ precision / recall / F1 against ``label.stop``. The single-frame (``T = 1``) and sequence
(``T = seq_len``) policies side by side, the paper's numbers beside ours, as markdown. Also the
sequence-length ablation (every trained ``T``) and confusion matrices as PNGs, the E2E
baseline's 13-way scores, and the copycat measurement: how often the composed hierarchy (gate
-> routine or corrector) repeats the previous action, against how often the expert does.

Writes ``RUN/offline/{table2.md, table2.json, ablation_seq_len.png, confusion_*.png}`` and
refreshes the run's model card.
"""
from __future__ import annotations

import io
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..core.atomic import atomic_write_bytes, atomic_write_json
from ..core.paths import resolve_recorded
from ..models import E2E_STOP_CLASS, load_pretrained
from ..models.io import CheckpointError
from ..training.data import FrameTable
from ..training.loop import pick_device
from ..training.metrics import binary_metrics, confusion, copycat_rate, macro_metrics
from ..training.presets import TrainPreset
from ..training.recipes import e2e_targets, encode_all, policy_samples, predict_policy
from ..training.report import write_card
from ..training.run import recorded_preset

ROUTINE_ACTION = {1: 0, 2: 10}  # Forward in stage 1, +Yaw in stage 2 (Standardized Path Executor)

#: The paper's Table II (stage -> row -> (acc, prec, rec, f1) per model), fractions.
PAPER_TABLE2 = {
    1: {"single": {"gate": (0.9507, 0.6937, 0.7315, 0.7121), "corrector": (0.8767, 0.9407, 0.7736, 0.8299)},
        "sequence": {"gate": (0.9604, 0.7805, 0.7915, 0.7860), "corrector": (0.9022, 0.9330, 0.7820, 0.8260)},
        "stop": (0.9328, 0.8494, 0.9298, 0.8878)},
    2: {"single": {"gate": (0.8451, 0.7062, 0.8947, 0.7893), "corrector": (0.6672, 0.4564, 0.6357, 0.5897)},
        "sequence": {"gate": (0.8807, 0.7652, 0.9105, 0.8316), "corrector": (0.7509, 0.7369, 0.6615, 0.6621)},
        "stop": (0.9320, 0.8469, 0.9089, 0.8768)},
}
KEYS = ("accuracy", "precision", "recall", "f1")


def _fmt(m: dict[str, float] | tuple[float, ...]) -> list[str]:
    vals = [m[k] for k in KEYS] if isinstance(m, dict) else list(m)
    return [f"{vals[0] * 100:.2f}%", f"{vals[1] * 100:.2f}%", f"{vals[2] * 100:.2f}%", f"{vals[3]:.4f}"]


def _png(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _confusion_png(m: np.ndarray, labels: list[str], title: str, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(1.2 + 0.45 * len(labels), 1.0 + 0.45 * len(labels)))
    norm = m / np.maximum(m.sum(1, keepdims=True), 1)
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    for i in range(len(labels)):
        for j in range(len(labels)):
            if m[i, j]:
                ax.text(j, i, str(m[i, j]), ha="center", va="center", fontsize=7,
                        color="white" if norm[i, j] > 0.5 else "black")
    ax.set_xticks(range(len(labels)), labels, rotation=60, fontsize=7)
    ax.set_yticks(range(len(labels)), labels, fontsize=7)
    ax.set(xlabel="predicted", ylabel="expert", title=title)
    fig.tight_layout()
    _png(fig, path)


def evaluate_offline(run: Path, split: str = "val", data: Path | None = None) -> dict[str, Any]:
    """Evaluate every trained model of ``run`` on ``split``; returns the results and markdown."""
    if split == "test":
        raise ValueError("test subjects are kept for closed-loop trials; evaluate offline on val (or train)")
    run = Path(run)
    if not (run / "run.json").is_file():
        raise CheckpointError(f"{run} is not a training run (run.json is missing); train one with `ultrahit train`")
    info = json.loads((run / "run.json").read_text())
    preset = recorded_preset(info, run)
    torch.set_num_threads(preset.threads)
    device = pick_device(preset.device)
    root = data or resolve_recorded(info["dataset"])
    table = FrameTable.load(root, preset.img_size, tuple(info["source_size"]), inputs=preset.inputs,
                            stage_masked=preset.stage_features)
    images = table
    composed = isinstance(info.get("composed"), dict)
    if composed:
        # The heads of a composed run read the state its perception estimates from the image:
        # score them on those estimates (what the policy runs on), not on the exact state.
        images = FrameTable.load(root, preset.img_size, tuple(info["source_size"]))
        est = _estimated_state(run, table, device)
        if preset.stage_features:  # as the policy masks them at run time
            from ..policies.expert_rule import mask_other_stage
            est = mask_other_stage(est, table.stage)
        table = replace(table, frames=est)
    outdir = run / "offline"
    outdir.mkdir(exist_ok=True)
    from ..core.actions import ACTIONS
    names = [a.name for a in ACTIONS]
    feats = None
    if (run / "stop" / "pretrained_model" / "config.json").is_file():
        stop = load_pretrained(run / "stop" / "pretrained_model").to(device)
        if preset.heads.shared_encoder:
            feats = encode_all(stop.encoder, table, device)
    else:
        stop = None
    res: dict[str, Any] = {"split": split, "stages": {}, "ablation": {}, "copycat": {},
                           "inputs": "perception estimates" if composed else preset.inputs}
    for s in (1, 2):
        st: dict[str, Any] = {}
        idx = table.indices(split, s)
        if stop is not None:
            with torch.no_grad():
                f = (feats[torch.from_numpy(idx).to(device)] if feats is not None
                     else stop.encode(table.tensor(idx, device)))
                pred = stop(f, torch.from_numpy(table.stage[idx]).to(device)).argmax(-1).cpu().numpy()
            st["stop"] = binary_metrics(table.stop[idx], pred)
            # The paper's stop labels mark every frame with the target view on screen (its stop
            # accuracy is 93 %, so positives are common); label.stop marks one frame per stage.
            # Also score against "target view on screen": view score at or above the lowest
            # score the expert stopped at on train (recorded with the Stop Model), or label.stop.
            thr = json.loads((run / "stop" / "pretrained_model" / "train_config.json").read_text())["stop_thresholds"]
            on_screen = ((table.view_scores[idx, s - 1] >= float(thr[str(s)] if str(s) in thr else thr[s]))
                         | (table.stop[idx] == 1))
            st["stop_view"] = binary_metrics(on_screen.astype(int), pred)
            _confusion_png(confusion(table.stop[idx], pred, 2), ["continue", "stop"],
                           f"Stop Model, stage {s} ({split})", outdir / f"confusion_stop_s{s}.png")
        preds: dict[tuple[str, int], tuple[Any, np.ndarray, np.ndarray]] = {}
        for task in ("gate", "corrector"):
            for T in preset.lengths:
                folder = run / f"{task}_s{s}_T{T}" / "pretrained_model"
                if not (folder / "config.json").is_file():
                    continue
                model = load_pretrained(folder).to(device)
                ws, y = policy_samples(table, task, split, s, T)
                logits = predict_policy(model, table, ws, device, feats if model.config.encoder_ref else None)
                p = logits.argmax(-1)
                m = binary_metrics(y, p) if task == "gate" else macro_metrics(y, p, 12)
                res["ablation"].setdefault(f"{task}_s{s}", {})[T] = m
                preds[(task, T)] = (ws, y, p)
                if T in (1, preset.seq_len):
                    st[f"{task}_T{T}"] = m
                    labels = ["routine", "corrective"] if task == "gate" else names
                    k = 2 if task == "gate" else 12
                    _confusion_png(confusion(y, p, k), labels, f"{task}, stage {s}, T={T} ({split})",
                                   outdir / f"confusion_{task}_s{s}_T{T}.png")
        for T in (1, preset.seq_len):
            if ("gate", T) in preds and ("corrector", T) in preds:
                res["copycat"][f"s{s}_T{T}"] = _copycat(table, preds, T, s, run, device, feats, split)
        res["stages"][s] = st
    if (run / "e2e" / "pretrained_model" / "config.json").is_file():
        e2e = load_pretrained(run / "e2e" / "pretrained_model").to(device)
        for s in (1, 2):
            idx = table.indices(split, s)
            with torch.no_grad():
                logits = torch.cat([e2e(images.tensor(idx[lo:lo + 256], device),
                                        torch.from_numpy(table.stage[idx[lo:lo + 256]]).to(device))[0]
                                    for lo in range(0, len(idx), 256)]).argmax(-1).cpu().numpy()
            y = e2e_targets(table, idx)
            res["stages"][s]["e2e"] = {"13-way": macro_metrics(y, logits, 13),
                                       "stop": binary_metrics(y == E2E_STOP_CLASS, logits == E2E_STOP_CLASS),
                                       "gate": binary_metrics(_is_corrective(y, s), _is_corrective(logits, s))}
    res["markdown"] = _markdown(res, preset)
    atomic_write_bytes(outdir / "table2.md", res["markdown"].encode())
    atomic_write_json(outdir / "table2.json", {k: v for k, v in res.items() if k != "markdown"})
    _ablation_png(res, preset, outdir / "ablation_seq_len.png")
    if "command" in info:
        # Only an `ultrahit train` run's card is regenerated; a shipped model's or a DAgger
        # round's README is its own card (written by hand or by the round) and is left alone.
        write_card(run, info)
    return res


def _estimated_state(run: Path, state: FrameTable, device: torch.device, batch: int = 512) -> np.ndarray:
    """The state features the run's perception estimates from each frame of ``state`` (a table
    of the expert's state, its images read at the perception's own input size), with the
    measured features (force, stage steps, stage) kept from ``state``."""
    from ..policies.learned.run import load_perception
    perception = load_perception(run, device, torch.float32)
    if perception is None:
        raise CheckpointError(f"{run} is a composed run without perception/pretrained_model: its heads read the "
                              "state that model estimates")
    from ..training.perceived import estimated_features
    return estimated_features(state, perception, batch)


def _is_corrective(y: np.ndarray, stage: int) -> np.ndarray:
    return (y != ROUTINE_ACTION[stage]) & (y != E2E_STOP_CLASS)


def _copycat(table: FrameTable, preds: dict, T: int, s: int, run: Path, device: torch.device,
             feats: torch.Tensor | None, split: str) -> dict[str, float]:
    """Composed action of the hierarchy on every non-stop frame vs the expert's."""
    ws, gate_y, gate_p = preds[("gate", T)]
    model = load_pretrained(run / f"corrector_s{s}_T{T}" / "pretrained_model").to(device)
    corr = predict_policy(model, table, ws, device, feats if model.config.encoder_ref else None).argmax(-1)
    action = np.where(gate_p == 1, corr, ROUTINE_ACTION[s])
    target = table.action[ws.step]
    keep = target >= 0
    out = copycat_rate(ws.prev_action[keep], action[keep], target[keep])
    out["action_accuracy"] = float((action[keep] == target[keep]).mean())
    return out


def _markdown(res: dict[str, Any], preset: TrainPreset) -> str:
    T = preset.seq_len
    fed = (" The heads read the state the run's perception estimates from each frame."
           if res.get("inputs") == "perception estimates" else "")
    L = [f"Offline results on the **{res['split']}** subjects (ours) beside the paper's Table II. "
         "Gate and stop: corrective / stop positive; corrector: macro over its classes, corrective frames only."
         + fed, "",
         "| Stage | Method | Gate Acc. | Prec. | Rec. | F1 | Corr. Acc. | mPrec. | mRec. | mF1 "
         "| Stop Acc. | Prec. | Rec. | F1 |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    dash = ["–"] * 4
    for s in (1, 2):
        st, pp = res["stages"].get(s, {}), PAPER_TABLE2[s]
        stop = _fmt(st["stop"]) if "stop" in st else dash
        for label, key, tkey in (("Single-frame", "single", "T1"), (f"Ours (T={T})", "sequence", f"T{T}")):
            L.append(f"| {s} | {label} — paper | " + " | ".join(_fmt(pp[key]["gate"]) + _fmt(pp[key]["corrector"])
                                                            + _fmt(pp["stop"])) + " |")
            g, c = st.get(f"gate_{tkey}"), st.get(f"corrector_{tkey}")
            L.append(f"| {s} | **{label} — ours** | " + " | ".join((_fmt(g) if g else dash) + (_fmt(c) if c else dash)
                                                                + stop) + " |")
    if any("stop_view" in res["stages"].get(s, {}) for s in (1, 2)):
        L += ["", "Stop Model against *target view on screen* (view score at or above the expert's stop score, "
              "the paper's dense notion of a stop frame) instead of the single `label.stop` frame:", "",
              "| Stage | Acc. | Prec. | Rec. | F1 | positives |", "|---|---|---|---|---|---|"]
        for s in (1, 2):
            v = res["stages"].get(s, {}).get("stop_view")
            if v:
                L.append(f"| {s} | " + " | ".join(_fmt(v)) + f" | {v['positives']} of {v['n']} |")
    if any("e2e" in res["stages"].get(s, {}) for s in (1, 2)):
        L += ["", "E2E single-frame baseline (UltraBot-style; 13 classes = 12 motions + stop):", "",
              "| Stage | 13-way Acc. | mF1 | as gate F1 | as stop F1 |", "|---|---|---|---|---|"]
        for s in (1, 2):
            e = res["stages"].get(s, {}).get("e2e")
            if e:
                L.append(f"| {s} | {e['13-way']['accuracy'] * 100:.2f}% | {e['13-way']['f1']:.4f} | "
                         f"{e['gate']['f1']:.4f} | {e['stop']['f1']:.4f} |")
    if res["copycat"]:
        L += ["", "Copycat check (composed action: gate -> routine or corrector; frames with a previous action):", "",
              "| Stage / T | model repeats prev. | expert repeats prev. | action acc. | acc. where expert changes |",
              "|---|---|---|---|---|"]
        for k, c in res["copycat"].items():
            L.append(f"| {k} | {c['model_repeats'] * 100:.1f}% | {c['expert_repeats'] * 100:.1f}% | "
                     f"{c['action_accuracy'] * 100:.1f}% | {c['acc_when_expert_changes'] * 100:.1f}% |")
    L += ["", "Sequence-length ablation (F1 / mF1):", "",
          "| model | " + " | ".join(f"T={t}" for t in preset.lengths) + " |",
          "|---|" + "---|" * len(preset.lengths)]
    for k, byT in res["ablation"].items():
        L.append(f"| {k} | " + " | ".join(f"{byT[t]['f1']:.4f}" if t in byT else "–" for t in preset.lengths) + " |")
    return "\n".join(L) + "\n"


def _ablation_png(res: dict[str, Any], preset: TrainPreset, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, s in zip(axes, (1, 2)):
        for task, mk in (("gate", "o-"), ("corrector", "s-")):
            byT = res["ablation"].get(f"{task}_s{s}", {})
            Ts = sorted(byT)
            if Ts:
                ax.plot(Ts, [byT[t]["accuracy"] for t in Ts], mk, label=f"{task} accuracy")
                ax.plot(Ts, [byT[t]["f1"] for t in Ts], mk, alpha=0.5,
                        label=f"{task} {'F1' if task == 'gate' else 'mF1'}")
        ax.set(title=f"Stage {s}: sequence length", xlabel="T (frames)", xticks=list(preset.lengths), ylim=(0, 1))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"{res['split']} score")
    axes[1].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    _png(fig, path)
