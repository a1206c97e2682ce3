"""Model cards (``README.md``) and training-curve PNGs: of a run (``ultrahit train``) and of a
pre-trained encoder (``ultrahit pretrain``)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..core.atomic import atomic_write_bytes
from ..core.paths import recorded_path
from ..models.families import families
from .presets import CPU_DEVIATIONS, read_preset


def _rows(path: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.is_file() else []


def _png(fig: Any, path: Path) -> Path:
    import io

    import matplotlib.pyplot as plt
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def write_curves(run: Path, names: list[str]) -> Path | None:
    """``curves.png``: train loss and the selection metric on val, per epoch, for every model."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = [n for n in names if (run / n / "metrics.jsonl").is_file()]
    if not names:
        return None
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    for n in names:
        rows = _rows(run / n / "metrics.jsonl")
        ep = [r["epoch"] for r in rows]
        a.plot(ep, [r["train_loss"] for r in rows], label=n)
        b.plot(ep, [r.get("val_f1", float("nan")) for r in rows], label=n)
    a.set(title="train loss", xlabel="epoch", yscale="log")
    b.set(title="val F1 (gate / stop: positive class; corrector / e2e: macro)", xlabel="epoch", ylim=(0, 1))
    b.legend(fontsize=6, ncol=2, loc="lower right")
    return _png(fig, run / "curves.png")


def _family_lines(s: dict[str, Any], lengths: tuple[int, ...]) -> list[str]:
    """One line per model family of the run (those with a recorded model), from the family table."""
    have = set(s.get("models", {}))
    lines = [f"- `{f.name}`: {f.description}" for f in families().values() if have & set(f.folder_names(lengths))]
    return ["## Model families", "", *lines, ""] if lines else []


