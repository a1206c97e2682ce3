"""The decision timeline in the viser panel: a uPlot chart (viser's ``gui.add_uplot``).

The same content as the operator page's canvas and the report's ``timeline.png``: P(stop) with
its threshold, P(corrective), stage 2 shaded, the view scores (simulation only), the action at
each decision (routine grey, corrective coloured by axis, a stop) and the policy's notes as
markers. The data are rebuilt on the viser update thread only when the scan's decision count
changes (:class:`TimelineFeed`, about 1.5 Hz during a scan) and once for all panels; nothing here
runs on the simulation thread. A decision without a value (P(corrective) not evaluated; the
markers of the other lanes) is NaN, which uPlot draws nothing for.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ..report_figures import AXIS_COLORS, NOTE_STYLE
from ..timeline import AXES, NOTE_FLAGS, ScanTimeline

#: Where the lanes sit on the chart's y scale (probabilities fill 0..1).
ACTION_Y, NOTES_Y = -0.12, -0.3
STEP_S = 0.667  # the decision period: a decision's line point sits in the middle of its period
_CLEAR = "rgba(0,0,0,0)"


def _points(label: str, color: str, size: float = 7.0) -> dict[str, Any]:
    """A series drawn as markers only (its connecting line transparent)."""
    return {"label": label, "stroke": _CLEAR, "width": 1,
            "points": {"show": True, "size": size, "width": 1, "stroke": color, "fill": color, "space": 0}}


#: The chart's series after x (scan time, s): curves, the stage shading, the scores, then the lanes.
_LINE = {"points": {"show": False}}  # curves: no dot per decision (the lanes have those)
SERIES: tuple[dict[str, Any], ...] = (
    {"label": "P(stop)", "stroke": "#ef4444", "width": 2, **_LINE},
    {"label": "stop threshold", "stroke": "#ef4444", "width": 1, "dash": (6.0, 4.0), **_LINE},
    {"label": "P(corrective)", "stroke": "#f59e0b", "width": 1.5, **_LINE},
    {"label": "stage 2", "stroke": _CLEAR, "width": 1, "fill": "rgba(96,165,250,0.14)", **_LINE},
    {"label": "stage-1 score (sim only)", "stroke": "#4ade80", "width": 1, "dash": (2.0, 3.0), **_LINE},
    {"label": "stage-2 score (sim only)", "stroke": "#38bdf8", "width": 1, "dash": (2.0, 3.0), **_LINE},
    _points("routine", "#9ca3af", 5.0),
    *(_points(f"corrective {a}", AXIS_COLORS[a]) for a in AXES),
    _points("stop", "#f8fafc", 10.0),
    *(_points(NOTE_STYLE[f][2], NOTE_STYLE[f][1], 6.0) for f in NOTE_FLAGS),
)


def timeline_data(rows: list[dict[str, Any]]) -> tuple[np.ndarray, ...]:
    """The chart's arrays (x, then one per :data:`SERIES`) for the timeline's records."""
    n = len(rows)
    if n == 0:  # uPlot needs points: an empty 10 s axis
        x = np.array([0.0, 10.0])
        return (x, *(np.full(2, np.nan) for _ in SERIES))
    x = np.array([(r["t"] if r.get("t") is not None else r["i"] * STEP_S) + STEP_S / 2 for r in rows])

    def col(get: Any) -> np.ndarray:
        return np.array([np.nan if (v := get(r)) is None else float(v) for r in rows])

    def lane(pred: Any, y: float) -> np.ndarray:
        return np.array([y if pred(r) else np.nan for r in rows])

    out = [x, col(lambda r: r.get("stop_prob")), col(lambda r: r.get("stop_threshold")),
           col(lambda r: r.get("gate_prob")), np.array([1.02 if r.get("stage") == 2 else 0.0 for r in rows]),
           col(lambda r: (r.get("scores") or {}).get("stage1")), col(lambda r: (r.get("scores") or {}).get("stage2")),
           lane(lambda r: r.get("kind") == "routine", ACTION_Y)]
    out += [lane(lambda r, a=a: r.get("kind") == "corrective" and r.get("axis") == a, ACTION_Y) for a in AXES]
    out.append(lane(lambda r: r.get("kind") == "stop", ACTION_Y))
    out += [lane(lambda r, f=f: f in (r.get("notes") or ()), NOTES_Y) for f in NOTE_FLAGS]
    return tuple(out)


def add_timeline_plot(gui: Any) -> Any:
    """The chart (empty) in the current GUI container; its legend is :func:`legend_html`."""
    x, *ys = timeline_data([])
    return gui.add_uplot((x, *ys), ({"label": "scan time (s)"}, *SERIES), title="Decision timeline",
                         scales={"x": {"time": False}, "y": {"auto": False, "range": (-0.42, 1.08)}},
                         legend={"show": False}, aspect=1.8)


def legend_html() -> str:
    """The chart's legend (uPlot's own would list every lane as a row)."""
    def key(color: str, text: str, dash: bool = False) -> str:
        border = f"2px {'dashed' if dash else 'solid'} {color}"
        bg = "transparent" if dash else color
        return (f"<span style='white-space:nowrap;margin-right:8px'><span style='display:inline-block;width:11px;"
                f"height:{0 if dash else 8}px;border-top:{border};{'' if dash else f'border:{border};'}"
                f"background:{bg};margin-right:3px;vertical-align:middle'></span>{text}</span>")
    keys = [key("#ef4444", "P(stop)"), key("#ef4444", "stop threshold", True), key("#f59e0b", "P(corrective)"),
            key("rgba(96,165,250,0.6)", "stage 2"), key("#9ca3af", "routine (lane 1)")]
    keys += [key(AXIS_COLORS[a], f"corrective {a}") for a in AXES] + [key("#f8fafc", "stop")]
    keys += [key(NOTE_STYLE[f][1], f"{NOTE_STYLE[f][2]} (lane 2)") for f in NOTE_FLAGS]
    keys += [key("#4ade80", "stage-1 view score", True), key("#38bdf8", "stage-2 view score", True)]
    return (f"<div style='font-size:11px;line-height:1.6'>{''.join(keys)}<br><i>View scores: simulation only "
            "(a real robot has none).</i></div>")


class TimelineFeed:
    """The chart's data for the console's current scan, rebuilt only when a decision arrives."""

    def __init__(self) -> None:
        self.key: tuple[str, int] | None = None
        self.data: tuple[np.ndarray, ...] = timeline_data([])

    def update(self, timeline: ScanTimeline | None) -> bool:
        """Refresh from ``timeline``; True when the data changed (the panels then show them)."""
        key = None if timeline is None else (timeline.scan_id, len(timeline))
        if key == self.key:
            return False
        self.key = key
        self.data = timeline_data(list(timeline.entries) if timeline is not None else [])
        return True
