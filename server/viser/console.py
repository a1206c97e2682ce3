"""The viser 3-D console: the shared scene, one panel per client, and the update thread.

The update thread only reads the simulation's snapshot, display frame and force history
(copies published by the simulation thread); panels send commands through
:class:`~server.console.ConsoleService`. Nothing here touches MuJoCo.
"""
from __future__ import annotations

import html
import logging
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ..image_overlay import ImageGeometry, annotate
from ..scan_report import outcome_line
from .camera import Framing, place_camera
from .panel import ClientPanel
from .scene import SceneView
from .timeline import TimelineFeed

if TYPE_CHECKING:
    from ..console import ConsoleService

log = logging.getLogger(__name__)


def _fmt_action(a: dict[str, Any]) -> str:
    cur = a.get("current")
    s = f"<b>{html.escape(cur)}</b> {int(100 * a.get('progress', 0))}%" if cur else "—"
    if a.get("queued"):
        s += f" (next: {html.escape(a['queued'])})"
    return s


def banner_html(snap: dict[str, Any]) -> str:
    e = snap.get("estop") or {}
    if e.get("latched"):
        return ("<div style='background:#c00;color:#fff;padding:8px;border-radius:6px;font-weight:700'>"
                "EMERGENCY STOP LATCHED — robot holding with reduced stiffness; motion refused until reset"
                f"<br><span style='font-weight:400'>by {html.escape(str(e.get('source', '')))}, "
                f"hold latency {e.get('latency_ms', '?')} ms</span></div>")
    ep = snap.get("episode") or {}
    color = {"running": "#1a7f37", "ready": "#2f6fb3", "done": "#666"}.get(ep.get("state"), "#666")
    wd = snap.get("watchdog")
    extra = f"<br><span style='font-weight:400'>{html.escape(wd)}</span>" if wd else ""
    return (f"<div style='background:{color};color:#fff;padding:8px;border-radius:6px;font-weight:700'>"
            f"{html.escape(str(snap.get('mode', '')).upper())} — episode {html.escape(str(ep.get('state', '—')))}"
            f"{extra}</div>")


def status_html(snap: dict[str, Any]) -> str:
    ep, act, rob = snap.get("episode") or {}, snap.get("action") or {}, snap.get("robot") or {}
    rec = snap.get("recording") or {}
    rec_s = (f"<span style='color:#c00;font-weight:700'>● REC</span> episode {rec.get('episode_index')} — "
             f"{rec.get('frames')} frames, {html.escape(rec.get('operator', ''))}"
             + (f" <b>[{html.escape(rec['interrupted'])}]</b>" if rec.get("interrupted") else "")
             if rec.get("active") else "not recording")
    force, total = rob.get("contact_force_n"), rob.get("total_force_n")
    rows = [
        ("Recording", rec_s),
        ("Subject", f"{html.escape(str(ep.get('subject_id', '—')))} · {ep.get('start', '')} start · "
                    f"{ep.get('motion', '')}"),
        ("Stage", f"<b>{ep.get('stage', '—')}</b> "
                  f"({'transverse → bifurcation' if ep.get('stage') == 1 else 'longitudinal ICA'})"),
        ("Action", _fmt_action(act)),
        ("Last action", html.escape(str(act.get("last") or "—"))),
        ("Gate", _gate_cell(snap)),
        ("Force", f"normal {force:.2f} N · total {total if total is not None else float('nan'):.2f} N "
                  f"(safe {rob.get('safe_force_n', 0):g} N)" if force is not None else "—"),
        ("Scan timer", f"{ep.get('scan_time_s', 0):.1f} s · {ep.get('steps', 0)} decisions"),
        ("Real-time factor", f"{snap.get('rtf', 0):.2f} · display {snap.get('display', {}).get('fps', 0):.0f} fps"),
    ]
    if ep.get("result"):
        r = ep["result"]
        rows.append(("Result", f"Final-ICA {'yes' if r.get('final_ica') else 'no'}, Pass-ICA "
                               f"{'yes' if r.get('pass_ica') else 'no'} ({html.escape(str(r.get('reason')))})"))
    body = "".join(f"<tr><td style='color:#666;padding-right:8px'>{k}</td><td>{v}</td></tr>" for k, v in rows)
    msg = html.escape(str(snap.get("message", "")))
    return f"<table style='font-size:13px'>{body}</table><div style='font-size:12px;color:#555'>{msg}</div>"


def _gate_cell(snap: dict[str, Any]) -> str:
    gate = snap.get("gate")
    if not gate:
        return "— (no gated policy)"
    p = (snap.get("decision") or {}).get("gate_prob")
    return html.escape(gate) + (f" · P(corrective) {100 * p:.0f}%" if p is not None else "")