def write_card(run: Path, s: dict[str, Any]) -> Path:
    """The model card: command, commit, dataset fingerprint, preset, wall time, metrics, deviations."""
    p = s["preset"]
    preset = read_preset(p)
    total = sum(t["wall_s"] for t in s.get("timings", {}).values())
    L = [f"# UltraHiT run `{run.name}` (preset `{preset.name}`)", "",
         "Models of the UltraHiT hierarchy (Stop Model, Corrective Gate, Adaptive Corrector per stage and "
         "window length) and the E2E single-frame baseline, trained from scratch on simulated expert scans.", "",
         f"- command: `{s['command']}`", f"- commit: `{s['commit']}`",
         f"- dataset: `{s['dataset']}` (fingerprint `{s['dataset_fingerprint']}`, "
         f"images {s['source_size'][0]}x{s['source_size'][1]})",
         f"- subjects: train {len(s['subjects'].get('train', []))}, val {len(s['subjects'].get('val', []))} "
         f"(test subjects are never loaded)",
         f"- training wall time (sum over models): {total:.0f} s; "
         f"peak resident memory {s.get('peak_rss_mb', 0):.0f} MiB", "",
         *_family_lines(s, preset.lengths),
         "## Design", "",
         "- Stop Model: one ResNet + linear layer for both stages, conditioned on the stage (two logits per "
         "stage, the known stage picks its pair): the scarce positives of both stages train one encoder.",
         "- Corrector trained on corrective frames only (label.gate == 1); gate on every frame of its stage; "
         "one gate and one corrector per stage; windows restart at the stage change.",
         ]
    if preset.inputs == "expert_state":
        L.append("- Privileged decision ceiling: every model reads the expert's state features "
                 "(`label.expert_state`, exact, from the simulator) in place of an image encoder's; the "
                 "\"encoder\" passes them through unchanged. It can never scan a patient: it bounds what an "
                 "image encoder could give these heads.")
    elif preset.heads.shared_encoder:
        L.append("- The gate and corrector use the Stop Model's encoder **frozen**, on features cached once per "
                 "frame; that encoder was pre-trained on the stop label plus privileged auxiliary targets "
                 f"(view scores, d1..d6, stage, gate; weight {preset.stop.aux_weight}). Its auxiliary head is "
                 "training-only.")
    if preset.stop.init_encoder:
        L.append(f"- The Stop Model's encoder started from `{preset.stop.init_encoder}` (`ultrahit pretrain`: "
                 f"privileged multi-task targets){' and stayed frozen' if preset.stop.freeze_encoder else ''}.")
    imb = s.get("models", {}).get("stop", {}).get("imbalance")
    if imb:
        L += ["", "## Stop-label imbalance (final layer refit on frozen features, val F1)", "",
              "| method | F1 | precision | recall |", "|---|---|---|---|"]
        for k, r in imb["methods"].items():
            L.append(f"| {k}{' **(kept)**' if k == imb['chosen'] else ''} | {r['f1']:.3f} | {r['precision']:.3f} "
                     f"| {r['recall']:.3f} |")
    L += ["", "## Validation metrics of the saved models", "",
          "| model | epoch | accuracy | precision | recall | F1 | wall s | samples/s | peak RSS MiB |",
          "|---|---|---|---|---|---|---|---|---|"]
    for name, m in sorted(s.get("models", {}).items()):
        # (a DAgger round's run.json lists each model's metrics directly, not under "best")
        b, t = (m.get("best", m) if isinstance(m, dict) else {}), s.get("timings", {}).get(name, {})
        if not b or not all(k in b for k in ("accuracy", "precision", "recall", "f1")):
            continue
        L.append(f"| {name} | {b.get('epoch', '')} | {b['accuracy']:.3f} | {b['precision']:.3f} | {b['recall']:.3f} | "
                 f"{b['f1']:.3f} | {t.get('wall_s', '')} | {t.get('samples_per_s', '')} | {t.get('peak_rss_mb', '')} |")
    table2 = run / "offline" / "table2.md"
    if table2.is_file():
        L += ["", "## Offline evaluation (Table II)", "", table2.read_text()]
    if preset.name != "paper":
        L += ["", "## Deviations from the paper's recipe", ""]
        deviations = {"cpu": CPU_DEVIATIONS,
                      "state": ("the cpu preset's heads and optimiser, fed the expert's state in place of images "
                                "(a diagnostic; the paper has no such model)",),
                      "tiny": ("tiny test preset: every size reduced",)}
        L += [f"- {d}" for d in deviations.get(preset.name, (f"preset {preset.name!r}: see its settings below",))]
    L += ["", "## Preset", "", "```json", json.dumps(p, indent=1), "```", ""]
    atomic_write_bytes(run / "README.md", "\n".join(L).encode())
    return run / "README.md"


# ----------------------------------------------------------------------------- ultrahit pretrain

