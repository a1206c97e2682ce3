"""The end-of-scan report's two figures, drawn in a child process: ``python -m server.report_figures``.

- ``timeline.png`` (:func:`render_timeline`): the decision timeline, the same picture as the
  operator page's canvas (``web_static/timeline.js``, same colours) and the viser chart
  (:mod:`server.viser.timeline`), drawn from the timeline's JSON
  (:meth:`server.timeline.ScanTimeline.public`), so a saved report's ``timeline.json`` is all it
  needs. Top panel: P(stop) with the stage's threshold, P(corrective), and the view scores
  where the simulation knew them (labelled simulation only); stage 2 shaded. Below: the action
  taken at each decision (routine grey, corrective coloured by the axis it moves on, a stop as a
  triangle) and the policy's notes (force guard, loop escape, revisit, settle) as markers.
- ``report.png``: the report ``ultrahit scan --out`` writes, by the same function
  (:func:`ultrahit.evaluation.plots.scan_report`), from ``ScanEnv.trace``.

Why a process of its own: matplotlib's rasteriser holds the interpreter lock through each
drawing call, so drawing a report on a thread of the console starves the 1 kHz simulation
thread (measured on the 2-core development machine under load: the 99th percentile wake-up lag
of a 1 ms sleeper thread rose from ~4 ms to ~290 ms while a timeline figure was drawn on a
thread, and stayed at ~55 ms with the same figure drawn by a child process). The console's
report writer (:mod:`server.scan_report`) pickles the figures' inputs to this module's stdin and
waits; the child runs at the writer's lowered priority and exits, so the console itself never
imports matplotlib nor keeps its memory.

The input is a dict: ``folder`` (the report's hidden folder, where to write), ``final`` (what to
rename it to once the figures are in: the child completes the report itself, so one whose console
stops meanwhile still lands), ``title``, ``timeline`` (the timeline's JSON), and for the CLI's scan
report ``trace`` (``ScanEnv.trace``), ``frames`` (the frame of each trace index the scan kept),
``tree`` (:class:`VesselTree`) and ``safe_force_n``.
"""
from __future__ import annotations

import os
import pickle
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: Colours shared with web_static/timeline.js (keep them in step): one per axis, then the rest.
AXIS_COLORS = {"x": "#3b82f6", "y": "#22c55e", "z": "#eab308", "roll": "#ec4899", "pitch": "#a855f7",
               "yaw": "#14b8a6"}
COLORS = {"stop_prob": "#ef4444", "gate_prob": "#f59e0b", "routine": "#9ca3af", "stop": "#111827",
          "stage1": "#16a34a", "stage2": "#0ea5e9", "stage2_shade": "#dbeafe"}
#: Marker and colour of each note flag (server.timeline.NOTE_FLAGS).
NOTE_STYLE = {"force_guard": ("v", "#d946ef", "force guard"), "loop_escape": ("D", "#06b6d4", "loop escape"),
              "revisit": ("o", "#f97316", "revisit"), "settle": ("s", "#64748b", "settle")}


def _xs(rows: list[dict[str, Any]]) -> list[float]:
    """Scan time of each decision (its index where the time is unknown)."""
    return [float(r["t"]) if r.get("t") is not None else float(r["i"]) for r in rows]


def _series(xs: list[float], rows: list[dict[str, Any]], get: Any) -> tuple[list[float], list[float]]:
    pts = [(x, get(r)) for x, r in zip(xs, rows) if get(r) is not None]
    return [p[0] for p in pts], [p[1] for p in pts]


