"""DAgger's written record: a model card per round and the learning curve (Final-ICA and
Pass-ICA per round, by start x motion condition, with Wilson intervals for all conditions)."""
from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

from ...core.atomic import atomic_write_bytes
from ...core.paths import recorded_path


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _fmt(x: float | None) -> str:
    """A rate for the card, or "not recorded" (rollouts saved before it was noted)."""
    return "not recorded" if x is None else f"{x:.2f}"

CONDITION_KEYS = ("good/still", "good/moderate", "poor/still", "poor/moderate")


def _pct(c: dict[str, Any], what: str) -> str:
    k = c.get(what.replace("_ica", "_k"))
    lo, hi = c.get(what.replace("_ica", "_ci"), [float("nan")] * 2)
    counts = f" ({k}/{c['n']})" if k is not None else ""
    return f"{c[what]:.0%}{counts} [{lo * 100:.0f}-{hi * 100:.0f}]"


def round_table(state: dict[str, Any]) -> str:
    """Markdown: one row per round with the val closed-loop figures."""
    lines = ["| round | beta | aggregate frames | Final-ICA (all) | Pass-ICA (all) | " +
             " | ".join(f"Final {c}" for c in CONDITION_KEYS) + " | scan time s | corrections |",
             "|---" * (7 + len(CONDITION_KEYS)) + "|"]
    for key in sorted(state["rounds"], key=int):
        r = state["rounds"][key]
        by = r["closed_loop"]["by_condition"]
        al = by["all/all"]
        frames = r.get("aggregate", {}).get("frames", "expert data")
        beta = "-" if key == "0" else f"{r['beta']:.3f}"
        if not al["n"]:  # a run with val_subjects 0 is checked outside the loop
            lines.append(f"| {key} | {beta} | {frames} | not checked (no val subjects) |"
                         + " |" * (3 + len(CONDITION_KEYS)))
            continue
        lines.append(f"| {key} | {beta} | {frames} | {_pct(al, 'final_ica')} | {_pct(al, 'pass_ica')} | " +
                     " | ".join(f"{by[c]['final_ica']:.0%}" for c in CONDITION_KEYS) +
                     f" | {al['scan_time_s']:.1f} | {al['corrections']:.1f} |")
    return "\n".join(lines)


def _subjects_text(cfg: dict[str, Any], k: int) -> str:
    """Which subjects round ``k`` rolled out on, in words."""
    parts = [f"the first {cfg['train_subjects']} train subjects"] if cfg["train_subjects"] else []
    n = cfg.get("cohort_subjects", 0)
    if n:
        parts.append(f"cohort anatomies {n * (k - 1) + 1}-{n * k} (seed {cfg.get('cohort_seed', 1)}; a block "
                     "no earlier round rolled out on)")
    variants = cfg.get("variants") or []
    return " and ".join(parts) + (f", of ICA variants {', '.join(variants)} only" if variants else "")


