"""``ultrahit dataset info``: counts per split and stage, action histogram, routine/corrective
ratio and trajectory lengths of a demonstration dataset, as text and as a PNG."""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from .reader import DatasetReader
from .schema import NO_ACTION


def _action_names() -> list[str]:
    try:
        from ..robot.actions import ACTIONS
        return [a.name for a in ACTIONS]
    except ImportError:  # the dataset package stays usable on its own
        return [str(i) for i in range(12)]


def dataset_summary(root: str | Path) -> dict[str, Any]:
    """Summary numbers of the dataset at ``root``."""
    r = DatasetReader(root)
    eps = r.episodes
    idx = r.column("episode_index")
    stage = r.column("label.stage") if "label.stage" in r.schema.all_features() else np.ones(len(idx), int)
    action = r.column("action")
    gate = r.column("label.gate") if "label.gate" in r.schema.all_features() else np.zeros(len(idx), int)
    split_of = {e["episode_index"]: e["split"] for e in eps}
    frame_split = np.array([split_of[int(i)] for i in idx]) if len(idx) else np.array([])
    per_split: dict[str, dict[str, int]] = {}
    for s in sorted(set(split_of.values())):
        m = frame_split == s
        subj = {e["subject_id"] for e in eps if e["split"] == s}
        per_split[s] = {"episodes": sum(e["split"] == s for e in eps), "subjects": len(subj),
                        "frames": int(m.sum()), "stage1_frames": int((m & (stage == 1)).sum()),
                        "stage2_frames": int((m & (stage == 2)).sum())}
    moving = action != NO_ACTION
    names = _action_names()
    hist = {names[a]: int(c) for a, c in sorted(Counter(action[moving].tolist()).items())}
    stages_per_ep = {1: 0, 2: 0}
    for e in eps:
        m = idx == e["episode_index"]
        for st in (1, 2):
            stages_per_ep[st] += bool(np.any(stage[m] == st))
    lengths = [int(e["length"]) for e in eps]
    return {
        "root": str(root), "episodes": len(eps), "frames": int(len(idx)),
        "successful_episodes": int(sum(bool(e["success"]) for e in eps)),
        "operators": dict(Counter(e["operator"] for e in eps)),
        "per_split": per_split, "trajectories_with_stage": stages_per_ep,
        "action_histogram": hist,
        "routine_frames": int((moving & (gate == 0)).sum()), "corrective_frames": int((moving & (gate == 1)).sum()),
        "stop_frames": int((~moving).sum()),
        "length_mean": float(np.mean(lengths)) if lengths else 0.0,
        "length_min": int(min(lengths)) if lengths else 0, "length_max": int(max(lengths)) if lengths else 0,
        "lengths": lengths, "stage": stage, "gate": gate, "action": action,
    }


def format_summary(s: dict[str, Any]) -> str:
    lines = [f"dataset {s['root']}: {s['episodes']} episodes, {s['frames']} frames, "
             f"{s['successful_episodes']} successful; operators {s['operators']}"]
    lines.append(f"{'split':6s} {'episodes':>8s} {'subjects':>8s} {'frames':>8s} {'stage 1':>8s} {'stage 2':>8s}")
    for sp, d in s["per_split"].items():
        lines.append(f"{sp:6s} {d['episodes']:8d} {d['subjects']:8d} {d['frames']:8d} {d['stage1_frames']:8d} {d['stage2_frames']:8d}")
    lines.append(f"trajectories with stage 1: {s['trajectories_with_stage'][1]}, with stage 2: {s['trajectories_with_stage'][2]}")
    tot = s["routine_frames"] + s["corrective_frames"]
    ratio = s["routine_frames"] / tot if tot else float("nan")
    lines.append(f"routine / corrective: {s['routine_frames']} / {s['corrective_frames']} "
                 f"({ratio:.0%} routine); stop frames: {s['stop_frames']}")
    lines.append("actions: " + ", ".join(f"{k} {v}" for k, v in s["action_histogram"].items()))
    lines.append(f"trajectory length (frames): mean {s['length_mean']:.1f}, min {s['length_min']}, max {s['length_max']}")
    return "\n".join(lines)


def summary_png(s: dict[str, Any], out: str | Path) -> Path:
    """Bar charts of the action histogram (by stage and gate) and a histogram of lengths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    names = _action_names()
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5), dpi=100)
    a, st, g = s["action"], s["stage"], s["gate"]
    x = np.arange(len(names))
    bottom = np.zeros(len(names))
    for stage in (1, 2):
        for gate, hatch in ((0, ""), (1, "//")):
            m = (a != NO_ACTION) & (st == stage) & (g == gate)
            c = np.bincount(a[m], minlength=len(names))[: len(names)]
            axes[0].bar(x, c, bottom=bottom, hatch=hatch, label=f"stage {stage} {'corrective' if gate else 'routine'}")
            bottom += c
    axes[0].set_xticks(x, names, rotation=60, fontsize=8)
    axes[0].set_title("action histogram")
    axes[0].legend(fontsize=8)
    split_names = list(s["per_split"])
    axes[1].bar(split_names, [s["per_split"][k]["stage1_frames"] for k in split_names], label="stage 1")
    axes[1].bar(split_names, [s["per_split"][k]["stage2_frames"] for k in split_names],
                bottom=[s["per_split"][k]["stage1_frames"] for k in split_names], label="stage 2")
    axes[1].set_title("frames per split and stage")
    axes[1].legend(fontsize=8)
    axes[2].hist(s["lengths"], bins=20, color="tab:gray")
    axes[2].set_title("trajectory length (frames)")
    fig.suptitle(f"{s['root']}: {s['episodes']} episodes, {s['frames']} frames")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