def write_pretrain_curves(out: Path) -> Path:
    """``curves.png`` of an encoder pre-training: train / val loss and the val R² of every
    regression target per epoch."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = _rows(out / "metrics.jsonl")
    ep, keys = [r["epoch"] for r in rows], sorted({k for r in rows for k in r if k.startswith("val_r2.")})
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    a.plot(ep, [r["train_loss"] for r in rows], label="train (augmented)")
    a.plot(ep, [r.get("val_loss") for r in rows], label="val")
    a.set(title="loss", xlabel="epoch", yscale="log")
    a.legend()
    for k in keys:
        b.plot(ep, [float("nan") if r.get(k) is None else r[k] for r in rows], lw=0.8, label=k[7:])
    b.plot(ep, [r["val_state_r2"] for r in rows], "k", lw=2.5, label="mean (state, each >= -1)")
    b.set(title="val R²", xlabel="epoch", ylim=(-0.5, 1))
    b.legend(fontsize=6, ncol=2, loc="lower right")
    return _png(fig, out / "curves.png")


def write_pretrain_card(out: Path, s: dict[str, Any]) -> Path:
    """The card of an encoder pre-training (the summary ``s`` of ``pretrain.json``): command, commit,
    data fingerprints, wall time, the val table per target, the curves."""
    c, v, rows = s["config"], s["val"], _rows(out / "metrics.jsonl")
    f = lambda x: "" if x is None else f"{x:.3f}"  # noqa: E731
    train_s, sps = sum(r["train_s"] for r in rows), [r["samples_per_s"] for r in rows]
    L = [f"# Encoder pre-trained on privileged targets: `{out.name}` (preset `{c['name']}`)", "",
         "An image encoder and a multi-task head trained on what the simulator knows exactly (the expert's state "
         "features, the view scores, the success test, the stage); afterwards only the encoder is used, by a Stop "
         "Model started from it. Targets, masks and augmentation: `ultrahit/training/pretrain.py`.", "",
         f"- command: `{s['command']}`", f"- commit: `{s['commit']}`",
         f"- encoder: `{c['encoder']}` at {c['img_size']} px ({s['params'] / 1e6:.2f} M parameters); head: "
         f"{'linear' if not c['hidden'] else str(c['hidden']) + ' hidden units'}",
         f"- saved epoch: {s['best_epoch']} of {len(rows)}, by the val mean R² of the state features",
         f"- wall time: training {train_s:.0f} s over all calls, this call {s['wall_s_last_call']:.0f} s; "
         f"{sum(sps) / max(len(sps), 1):.0f} training frames/s", "",
         "| dataset | fingerprint | train frames | val frames | success test |", "|---|---|---|---|---|",
         *[f"| `{r['path']}` | `{r['fingerprint']}` | {r['train_frames']} | {r['val_frames']} | "
           f"{'yes' if r['success_test'] else 'no'} |" for r in s["datasets"]],
         "", "A Stop Model (and so the run's shared encoder) starts from it with:", "", "```bash",
         f"ultrahit train --data D --preset cpu --out runs/NAME --set stop.encoder={c['encoder']} "
         f"--set img_size={c['img_size']} --set stop.init_encoder={recorded_path(out)}  "
         "# --set stop.freeze_encoder=true: head only", "```", "",
         *(["or, for heads that read this head's estimates of the targets (frozen):", "", "```bash",
            f"ultrahit train --data D --preset cpu --out runs/NAME --set stop.encoder=estimated_state "
            f"--set img_size={c['img_size']} --set stop.init_encoder={recorded_path(out)} "
            "--set stop.freeze_encoder=true", "```", ""] if c["encoder"] == "resnet_cifar" and not c["hidden"] else []),
         "## Validation (val subjects, saved epoch)", "",
         "Each state feature counts on the frames of its stage. Sign accuracy: on frames whose error is beyond the "
         "rule's tolerance, how often the prediction has its sign (the direction to correct). An empty R²: the "
         "target is constant on these frames.", "",
         "| target | frames | R² | sign accuracy | accuracy |", "|---|---|---|---|---|"]
    for n in (t.split(":", 1)[1] for t in s["target_names"] if t.startswith("state:")):
        L.append(f"| state `{n}` | {int(v[f'n.{n}'] or 0)} | {f(v.get(f'r2.{n}'))} | {f(v.get(f'sign.{n}'))} "
                 f"| {f(v.get(f'acc.{n}'))} |")
    L += [f"| view score, stage {k} | all | {f(v[f'r2.view_score_stage{k}'])} | | |" for k in (1, 2)]
    succ = (f"{f(v['acc.success'])} (F1 {f(v['f1.success'])})" if v["n.success"] else "no label.success in the data")
    L += [f"| success test | {int(v['n.success'] or 0)} | | | {succ} |",
          f"| stage | all | | | {f(v['acc.stage'])} |", "",
          f"Mean R² of the state features (each counted at least -1): **{v['state_r2']:.3f}**.", ""]
    by_variant = sorted(k.split(".", 1)[1] for k in v if k.startswith("state_r2."))
    if by_variant:  # where the policy fails most: the subjects whose ICA is kinked, coiled or takes off medially
        L += ["| val frames by the subject's ICA variant | frames | mean R² of the state features |", "|---|---|---|"]
        L += [f"| {k} | {int(v.get(f'n.{k}') or 0)} | {f(v.get(f'state_r2.{k}'))} |" for k in by_variant]
        L += [""]
    L += ["## Curves", "", "![training curves](curves.png)", "",
          "## Settings", "", "```json", json.dumps(c, indent=1), "```", ""]
    atomic_write_bytes(out / "README.md", "\n".join(L).encode())
    return out / "README.md"
