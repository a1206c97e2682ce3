"""The viser tab's *Replay* controls: scrub through a saved episode, frame by frame.

An episode dropdown (the console's dataset, newest first, refreshed when a save changes it), a
frame slider, step / play / pause and a speed; the recorded frame (the stored PNG, decoded, shown
losslessly), the step's action and labels, and the recorded probe pose in the 3-D view: a green
probe and its image plane, in this tab's own scene (another tab replaying another episode sees
its own).
Every value comes from :class:`server.replay.ReplayLibrary`, which reads through the project's
dataset reader, so what is shown is exactly what was saved.

Playback advances on the viser update thread (:meth:`ReplayControls.tick`), at the dataset's
decision rate times the speed; nothing here runs on the simulation thread.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from ..errors import ConsoleError
from ..replay import ReplayFrame, ReplayLibrary

log = logging.getLogger(__name__)

NONE_SAVED = "(no saved episode yet)"
SPEEDS = {"0.5×": 0.5, "1×": 1.0, "2×": 2.0, "4×": 4.0}
PLAYBACK = ("◀ step", "play", "pause", "step ▶")
GHOST_COLOR = (40, 200, 90)
#: How often the episode list is checked against the dataset (a stat of info.json, unless it changed).
REFRESH_S = 2.0


def _md(text: Any) -> str:
    """Literal text in viser's Markdown."""
    out = str(text)
    for ch in "\\`*_$[]<>|":
        out = out.replace(ch, "\\" + ch)
    return out


def _num(v: Any, fmt: str = ".2f") -> str:
    return "n/a" if v is None else format(float(v), fmt)


def episode_label(row: dict[str, Any]) -> str:
    """One dropdown entry: index, subject, start, length, outcome."""
    outcome = "success" if row.get("success") else "failure"
    return (f"#{row['episode_index']} · {row.get('subject_id')} · {row.get('start_condition')} · "
            f"{row.get('length')} frames · {outcome}")