def _md(text: Any) -> str:
    """Text shown literally in viser's Markdown (paths and messages hold _, *, $ and backticks)."""
    out = str(text)
    for ch in "\\`*_$[]<>|":
        out = out.replace(ch, "\\" + ch)
    return out


def _pct(p: Any) -> str:
    return "— (not evaluated)" if p is None else f"{100 * float(p):.1f} %"


def decision_markdown(snap: dict[str, Any]) -> str:
    """The default autonomous policy and the policy's last decision: for a learned policy the
    stage, the stop probability, the gate's choice and probability and the corrector's top
    actions; for another, what its decision carries."""
    a = snap.get("autonomy") or {}
    lines = [f"Default policy: **{_md(a['policy'])}** — {_md(a['reason'])}"] if a else []
    d = snap.get("decision")
    if not d:
        return "\n\n".join(lines)
    head = f"**Decision:** `{d['action']}`" + (f" · {d['gate']}" if d.get("gate") else "") + \
           (f" — {_md(d['note'])}" if d.get("note") else "")
    lines.append(head)
    if d.get("learned"):
        gp = d.get("gate_prob")
        rows = [("Stage", str(d.get("stage"))), ("Stop Model P(stop)", _pct(d.get("stop_prob"))),
                ("Gate P(corrective)", _pct(gp))]
        for name, p in d.get("corrector_top") or []:
            rows.append((f"Corrector: {name}", _pct(p)))
        if not d.get("corrector_top"):
            rows.append(("Corrector", "— (not evaluated)"))
        wait = d.get("wait_ms")
        rows.append(("Inference", f"{d.get('infer_ms')} ms (T = {d.get('T')})"
                                  + (f", answered in {wait:.1f} ms" if wait is not None else "")))
        lines.append("\n".join(["| | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows]))
    elif d.get("extras"):
        lines.append("Carries: " + ", ".join(f"{_md(k)} = {_md(v)}" for k, v in d["extras"].items()))
    return "\n\n".join(lines)


def scan_markdown(snap: dict[str, Any]) -> str:
    s = snap.get("scan")
    extra = decision_markdown(snap)
    if not s:
        return "No scan yet." + (f"\n\n{extra}" if extra else "")
    txt = f"**{s['scan_id']}** {s['policy']} on {s['subject_id']}: **{s['state']}**, {s['decisions']} decisions, " \
          f"{s['corrections']} corrections"
    if s.get("state") != "running":  # the outcome, naming the failure class (server.scan_report)
        txt += f"\n\n**{_md(outcome_line(s))}**"
    return txt + (f"\n\n{extra}" if extra else "")


class ViserConsole:
    """Starts the viser server and keeps every client's view current."""

    #: Before the robot is known only (world frame: robot base at the origin, the neck ~0.45 m
    #: out along +x, the feet toward +y); otherwise the camera frames the probe (.camera).
    CAMERA = ((1.00, 0.42, 0.50), (0.40, 0.0, 0.15))
    #: Follow-the-probe camera updates per second (each one makes the tab re-render).
    FOLLOW_HZ = 10.0

    def __init__(self, service: "ConsoleService", host: str, port: int, update_hz: float = 40.0,
                 detail: str = "full"):
        import viser
        self.service = service
        self.server = viser.ViserServer(host=host, port=port, label="UltraHiT Console", verbose=False)
        # Dark: the white Panda and the translucent neck need contrast to be read at a glance.
        self.server.gui.configure_theme(control_width="large", show_share_button=False, show_logo=False,
                                        dark_mode=True, brand_color=(47, 111, 179))
        # (Blue brand: red belongs to the emergency stop alone.)
        # (The default environment map is bundled with viser; named presets are fetched from a
        # CDN, which a lab network may not reach -- so keep the default.)
        self.server.scene.configure_default_lights(True, cast_shadow=False)
        probe = service.env_config.probe
        self.scene = SceneView(self.server, probe.footprint_mm * 1e-3, probe.depth_mm * 1e-3,
                               service.env_config.sim.workspace, detail=detail)
        self.server.initial_camera.position, self.server.initial_camera.look_at = self.CAMERA
        self._episode_key: Any = None  # the episode the initial camera (viser's own reset view) frames
        self._reframe_at: float | None = None
        self.geometry = ImageGeometry(depth_mm=float(probe.depth_mm), width_mm=float(probe.footprint_mm))
        self.panels: dict[int, ClientPanel] = {}
        self._lock = threading.Lock()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self.update_hz = update_hz
        self._quit = threading.Event()
        self.timeline = TimelineFeed()  # the current scan's decisions, for every panel's timeline chart
        self._last_follow = 0.0
        self._thread = threading.Thread(target=self._run, name="viser-update", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def _connect(self, client: Any) -> None:
        panel = ClientPanel(client, self.service, self.scene)
        self._place_camera(client)
        with self._lock:
            self.panels[client.client_id] = panel

    def _place_camera(self, client: Any) -> None:
        """Point a new client's camera at the probe on the neck (the initial-camera defaults
        were not applied reliably). Viser knows a client's camera only after its first
        report, so if it has none yet, do it on that first report."""
        def place(_cam: Any = None) -> None:
            if getattr(client, "_ultrahit_camera_set", False):
                return
            framing = self.scene.framing(self.service.state())
            if framing is None:
                framing = Framing(np.array(self.CAMERA[0]), np.array(self.CAMERA[1]), "default", False)
            if place_camera(client, framing):
                client._ultrahit_camera_set = True
        place()
        if not getattr(client, "_ultrahit_camera_set", False):
            client.camera.on_update(place)

    def _disconnect(self, client: Any) -> None:
        with self._lock:
            panel = self.panels.pop(client.client_id, None)
        if panel is not None:
            panel.release()  # its lease goes: a teleop motion in progress is then held by the watchdog

    def _frame_episode(self, snap: dict[str, Any], now: float) -> None:
        """Aim viser's own *Reset view* (the initial camera) at the probe of a new episode,
        once the probe has settled at its start (1 s after the episode changed)."""
        ep = snap.get("episode") or {}
        key = (id(self.service.backend.env), ep.get("subject_id"), ep.get("start"), ep.get("seed"))
        if key != self._episode_key:
            self._episode_key, self._reframe_at = key, now + 1.0
        if self._reframe_at is not None and now >= self._reframe_at:
            self._reframe_at = None
            framing = self.scene.framing(snap)
            if framing is not None:
                self.server.initial_camera.position = framing.eye
                self.server.initial_camera.look_at = framing.target

    def stop(self) -> None:
        self._quit.set()
        self._thread.join(timeout=3)
        self.server.stop()

    def _run(self) -> None:
        period = 1.0 / self.update_hz
        last_frame, last_slow, last_plane = -1, 0.0, 0.0
        while not self._quit.is_set():
            t0 = time.perf_counter()
            try:
                last_frame, last_slow, last_plane = self._update(last_frame, last_slow, last_plane)
            except Exception:  # keep the display alive through a bad frame
                log.exception("viser update failed")
            self._quit.wait(max(0.0, period - (time.perf_counter() - t0)))

    def _update(self, last_frame: int, last_slow: float, last_plane: float) -> tuple[int, float, float]:
        svc = self.service
        snap = svc.state()
        with self._lock:
            panels = list(self.panels.values())
        now = time.perf_counter()
        anat = svc.backend.anatomy
        if anat is not None:
            self.scene.set_anatomy(anat)
        rob = snap.get("robot")
        if rob:
            self.scene.update_robot(np.array(rob["q"]), np.array(rob["pose"]))
            if rob.get("patient_pose"):
                self.scene.update_patient(np.array(rob["patient_pose"]))
            self._frame_episode(snap, now)
        fid, img = svc.loop.display_frame()
        if img is not None and fid != last_frame:
            # Depth scale (cm) and orientation marker always; vessel labels for the panels
            # that asked (simulation only). annotate() gives BGR; viser wants RGB.
            plain = annotate(img, self.geometry)[:, :, ::-1]
            labelled = None
            for p in panels:
                if p.labels_on.value:
                    if labelled is None:
                        labelled = annotate(img, self.geometry, svc.loop.display_labels())[:, :, ::-1]
                    p.show_frame(labelled)
                else:
                    p.show_frame(plain)
            # The 3-D image plane at 4 Hz: each new texture costs the browser a decode (and a
            # visible hitch with software WebGL); the live panel image runs at full rate.
            if now - last_plane > 0.25:
                self.scene.update_image(img)
                last_plane = now
            last_frame = fid
        if now - last_slow > 0.2:
            t, v = svc.loop.history.series()
            safe = float((rob or {}).get("safe_force_n", 10.0))
            banner, status, scan = banner_html(snap), status_html(snap), scan_markdown(snap)
            run = svc.loop.scan  # its timeline's chart data are rebuilt only when a decision arrived
            self.timeline.update(run.timeline if run is not None else None)
            for p in panels:  # (no lease renewal here: each tab heartbeats itself, see server.viser.js)
                p.show_state(snap, banner, status, scan)
                p.show_plots(t, v, safe)
                p.show_timeline(self.timeline)
            last_slow = now
        if now - self._last_follow >= 1.0 / self.FOLLOW_HZ:
            self._last_follow = now
            for p in panels:
                if rob:
                    p.follower.update(np.array(rob["pose"][:3]))
                p.replay.tick()
        return last_frame, last_slow, last_plane