def write_round_card(round_dir: Path, state: dict[str, Any], k: int) -> None:
    """``README.md`` in the round's run folder: how it was made and what it measured."""
    r = state["rounds"][str(k)]
    cfg = state["config"]
    ro = r["rollouts"]
    tuned = {n: m for n, m in r["models"].items() if isinstance(m, dict) and n != "stop"}
    models = "\n".join(f"| {n} | " + " | ".join(f"{m.get(x, float('nan')):.3f}" for x in ("accuracy", "f1")) + " |"
                       for n, m in tuned.items())
    st = r["models"]["stop"]
    if "before" in st:
        stop_line = (f"Stop Model\n  final layer refit ({st['method']}: "
                     f"val F1 {st['before']['f1']:.3f} -> {st['after']['f1']:.3f},\n"
                     f"  {'kept' if st['kept'] else 'previous layer kept'})")
    else:
        stop_line = "Stop Model\n  kept as it was (no refit)"
    carried = [n for n, m in r["models"].items() if m == "carried over"]
    heads = f"{', '.join(tuned)} fine-tuned" + (f" ({', '.join(carried)} carried over unchanged)" if carried else "")
    if not tuned:
        heads = f"no gate or corrector fine-tuned ({', '.join(carried)} carried over unchanged)"
    pr = r.get("perception")
    perception = "" if pr is None else (
        f"- **Perception** (composed run: the heads read its estimate of the expert's state): round {k - 1}'s "
        + ("carried over unchanged" if pr.get("perception") != "fine-tuned" else
           f"fine-tuned for {pr['epochs']} epochs on the aggregate's state labels"
           + (f" and {', '.join(d['path'] for d in pr.get('datasets', [])[1:])}" if len(pr.get("datasets", [])) > 1
              else "") + f" (`{pr['source']}`), val mean state R² {pr.get('val_state_r2')}") + ".\n")
    text = f"""# DAgger round {k}

Made by `{state.get('command', 'ultrahit dagger')}` (commit `{r.get('commit', 'unknown')}`), preset
`{cfg['name']}`, from the base run `{recorded_path(state['base_run'])}` and its expert dataset
`{recorded_path(state['base_data'])}` (paths relative to the repository).

- **Rollouts:** {ro['jobs']} scans of the round-{k - 1} policy on {_subjects_text(cfg, k)}
  (every start x motion condition, cycled), beta = {r['beta']:.3f} (expert action executed with that
  probability per decision, Ross et al. 2011); {ro['frames']} frames labelled by the privileged
  expert in its deterministic labelling mode; policy/expert agreement {_fmt(ro['agreement'])}.
- **Aggregate:** {r['aggregate']['frames']} frames ({r['aggregate']['rollout_episodes']} rollout episodes
  + the expert demonstrations), dataset `{Path(state['base_data']).name}` copied into the DAgger run's `data/`.
- **Training:** frozen shared encoder of the base run (features cached once per frame); {stop_line};
  {heads} from round {k - 1}
  for {cfg['epochs']} epochs (batch {cfg['batch_size']}, lr {cfg['lr']}, cosine), selected on val F1.
{perception}- **Wall time:** rollouts {r['wall_s']['rollouts']:.0f} s, training {r['wall_s']['train']:.0f} s,
  closed-loop evaluation {r['wall_s']['eval']:.0f} s; peak RSS {r['peak_rss_mb']:.0f} MiB.

## Offline (val demonstrations)

| model | accuracy | F1 |
|---|---|---|
{models}

## Closed loop, val subjects (first {cfg['val_subjects']}, every condition)

{round_table({'rounds': {key: v for key, v in state['rounds'].items() if int(key) <= k}})}

Failure classes this round: {json.dumps(r['closed_loop']['failures'])}
"""
    atomic_write_text(round_dir / "README.md", text)


def write_learning_curve(out: Path, state: dict[str, Any]) -> None:
    """``learning_curve.png`` and ``learning_curve.md`` in the DAgger folder."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    # rounds without a val check (val_subjects 0) have no point to plot
    keys = [k for k in sorted(state["rounds"], key=int)
            if state["rounds"][k]["closed_loop"]["by_condition"]["all/all"]["n"]]
    xs = [int(k) for k in keys]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, what, title in ((axes[0], "final_ica", "Final-ICA"), (axes[1], "pass_ica", "Pass-ICA")):
        for c in CONDITION_KEYS:
            ax.plot(xs, [state["rounds"][k]["closed_loop"]["by_condition"][c][what] * 100 for k in keys],
                    marker="o", lw=1, alpha=0.7, label=c.replace("/", " start, "))
        al = [state["rounds"][k]["closed_loop"]["by_condition"]["all/all"] for k in keys]
        ci = what.replace("_ica", "_ci")
        ax.errorbar(xs, [a[what] * 100 for a in al],
                    yerr=[[100 * max(a[what] - a[ci][0], 0) for a in al],
                          [100 * max(a[ci][1] - a[what], 0) for a in al]],
                    color="k", lw=2.5, marker="s", capsize=4, label="all (95 % Wilson)")
        ax.set_title(f"{title} on val subjects, per DAgger round")
        ax.set_xlabel("round (0 = behaviour cloning)")
        ax.set_xticks(xs)
        ax.set_ylim(0, 102)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success %")
    handles, labels = axes[1].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=5, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(out / "learning_curve.png", buf.getvalue())
    atomic_write_text(out / "learning_curve.md",
                      "# DAgger learning curve (val, closed loop)\n\n" + round_table(state) + "\n")