def frame_markdown(fr: ReplayFrame) -> str:
    """The step's decision and labels, as a table."""
    a = fr.action_view()
    kind = "stop (ends the stage)" if a["stop"] else ("routine" if a["routine"] else "corrective")
    lab = fr.labels
    rows = [("Step", f"{fr.frame_index + 1} / {fr.length} · t = {fr.timestamp:.2f} s"),
            ("Stage", str(lab.get("stage"))), ("Action", f"**{_md(a['name'])}** — {kind}"),
            ("label.gate", f"{lab.get('gate')} ({'corrective' if lab.get('gate') else 'routine'})"),
            ("label.stop", str(lab.get("stop")))]
    if "action" in lab:  # rollout datasets: the expert's label beside what was executed
        rows.append(("label.action", _md(lab["action"])))
    d = lab.get("distances")
    if isinstance(d, dict):
        rows.append(("d1..d6", " · ".join(_num(v) for v in d.values())))
    vs = lab.get("view_scores")
    if isinstance(vs, dict):
        rows.append(("View scores (simulation only)", " · ".join(f"{_md(k)} {_num(v)}" for k, v in vs.items())))
    f = fr.force_torque
    rows.append(("Force (sensor)", f"|f| {float(np.linalg.norm(f[:3])):.2f} N"))
    p = fr.pose
    rows.append(("Probe (world)", f"{1000 * p[0]:.1f}, {1000 * p[1]:.1f}, {1000 * p[2]:.1f} mm"))
    return "\n".join(["| | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows])


class ReplayControls:
    """The Replay tab of one viser client (built inside the tab's GUI container)."""

    def __init__(self, client: Any, library: ReplayLibrary, footprint_m: float, depth_m: float):
        self.client, self.library = client, library
        self._lock = threading.RLock()
        self._labels: dict[str, int] = {}
        self._episode: int | None = None
        self._length = 0
        self._fps = 1.5
        self.index: int | None = None  #: the frame shown (None: none)
        self.shown: ReplayFrame | None = None
        self.playing = False
        self._next_due = 0.0
        self._last_refresh = 0.0
        gui = client.gui
        self.episode = gui.add_dropdown("Episode", (NONE_SAVED,), initial_value=NONE_SAVED,
                                        hint="a saved episode of the console's dataset")
        self.episode.on_update(lambda _e: self.select(self._labels.get(self.episode.value)))
        self.slider = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0, disabled=True)
        self.slider.on_update(lambda _e: self.show(int(self.slider.value)))
        self.playback = gui.add_button_group("Playback", PLAYBACK)
        self.playback.on_click(lambda e: self.command(e.target.value))
        self.speed = gui.add_dropdown("Speed", tuple(SPEEDS), initial_value="1×",
                                      hint="times the recording's decision rate")
        self.in_3d = gui.add_checkbox("Recorded probe in the 3-D view", True,
                                      hint="green: the probe pose and image plane of the step shown")
        self.in_3d.on_update(lambda _e: self._show_ghost())
        self.image = gui.add_image(np.zeros((256, 256, 3), np.uint8), label="Recorded frame (as saved)",
                                   format="png")
        self.info = gui.add_markdown("Pick a saved episode.")
        gui.add_markdown("*The 3-D view shows the live subject; the green probe is where the recorded "
                         "probe was (world frame).*")
        sc = client.scene
        self.ghost = sc.add_frame("/replay/probe", show_axes=True, axes_length=0.02, axes_radius=0.001,
                                  visible=False)
        sc.add_box("/replay/probe/face", dimensions=(0.012, footprint_m, 0.004), position=(0, 0, -0.002),
                   color=GHOST_COLOR, opacity=0.8, cast_shadow=False)
        # Image plane as in the live scene: local x = probe y (columns), local y = probe z (depth).
        self.plane = sc.add_image("/replay/probe/bmode", np.zeros((64, 64, 3), np.uint8), render_width=footprint_m,
                                  render_height=depth_m, format="png",
                                  wxyz=(0.5, 0.5, 0.5, 0.5), position=(0.0, 0.0, depth_m / 2), cast_shadow=False)
        hw = footprint_m / 2
        corners = np.array([[0, -hw, 0], [0, hw, 0], [0, hw, depth_m], [0, -hw, depth_m]], dtype=np.float32)
        sc.add_line_segments("/replay/probe/outline", np.stack([corners, np.roll(corners, -1, axis=0)], axis=1),
                             colors=GHOST_COLOR, thickness=3.0, thickness_units="screen")
        self.refresh(force=True)

    # --- episodes ------------------------------------------------------------------------------
    def refresh(self, force: bool = False) -> None:
        """Re-list the saved episodes (at most every :data:`REFRESH_S`, unless ``force``)."""
        now = time.monotonic()
        if not force and now - self._last_refresh < REFRESH_S:
            return
        self._last_refresh = now
        try:
            rows = self.library.episodes()
        except ConsoleError as e:  # a save in progress: next time
            log.debug("replay list: %s", e.message)
            return
        # Newest first: the dropdown then opens on the latest recording.
        labels = {episode_label(r): int(r["episode_index"]) for r in reversed(rows)}
        with self._lock:
            if labels == self._labels:
                return
            self._labels = labels
            self.episode.options = tuple(labels) or (NONE_SAVED,)
            # (Setting options may reset the value; keep the episode being replayed.)
            if self._episode is not None:
                keep = next((k for k, v in labels.items() if v == self._episode), None)
                if keep is not None and self.episode.value != keep:
                    self.episode.value = keep

    def select(self, episode_index: int | None) -> None:
        """Load an episode and show its first frame."""
        with self._lock:
            if episode_index is None or episode_index == self._episode:
                return
            try:
                ep = self.library.episode(episode_index)
            except ConsoleError as e:
                self.info.content = f"*{_md(e.message)}*"
                return
            self.playing = False
            self._episode, self._length, self._fps = episode_index, int(ep["length"]), float(ep["fps"])
            self.index = None
            # A one-frame episode still needs a slider range.
            self.slider.max = max(1, self._length - 1)
            self.slider.disabled = False
            self.show(0)

    # --- frames ----------------------------------------------------------------------------------
    def show(self, index: int) -> None:
        """Show frame ``index`` of the selected episode (clamped to the episode)."""
        with self._lock:
            if self._episode is None:
                return
            index = int(min(max(index, 0), self._length - 1))
            if index == self.index:
                return
            try:
                fr = self.library.frame(self._episode, index)
            except ConsoleError as e:
                self.info.content = f"*{_md(e.message)}*"
                return
            self.index, self.shown = index, fr
            rgb = np.repeat(fr.image[:, :, None], 3, axis=2)
            self.image.image = rgb
            self.info.content = frame_markdown(fr)
            if int(self.slider.value) != index:
                self.slider.value = index  # (its callback finds the frame shown and returns)
            self.ghost.position, self.ghost.wxyz = fr.pose[:3], fr.pose[3:7]
            self.plane.image = rgb[::2, ::2]
            self._show_ghost()

    def _show_ghost(self) -> None:
        self.ghost.visible = bool(self.in_3d.value) and self.shown is not None

    def command(self, what: str) -> None:
        """A playback button: step back, play, pause, step forward."""
        with self._lock:
            if self._episode is None:
                return
            if what == "play":
                if self.index is not None and self.index >= self._length - 1:
                    self.show(0)  # play again from the start
                self.playing, self._next_due = True, time.monotonic() + self._interval()
            elif what == "pause":
                self.playing = False
            else:
                self.playing = False
                self.show((self.index or 0) + (1 if what == PLAYBACK[3] else -1))

    def _interval(self) -> float:
        return 1.0 / max(1e-3, self._fps * SPEEDS.get(self.speed.value, 1.0))

    def tick(self, now: float | None = None) -> None:
        """Advance a playing replay (viser update thread); keep the episode list current."""
        self.refresh()
        if not self.playing:
            return
        now = time.monotonic() if now is None else now
        with self._lock:
            if not self.playing or now < self._next_due:
                return
            nxt = (self.index or 0) + 1
            if nxt >= self._length:
                self.playing = False  # the end: stays on the last frame
                return
            self.show(nxt)
            self._next_due = now + self._interval()
