"""A run's model card (``README.md``) and training-curve PNG."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..core.atomic import atomic_write_bytes
from ..models.families import families
from .presets import CPU_DEVIATIONS, read_preset


def _rows(path: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.is_file() else []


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
    fig.tight_layout()
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(run / "curves.png", buf.getvalue())
    return run / "curves.png"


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
    if preset.heads.shared_encoder:
        L.append("- The gate and corrector use the Stop Model's encoder **frozen**, on features cached once per "
                 "frame; that encoder was pre-trained on the stop label plus privileged auxiliary targets "
                 f"(view scores, d1..d6, stage, gate; weight {preset.stop.aux_weight}). Its auxiliary head is "
                 "training-only.")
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
        L += [f"- {d}" for d in (CPU_DEVIATIONS if preset.name == "cpu" else ("tiny test preset: every size reduced",))]
    L += ["", "## Preset", "", "```json", json.dumps(p, indent=1), "```", ""]
    atomic_write_bytes(run / "README.md", "\n".join(L).encode())
    return run / "README.md"