def render_timeline(timeline: dict[str, Any], out: str | Path, title: str = "") -> Path:
    """Write ``timeline`` (the timeline JSON) as a PNG to ``out``; returns the path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(timeline.get("decisions") or [])
    out = Path(out)
    fig, (ax, lanes) = plt.subplots(2, 1, figsize=(12, 5.2), dpi=100, sharex=True,
                                    gridspec_kw={"height_ratios": [3.2, 1.0], "hspace": 0.06})
    xs = _xs(rows)
    step = (xs[-1] - xs[0]) / max(1, len(xs) - 1) if len(xs) > 1 else 0.667
    # Stage 2 shaded: each run of decisions the policy took in stage 2, as one span.
    start = None
    for k, r in enumerate(rows + [{"stage": 0}]):
        if r.get("stage") == 2 and start is None:
            start = xs[k]
        elif r.get("stage") != 2 and start is not None:
            for a in (ax, lanes):
                a.axvspan(start - step / 2, xs[k - 1] + step / 2, color=COLORS["stage2_shade"], lw=0, zorder=0)
            start = None
    first2 = next((x for x, r in zip(xs, rows) if r.get("stage") == 2), None)
    if first2 is not None:
        ax.axvline(first2 - step / 2, color="0.4", ls=":", lw=1)
        ax.text(first2, 1.04, " stage 2", fontsize=8, color="0.3", va="bottom")
    if xs:
        ax.text(xs[0], 1.04, "stage 1", fontsize=8, color="0.3", va="bottom")
    x, y = _series(xs, rows, lambda r: r.get("stop_prob"))
    if x:
        ax.plot(x, y, "-o", ms=2.5, lw=1.6, color=COLORS["stop_prob"], label="P(stop)")
    x, y = _series(xs, rows, lambda r: r.get("stop_threshold"))
    if x:
        ax.step(x, y, where="mid", ls="--", lw=1, color=COLORS["stop_prob"], label="stop threshold")
    x, y = _series(xs, rows, lambda r: r.get("gate_prob"))
    if x:
        ax.plot(x, y, "-", lw=1.3, color=COLORS["gate_prob"], label="P(corrective)")
    for k in ("stage1", "stage2"):
        x, y = _series(xs, rows, lambda r, k=k: (r.get("scores") or {}).get(k))
        if x:
            ax.plot(x, y, ":", lw=1.2, color=COLORS[k], label=f"{k[:5]} {k[5:]} view score (simulation only)")
    ax.set_ylim(-0.03, 1.12)
    ax.set_ylabel("probability / score")
    ax.grid(alpha=0.25)
    # Legends outside, on the right: the curves keep the whole panel.
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0), frameon=False)
    if title:
        ax.set_title(title, fontsize=10)
    # Lanes: actions at y = 1, notes at y = 0.
    for kind_axis, col in [("routine", COLORS["routine"])] + [(a, c) for a, c in AXIS_COLORS.items()]:
        sel = [(x, r) for x, r in zip(xs, rows) if (r.get("kind") == "routine" and kind_axis == "routine")
               or (r.get("kind") == "corrective" and r.get("axis") == kind_axis)]
        if sel:
            lanes.bar([s[0] for s in sel], 0.8, width=step * 0.85, bottom=0.6, color=col,
                      label="routine" if kind_axis == "routine" else f"corrective {kind_axis}")
    stops = [x for x, r in zip(xs, rows) if r.get("kind") == "stop"]
    if stops:
        lanes.plot(stops, [1.0] * len(stops), "v", ms=8, color=COLORS["stop"], label="stop")
    for flag, (marker, col, label) in NOTE_STYLE.items():
        sel = [x for x, r in zip(xs, rows) if flag in (r.get("notes") or [])]
        if sel:
            lanes.plot(sel, [0.1] * len(sel), marker, ms=5, color=col, label=label, ls="none")
    lanes.set_ylim(-0.3, 1.6)
    lanes.set_yticks([0.1, 1.0], ["notes", "action"], fontsize=8)
    lanes.set_xlabel("scan time (s)")
    if lanes.get_legend_handles_labels()[0]:
        lanes.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.15), ncol=2, frameon=False)
    fig.subplots_adjust(left=0.06, right=0.78, top=0.92, bottom=0.11)
    fig.savefig(out)
    plt.close(fig)
    return out


#: The figures' file names (server.scan_report.FILES names the same).
TIMELINE_PNG, REPORT_PNG = "timeline.png", "report.png"


@dataclass(frozen=True)
class VesselTree:
    """What the scan report draws of the anatomy: the ``Anatomy`` interface's ``vessels`` (name
    -> ``Vessel``, with ``centerline`` and ``radius``) and ``bifurcation``, without the label
    volume (about 100 MB pickled), which the figure never reads."""

    vessels: dict[str, Any]
    bifurcation: np.ndarray

    @classmethod
    def of(cls, anatomy: Any) -> "VesselTree":
        return cls(dict(anatomy.vessels), np.asarray(anatomy.bifurcation))


def draw(job: dict[str, Any]) -> None:
    """Write the timeline figure and, when the job has a trace, the CLI's scan report; then
    give the folder its final name."""
    from ultrahit.evaluation.plots import key_steps, scan_report

    folder = Path(job["folder"])
    render_timeline(job["timeline"], folder / TIMELINE_PNG, title=job.get("title", ""))
    trace = job.get("trace") or []
    if trace and job.get("tree") is not None:
        frames = {i: job["frames"][i] for i in key_steps(trace) if i in job["frames"]}
        scan_report(job["tree"], trace, frames, job.get("title", ""), folder / REPORT_PNG,
                    safe_force_n=float(job.get("safe_force_n", 10.0)))
    if job.get("final"):
        folder.rename(job["final"])


def main() -> int:
    try:  # never above the writer's lowered priority (it is inherited; this only makes sure)
        os.setpriority(os.PRIO_PROCESS, 0, max(10, os.getpriority(os.PRIO_PROCESS, 0)))
    except (AttributeError, OSError):
        pass
    draw(pickle.load(sys.stdin.buffer))
    return 0


if __name__ == "__main__":
    sys.exit(main())
