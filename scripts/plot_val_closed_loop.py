"""Bar chart of Final-ICA and Pass-ICA (Wilson 95 % intervals) for per-scan JSONs written by
``scripts/val_closed_loop.py`` (or ``scripts/learning_curve.py``'s ``val-*.json``), one bar pair
per labelled file: the picture of how a line of experiments moved the closed-loop result.

    python scripts/plot_val_closed_loop.py --out docs/experiments/img/val.png \\
        "shipped=val-shipped.json" "composed=val-comp48.json" ...
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ultrahit.evaluation.stats import wilson_interval  # noqa: E402


def _load(spec: str) -> tuple[str, int, int, int]:
    label, sep, path = spec.partition("=")
    if not sep or not label or not path:
        raise SystemExit(f"each entry is LABEL=PATH (a val_closed_loop.py JSON), got {spec!r}")
    try:
        doc = json.loads(Path(path).read_text())
        # learning_curve.py's val files hold the same counts at the top level
        s = doc["summary"] if "summary" in doc else {k: doc[k] for k in ("final", "pass", "n")}
    except (OSError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise SystemExit(f"{path}: not a val_closed_loop.py or learning_curve.py result ({e})") from None
    return label, int(s["final"]), int(s["pass"]), int(s["n"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("entries", nargs="+", metavar="LABEL=PATH")
    ap.add_argument("--out", required=True, help="PNG path")
    ap.add_argument("--title", default="Closed loop on validation subjects")
    a = ap.parse_args()
    rows = [_load(e) for e in a.entries]
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(rows), 4.2), dpi=120)
    w = 0.38
    for j, (name, key, colour) in enumerate((("Final-ICA", 1, "#2b6cb0"), ("Pass-ICA", 2, "#90cdf4"))):
        for i, r in enumerate(rows):
            p = wilson_interval(r[key], r[3])
            x = i + (j - 0.5) * w
            ax.bar(x, 100 * r[key] / r[3], w, color=colour, label=name if i == 0 else None)
            ax.errorbar(x, 100 * r[key] / r[3], yerr=[[100 * (r[key] / r[3] - p.lo)], [100 * (p.hi - r[key] / r[3])]],
                        color="k", capsize=3, lw=1)
            ax.text(x, 2, f"{r[key]}/{r[3]}", ha="center", va="bottom", fontsize=7, color="white", rotation=90)
    ax.set_xticks(range(len(rows)), [r[0] for r in rows], fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_ylabel("scans (%), Wilson 95 % interval")
    ax.set_title(a.title, fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
