"""Compare pre-trained perceptions feature by feature: the val R² of every state feature each
``ultrahit pretrain`` folder reached, its training throughput, and (where a val check of the
composed policy is given) its closed-loop Final-ICA. Prints a Markdown table and writes a PNG
of grouped bars, one group per state feature.

Each ``NAME=FOLDER[@VAL_JSON]`` names a pretrain folder (its ``pretrain.json`` and
``metrics.jsonl``) and, optionally, the per-scan JSON of ``scripts/val_closed_loop.py`` (or a
``perception_curve.py`` point's ``val.json``) of the heads composed with it:

    python scripts/compare_perceptions.py --out docs/experiments/img/resolution.png \\
        "48 px=runs/res48/n0140/perception@runs/res48/n0140/val.json" \\
        "64 px=runs/res64/n0140/perception@runs/res64/n0140/val.json"
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ultrahit.training.pretrain import STATE_TARGETS  # noqa: E402


def _entry(spec: str) -> tuple[str, Path, Path | None]:
    if "=" not in spec:
        raise ValueError(f"{spec!r}: give NAME=PRETRAIN_FOLDER[@VAL_JSON]")
    name, rest = spec.split("=", 1)
    folder, _, val = rest.partition("@")
    folder_p = Path(folder)
    if not (folder_p / "pretrain.json").is_file():
        raise ValueError(f"{folder}: not a pretrain folder (no pretrain.json); give the --out of `ultrahit pretrain`")
    val_p = Path(val) if val else None
    if val_p is not None and not val_p.is_file():
        raise ValueError(f"{val}: no such val check JSON")
    return name.strip(), folder_p, val_p


def load(name: str, folder: Path, val: Path | None) -> dict[str, Any]:
    """One perception's figures: R² per state feature, mean R², frames/s, img size, closed loop."""
    rec = json.loads((folder / "pretrain.json").read_text())
    v = rec.get("val") or {}
    rows = [json.loads(x) for x in (folder / "metrics.jsonl").read_text().splitlines() if x.strip()] \
        if (folder / "metrics.jsonl").is_file() else []
    fps = [r["samples_per_s"] for r in rows if r.get("samples_per_s")]
    out: dict[str, Any] = {"name": name, "img_size": rec.get("config", {}).get("img_size"),
                           "r2": {f: v.get(f"r2.{f}") for f in STATE_TARGETS}, "mean_r2": v.get("state_r2"),
                           "frames_per_s": round(sum(fps) / len(fps), 1) if fps else None,
                           "train_frames": sum(d.get("train_frames", 0) for d in rec.get("datasets", []))}
    if val is not None:
        d = json.loads(val.read_text())
        scans = d.get("scans")
        if isinstance(scans, list):
            out["closed_loop"] = (sum(bool(s.get("final_ica")) for s in scans), len(scans))
        else:
            out["closed_loop"] = (int(d["final"]), int(d["n"]))
    return out


def table(items: list[dict[str, Any]]) -> str:
    """The comparison as Markdown: one column per perception."""
    head = "| | " + " | ".join(i["name"] for i in items) + " |"
    lines = [head, "|---" * (len(items) + 1) + "|"]

    def fmt(x: float | None) -> str:
        return "-" if x is None else f"{x:.3f}"
    lines.append("| input (px) | " + " | ".join(str(i["img_size"]) for i in items) + " |")
    lines.append("| training frames/s | " + " | ".join(str(i["frames_per_s"] or "-") for i in items) + " |")
    lines.append("| **mean val R²** | " + " | ".join(fmt(i["mean_r2"]) for i in items) + " |")
    for f in STATE_TARGETS:
        if all(i["r2"][f] is None for i in items):
            continue
        lines.append(f"| {f} | " + " | ".join(fmt(i["r2"][f]) for i in items) + " |")
    if any("closed_loop" in i for i in items):
        cells = [f"{i['closed_loop'][0]}/{i['closed_loop'][1]}" if "closed_loop" in i else "-" for i in items]
        lines.append("| closed loop Final-ICA | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(items: list[dict[str, Any]], path: Path) -> Path | None:
    """Grouped bars of R² per state feature (clipped at 0), one colour per perception."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    feats = [f for f in STATE_TARGETS if any(i["r2"][f] is not None for i in items)]
    fig, ax = plt.subplots(figsize=(max(6.4, 0.55 * len(feats) + 2), 4.0), dpi=120)
    w = 0.8 / len(items)
    for k, i in enumerate(items):
        y = [max(0.0, i["r2"][f] or 0.0) for f in feats]
        cl = f", closed loop {i['closed_loop'][0]}/{i['closed_loop'][1]}" if "closed_loop" in i else ""
        label = f"{i['name']} (mean R² {i['mean_r2']:.3f}{cl})" if i["mean_r2"] is not None else i["name"]
        ax.bar([x + (k - (len(items) - 1) / 2) * w for x in range(len(feats))], y, w, label=label)
    ax.set_xticks(range(len(feats)))
    ax.set_xticklabels(feats, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("val R² (clipped at 0)")
    ax.set_ylim(0, 1)
    ax.set_title("Perceptions compared: val R² of each state feature")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("perception", nargs="+", help="NAME=PRETRAIN_FOLDER[@VAL_JSON]")
    ap.add_argument("--out", type=Path, required=True, help="the PNG to write")
    a = ap.parse_args(argv)
    try:
        items = [load(*_entry(s)) for s in a.perception]
    except (ValueError, OSError, json.JSONDecodeError) as e:
        ap.error(str(e))
    print(table(items))
    png = plot(items, a.out)
    print(f"\n{png}" if png else "\n(matplotlib is missing: no PNG)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
