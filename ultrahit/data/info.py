"""``ultrahit dataset info``: counts per split and stage, action histogram, routine/corrective
ratio and trajectory lengths of a demonstration dataset, as text and as a PNG; and a
consistency check of its metadata against its data (:func:`check_dataset`)."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from .layout import STAGING_DIR, STATS_PATH, TASKS_PATH, FileRef, read_info
from .meta import read_episode_rows, read_tasks
from .reader import DatasetReader
from .schema import NO_ACTION

# One colour per stage, the same in every panel of the summary PNG.
STAGE_COLORS = {1: "tab:blue", 2: "tab:orange"}


def _action_names() -> list[str]:
    try:
        from ..core.actions import ACTIONS
        return [a.name for a in ACTIONS]
    except ImportError:  # the dataset package stays usable on its own
        return [str(i) for i in range(12)]


def check_dataset(root: str | Path) -> tuple[list[str], list[str]]:
    """Consistency of a dataset's metadata with its data: ``(problems, notes)``.

    Problems (any makes ``ultrahit dataset info`` exit non-zero): ``info.json`` totals that
    disagree with the episodes table or the data files, a missing ``tasks.parquet`` or
    ``stats.json``, frames whose task index has no task, episodes that are not contiguous.
    Notes (not errors, a writer finishes them on its next open): an episode in staging (being
    recorded, or a save a kill interrupted), data rows past the last saved episode.
    A folder that is not a dataset at all raises :class:`DatasetFormatError`.
    """
    root = Path(root)
    info = read_info(root)
    problems: list[str] = []
    notes: list[str] = []
    rows = read_episode_rows(root)
    if not (root / TASKS_PATH).is_file():
        problems.append(f"{TASKS_PATH} is missing")
        tasks: list[str] = []
    else:
        tasks = read_tasks(root)
    if not (root / STATS_PATH).is_file():
        problems.append(f"{STATS_PATH} is missing")
    else:
        try:
            json.loads((root / STATS_PATH).read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            problems.append(f"{STATS_PATH} is not valid JSON: {e}")
    frames = sum(int(r["length"]) for r in rows)
    expect = 0
    for r in rows:
        if r["dataset_from_index"] != expect or r["dataset_to_index"] - r["dataset_from_index"] != r["length"]:
            problems.append(f"episode {r['episode_index']} spans frames {r['dataset_from_index']}.."
                            f"{r['dataset_to_index']} with length {r['length']}; expected to start at {expect}")
            break
        expect = r["dataset_to_index"]
    for key, actual, what in (("total_episodes", len(rows), "episodes in meta/episodes"),
                              ("total_frames", frames, "frames in meta/episodes"),
                              ("total_tasks", len(tasks), f"tasks in {TASKS_PATH}")):
        if info.get(key) != actual:
            problems.append(f"info.json {key} = {info.get(key)!r} but there are {actual} {what}")
    # the data files against the episodes table
    listed: dict[Path, int] = {}
    for r in rows:
        p = FileRef(r["data/chunk_index"], r["data/file_index"]).data_path(root)
        listed[p] = listed.get(p, 0) + int(r["length"])
    data_rows = 0
    max_task = -1
    for p, n in sorted(listed.items()):
        if not p.is_file():
            problems.append(f"data file {p.relative_to(root)} is missing ({n} frames listed)")
            continue
        try:
            meta = pq.read_metadata(p)
            task_index = pq.read_table(p, columns=["task_index"]).column("task_index").to_numpy()[:n]
        except Exception as e:  # a torn or foreign file: report it, never a traceback
            problems.append(f"data file {p.relative_to(root)} cannot be read: {e}")
            continue
        if meta.num_rows < n:
            problems.append(f"data file {p.relative_to(root)} has {meta.num_rows} rows; {n} are listed")
        elif meta.num_rows > n:
            notes.append(f"data file {p.relative_to(root)} has {meta.num_rows - n} rows past the last saved "
                         "episode (an interrupted save; the next writer finishes or ignores them)")
        data_rows += min(meta.num_rows, n)
        if len(task_index):
            max_task = max(max_task, int(task_index.max()))
    if data_rows != frames and not any("data file" in p for p in problems):
        problems.append(f"the data files hold {data_rows} listed frames, the episodes table {frames}")
    if max_task >= len(tasks):
        problems.append(f"frames use task_index {max_task} but {TASKS_PATH} has {len(tasks)} tasks")
    staging = root / STAGING_DIR
    if staging.is_dir():
        pending = sorted(p.name for p in staging.iterdir() if p.is_dir() and not p.name.startswith("."))
        if pending:
            notes.append(f"unsaved episode(s) in staging: {', '.join(pending)} (being recorded, or a save "
                         "interrupted; the next DatasetWriter.open finishes or recovers them)")
    return problems, notes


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
    stage_lengths = {1: [], 2: []}
    for e in eps:
        m = idx == e["episode_index"]
        for st in (1, 2):
            n = int(np.sum(stage[m] == st))
            if n:
                stage_lengths[st].append(n)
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
        "lengths": lengths, "stage_lengths": stage_lengths, "stage": stage, "gate": gate, "action": action,
        # DAgger rollouts and consistently labelled demonstrations: the expert's label beside
        # what was executed (how many frames the two differ on says how much relabelling did).
        "label_action_differs": (int((r.column("label.action").ravel() != action.ravel()).sum())
                                 if "label.action" in r.schema.all_features() else None),
    }


def format_summary(s: dict[str, Any]) -> str:
    lines = [f"dataset {s['root']}: {s['episodes']} episodes, {s['frames']} frames, "
             f"{s['successful_episodes']} successful; operators {s['operators']}"]
    lines.append(f"{'split':6s} {'episodes':>8s} {'subjects':>8s} {'frames':>8s} {'stage 1':>8s} {'stage 2':>8s}")
    for sp, d in s["per_split"].items():
        lines.append(f"{sp:6s} {d['episodes']:8d} {d['subjects']:8d} {d['frames']:8d} "
                     f"{d['stage1_frames']:8d} {d['stage2_frames']:8d}")
    lines.append(f"trajectories with stage 1: {s['trajectories_with_stage'][1]}, "
                 f"with stage 2: {s['trajectories_with_stage'][2]}")
    tot = s["routine_frames"] + s["corrective_frames"]
    ratio = s["routine_frames"] / tot if tot else float("nan")
    lines.append(f"routine / corrective: {s['routine_frames']} / {s['corrective_frames']} "
                 f"({ratio:.0%} routine); stop frames: {s['stop_frames']}")
    lines.append("actions: " + ", ".join(f"{k} {v}" for k, v in s["action_histogram"].items()))
    lines.append(f"trajectory length (frames): mean {s['length_mean']:.1f}, "
                 f"min {s['length_min']}, max {s['length_max']}")
    if s.get("label_action_differs") is not None:
        lines.append(f"label.action (the expert's label beside the executed action): differs on "
                     f"{s['label_action_differs']} of {s['frames']} frames")
    return "\n".join(lines)


def free_png_path(path: str | Path) -> Path:
    """``path`` if nothing is there, else the first free ``<stem>-2.png``, ``-3``, ... beside it
    (a summary never overwrites a file)."""
    path = Path(path)
    if not path.exists():
        return path
    for k in range(2, 10_000):
        cand = path.with_name(f"{path.stem}-{k}{path.suffix}")
        if not cand.exists():
            return cand
    raise FileExistsError(f"{path} and 9,998 numbered variants exist; pass another --png")


def summary_png(s: dict[str, Any], out: str | Path) -> Path:
    """Three panels, one colour per stage throughout (corrective actions hatched):
    actions per stage (stops included), frames per split and stage, and trajectory lengths
    per stage. Refuses (FileExistsError) to overwrite ``out``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch
    from matplotlib.ticker import MaxNLocator
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; a summary never overwrites a file (pass another --png)")
    out.parent.mkdir(parents=True, exist_ok=True)
    names = _action_names() + ["stop"]
    fig, axes = plt.subplots(1, 3, figsize=(17, 5), dpi=100, gridspec_kw={"width_ratios": [2.2, 1, 1.3]})
    a, st, g = s["action"], s["stage"], s["gate"]
    stop_col = len(names) - 1
    col = np.where(a == NO_ACTION, stop_col, a)
    x = np.arange(len(names))
    bottom = np.zeros(len(names))
    for stage in (1, 2):
        for gate, hatch in ((0, ""), (1, "//")):
            m = (st == stage) & (g == gate)
            c = np.bincount(col[m], minlength=len(names))[: len(names)]
            axes[0].bar(x, c, bottom=bottom, color=STAGE_COLORS[stage], hatch=hatch, edgecolor="white",
                        linewidth=0.5)
            bottom += c
    axes[0].set_xticks(x, names, rotation=60, fontsize=9)
    axes[0].set_xlabel("decision")
    axes[0].set_ylabel("frames")
    axes[0].set_title("decisions by stage (hatched: corrective)")
    legend = [Patch(color=STAGE_COLORS[1], label="stage 1"), Patch(color=STAGE_COLORS[2], label="stage 2"),
              Patch(facecolor="white", edgecolor="black", hatch="//", label="corrective")]
    axes[0].legend(handles=legend, fontsize=9)

    split_names = list(s["per_split"])
    s1 = [s["per_split"][k]["stage1_frames"] for k in split_names]
    s2 = [s["per_split"][k]["stage2_frames"] for k in split_names]
    axes[1].bar(split_names, s1, color=STAGE_COLORS[1], label="stage 1")
    axes[1].bar(split_names, s2, bottom=s1, color=STAGE_COLORS[2], label="stage 2")
    axes[1].set_xlabel("split")
    axes[1].set_ylabel("frames")
    axes[1].set_title("frames per split and stage")
    axes[1].legend(fontsize=9)

    per_stage = s.get("stage_lengths") or {1: [], 2: []}
    data = [per_stage[k] for k in (1, 2) if per_stage[k]]
    colors = [STAGE_COLORS[k] for k in (1, 2) if per_stage[k]]
    if data:
        axes[2].hist(data, bins=min(20, max(1, max(max(d) for d in data))), color=colors,
                     label=[f"stage {k}" for k in (1, 2) if per_stage[k]])
        axes[2].legend(fontsize=9)
    axes[2].set_xlabel("frames in the stage, per trajectory")
    axes[2].set_ylabel("trajectories")
    axes[2].set_title("trajectory length per stage")
    for ax in axes:
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    axes[2].xaxis.set_major_locator(MaxNLocator(integer=True))
    tot = s["routine_frames"] + s["corrective_frames"]
    routine = f"{s['routine_frames'] / tot:.0%}" if tot else "n/a"
    fig.suptitle(f"{s['root']}: {s['episodes']} episodes ({s['successful_episodes']} successful), "
                 f"{s['frames']} frames; routine {routine} of motion frames "
                 f"({s['routine_frames']} routine / {s['corrective_frames']} corrective); "
                 f"{s['stop_frames']} stop frames")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
