"""One viser client's control panel (each browser tab gets its own: its own token field and
control lease, so a token typed in one tab is never broadcast to the others).

Top to bottom: status banner and EMERGENCY STOP (always visible, large, Space / Esc), live
ultrasound (depth scale, orientation marker, optional vessel labels), status (stage, actions,
gate, force, scan timer, real-time factor, recording), force and torque plots of the last 10 s
with the safe-force line, then Control (token, take control, mode), Episode (subject from the
cohort lists, start condition) and tabs Teleop / Autonomous / Recording / Replay (a saved
episode frame by frame: :mod:`server.viser.replay`) / Scene (follow the probe, reset view,
vessels).

One click: with the token entered, *Start scan* takes control, switches to autonomous mode
and starts; *Start recording* likewise in teleop mode. Controls that cannot act say why.
The tab keeps its own lease alive (:mod:`server.viser.js`); the server never does it for it.
"""
from __future__ import annotations

import html
import logging
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from ultrahit.policies import available_policies

from ..errors import ConsoleError, LeaseRequired
from .camera import ProbeFollower, place_camera
from .js import ESTOP_LABEL, estop_js, lease_heartbeat_js, run_js
from .replay import ReplayControls
from .timeline import TimelineFeed, add_timeline_plot, legend_html

if TYPE_CHECKING:
    from ..console import ConsoleService

log = logging.getLogger(__name__)

# UltraBot's keyboard, row by row (u i o / j k l / 7 8 9 / 4 5 6): the probe's axes.
TELEOP_ROWS = (
    ("Translate z / x", (("up", "u", "−z"), ("forward", "i", "+x"), ("down", "o", "+z"))),
    ("Translate y / x", (("left", "j", "−y"), ("back", "k", "−x"), ("right", "l", "+y"))),
    ("Yaw / pitch", (("yaw-", "7", "↺z"), ("pitch+", "8", "+ry"), ("yaw+", "9", "↻z"))),
    ("Roll / pitch", (("roll-", "4", "−rx"), ("pitch-", "5", "−ry"), ("roll+", "6", "+rx"))),
)


#: The cohort selector: label shown -> the catalog's split (or the standard subjects).
COHORTS = {"standard subjects": "standard", "training cohort": "train", "validation cohort": "val",
           "test cohort": "test"}


def _label(name: str, key: str, axis: str) -> str:
    return f"{name} {axis} ({key})"


def disabled_reasons(snap: dict[str, Any]) -> dict[str, str | None]:
    """Why each control cannot act now (None: it can): shared by the viser panel and tests.
    Keys: teleop, save, discard, reset, start_scan, abort, start_recording."""
    latched = bool((snap.get("estop") or {}).get("latched"))
    scan_running = ((snap.get("scan") or {}).get("state")) == "running"
    rec = bool((snap.get("recording") or {}).get("active"))
    stop = "the emergency stop is latched (reset it first)"
    return {
        "teleop": stop if latched else ("an autonomous scan is running (abort it to steer by hand)" if scan_running
                                        else ("the console is in autonomous mode" if snap.get("mode") == "autonomous"
                                              else None)),
        "save": None if rec else "nothing is being recorded",
        "discard": None if rec else "nothing is being recorded",
        "reset": None if latched else "the emergency stop is not latched",
        "start_scan": stop if latched else ("a scan is running" if scan_running else
                                            ("an episode is being recorded (save or discard it)" if rec else None)),
        "abort": None if scan_running else "no scan is running",
        "start_recording": stop if latched else ("a scan is running" if scan_running else
                                                 ("already recording" if rec else None)),
    }


class ClientPanel:
    """GUI of one connected viser client."""

    def __init__(self, client: Any, service: "ConsoleService", scene: Any):
        import viser
        self.client, self.service, self.scene = client, service, scene
        self.lease_id: str | None = None
        self.window_s = float(service.config.plot_window_s)
        self._shown: dict[str, str] = {}
        gui = client.gui
        self.banner = gui.add_html("")
        self.estop_btn = gui.add_button(ESTOP_LABEL, color="red", icon=viser.Icon.HAND_STOP,
                                        hint="Latching stop: the robot holds with reduced stiffness until reset "
                                             "(keys: Space or Esc)")
        run_js(client, estop_js())
        self.estop_btn.on_click(lambda _e: self._estop())
        self.reset_btn = gui.add_button("Reset emergency stop", color="orange", visible=False,
                                        hint="Deliberate reset (needs the token); motion stays refused until then")
        self.reset_btn.on_click(lambda _e: self._do("Reset", self.service.reset_estop, lease=False))
        self.image = gui.add_image(np.zeros((512, 512, 3), np.uint8), label="Ultrasound (live)", format="jpeg",
                                   jpeg_quality=80)
        self.status = gui.add_html("")
        w = np.zeros(2)
        safe = service.env_config.sim.impedance.safe_force_n
        self.force_plot = gui.add_uplot(
            (w, w, w, w), ({"label": "t (s)"}, {"label": "contact N", "stroke": "#d33", "width": 2},
                           {"label": "total N", "stroke": "#36c", "width": 1},
                           {"label": f"safe {safe:g} N", "stroke": "#f90", "dash": (6, 4), "width": 1}),
            title="Force, last 10 s", scales={"x": {"time": False}, "y": {"auto": False, "range": (0.0, safe * 1.3)}},
            aspect=2.2)
        self.torque_plot = gui.add_uplot(
            (w, w, w, w), ({"label": "t (s)"}, {"label": "tx", "stroke": "#d33"}, {"label": "ty", "stroke": "#3a3"},
                           {"label": "tz", "stroke": "#36c"}),
            title="Torque N m, last 10 s", scales={"x": {"time": False}}, aspect=2.2)
        with gui.add_folder("Control"):
            self.token = gui.add_text("Token", "", hint="printed in the terminal when the console started "
                                                        "(or the ULTRAHIT_TOKEN variable)")
            self.operator = gui.add_text("Operator", "", hint="your name (recordings and the control lease)")
            # Blue: red is the emergency stop's colour only.
            self.take_btn = gui.add_button("Take control", color="blue", icon=viser.Icon.STEERING_WHEEL,
                                           hint="optional: Start scan / Start recording take control themselves")
            self.force_take = gui.add_checkbox("Take over from another client", False)
            self.take_btn.on_click(lambda _e: self._take())
            self.mode = gui.add_dropdown("Mode", ("teleop", "autonomous"), initial_value="teleop")
            # Server-side syncs (client None) are not the operator's choice.
            self.mode.on_update(lambda e: None if e.client is None else self._do(
                "Mode", lambda: self.service.set_mode(self.mode.value)))
            self.control_md = gui.add_markdown("")
        with gui.add_folder("Episode"):
            self.split = gui.add_dropdown("Cohort", tuple(COHORTS), initial_value="standard subjects",
                                          hint="the standard subjects, or a cohort of the simulated population")
            self.subject = gui.add_dropdown("Subject", ("standard", "standard-F", "standard-M"),
                                            initial_value="standard")
            self.split.on_update(lambda _e: self._fill_subjects())
            self.start = gui.add_dropdown("Start", ("good", "poor"), initial_value="good")
            self.motion = gui.add_dropdown("Patient", ("still", "moderate"), initial_value="still")
            self.seed = gui.add_number("Seed", 0, min=0, max=2**31 - 1, step=1)
            new = gui.add_button("New episode (place probe)")
            new.on_click(lambda _e: self._do("New episode", lambda: self.service.reset_episode(*self._episode())))
            here = gui.add_button("Continue from here")
            here.on_click(lambda _e: self._do("Continue", lambda: self.service.reset_episode(
                (self.service.state().get("episode") or {}).get("subject_id") or "standard", "here", "still", 0)))
        tabs = gui.add_tab_group()
        with tabs.add_tab("Teleop"):
            self.teleop_why = gui.add_markdown("")
            self.teleop_groups = []
            for title, row in TELEOP_ROWS:
                grp = gui.add_button_group(title, [_label(*a) for a in row])
                names = {_label(*a): a[0] for a in row}
                grp.on_click(lambda e, names=names: self._do(
                    "Teleop", lambda: self.service.teleop(names[e.target.value])))
                self.teleop_groups.append(grp)
            self.stop_stage = gui.add_button("Stop stage (x)", color="gray")
            self.stop_stage.on_click(lambda _e: self._do("Stop stage", lambda: self.service.teleop("stop")))
            gui.add_markdown("Keyboard shortcuts (UltraBot keys) work on the operator page.")
        with tabs.add_tab("Autonomous"):
            names = tuple(available_policies())
            # The console's default autonomous policy (ultrahit when its model loaded, else expert).
            dflt = service.autonomy.policy
            self.policy = gui.add_dropdown("Policy", names, initial_value=dflt if dflt in names
                                           else ("expert" if "expert" in names else names[0]))
            self.record_scan = gui.add_checkbox("Record this scan", False)
            self.go_btn = gui.add_button("Start scan", color="green", icon=viser.Icon.PLAYER_PLAY,
                                         hint="takes control and switches to autonomous mode if needed")
            self.go_btn.on_click(lambda _e: self._do("Start scan", self._start_scan, auto="autonomous"))
            self.abort_btn = gui.add_button("Abort scan", icon=viser.Icon.PLAYER_STOP)
            self.abort_btn.on_click(lambda _e: self._do("Abort scan", self.service.abort_scan))
            self.scan_why = gui.add_markdown("")
            self.scan_md = gui.add_markdown("No scan yet.")
            # The scan's decisions (server.viser.timeline), redrawn as they arrive.
            self.timeline_plot = add_timeline_plot(gui)
            gui.add_html(legend_html())
            self._timeline_key: tuple[str, int] | None = None
        with tabs.add_tab("Recording"):
            self.notes = gui.add_text("Notes", "", multiline=True)
            self.rec_btn = gui.add_button("Start recording", color="grape", icon=viser.Icon.PLAYER_RECORD,
                                          hint="takes control and switches to teleop mode if needed")
            self.rec_btn.on_click(lambda _e: self._do("Start recording", self._start_recording, auto="teleop"))
            self.save_btn = gui.add_button("Save episode", icon=viser.Icon.DEVICE_FLOPPY, disabled=True)
            self.save_btn.on_click(lambda _e: self._do(
                "Save episode", lambda: self.service.save_recording(self.notes.value or None), ok="saved"))
            self.discard_btn = gui.add_button("Discard episode", icon=viser.Icon.TRASH, disabled=True)
            self.discard_btn.on_click(lambda _e: self._do("Discard episode", self.service.discard_recording,
                                                          ok="discarded"))
            self.rec_why = gui.add_markdown("")
            gui.add_markdown("In teleop, press *Stop stage (x)* to end stage 1, then again to end stage 2.")
        with tabs.add_tab("Replay"):
            probe = service.env_config.probe
            self.replay = ReplayControls(client, service.replay, probe.footprint_mm * 1e-3, probe.depth_mm * 1e-3)
        with tabs.add_tab("Scene"):
            # The 3-D view: back to the probe on the neck, or keep it in view as it moves.
            self.follower = ProbeFollower(client)
            self.follow = gui.add_checkbox("Follow the probe", False, hint="the camera moves with the probe")
            self.follow.on_update(lambda _e: self.follower.set_enabled(self.follow.value))
            reset = gui.add_button("Reset view", hint="the camera back to the probe on the neck")
            reset.on_click(lambda _e: self._reset_view())
            vs = gui.add_checkbox("Show vessels", scene.vessels_visible)
            vs.on_update(lambda _e: scene.set_vessels_visible(vs.value))
            self.labels_on = gui.add_checkbox("Vessel labels on the image", False,
                                              hint="simulation only: names the lumens (CCA, ICA, ECA, IJV)")

    # --- actions ---------------------------------------------------------------------------------
    def _episode(self) -> tuple[str, str, str, int]:
        return self.subject.value, self.start.value, self.motion.value, int(self.seed.value)

    def _fill_subjects(self) -> None:
        cohort = COHORTS.get(self.split.value, "standard")
        if cohort == "standard":
            opts: tuple[str, ...] = ("standard", "standard-F", "standard-M")
        else:
            opts = tuple(self.service.catalog.split(cohort))
        self.subject.options = opts
        self.subject.value = opts[0]

    def _notify(self, title: str, body: str, color: str) -> None:
        try:
            self.client.add_notification(title, body, color=color, auto_close_seconds=6.0)
        except Exception:  # the client may just have gone
            pass

    def _do(self, what: str, fn: Callable[[], Any], lease: bool = True, ok: str | None = None,
            auto: str | None = None) -> None:
        """Run a console command for this client; refusals become a notification.
        ``auto`` (a mode): one click -- take control if this tab has none, switch to that mode."""
        try:
            if auto is not None:
                self._ensure_control()
                held = self.service.authorize(self.token.value.strip(), self.lease_id)
                with self.service.leases.serving(held):
                    if (self.service.state() or {}).get("mode") != auto:
                        self.service.set_mode(auto)
            if lease:
                if self.lease_id is None:
                    raise LeaseRequired("press 'Take control' first (with the console token)")
                held = self.service.authorize(self.token.value.strip(), self.lease_id)
                with self.service.leases.serving(held):
                    fn()
            else:
                self.service.check_token(self.token.value.strip())
                fn()
            if ok:
                self._notify(what, ok, "green")
        except ConsoleError as e:
            self._notify(f"{what} refused", e.message, "red")
        except ValueError as e:
            self._notify(f"{what} refused", str(e), "red")
        except Exception as e:
            log.exception("viser %s failed", what)
            self._notify(f"{what} failed", str(e), "red")

    def _estop(self) -> None:
        try:
            self.service.emergency_stop(f"viser #{self.client.client_id}")
        except ConsoleError as e:
            self._notify("EMERGENCY STOP", e.message, "red")

    def _acquire(self) -> str:
        who = (self.operator.value.strip() or "operator") + f" (viser #{self.client.client_id})"
        out = self.service.acquire_control(self.token.value.strip(), who, force=self.force_take.value,
                                           lease_id=self.lease_id)
        self.lease_id = out["lease_id"]
        # The tab itself keeps the lease alive from now on (see server.viser.js).
        run_js(self.client, lease_heartbeat_js(self.lease_id, self.service.config.api_port))
        return who

    def _ensure_control(self) -> None:
        """Have the lease (taking it with the token if this tab has none live)."""
        if self.lease_id is not None:
            try:
                self.service.leases.check(self.lease_id)
                return
            except ConsoleError:
                self.lease_id = None
        if not self.token.value.strip():
            raise LeaseRequired("enter the console token first (printed in the terminal at start)")
        self._acquire()

    def _take(self) -> None:
        try:
            who = self._acquire()
            self._notify("Control", f"you have control as {who}", "green")
        except ConsoleError as e:
            self._notify("Take control refused", e.message, "red")

    def _start_scan(self) -> None:
        self.service.start_scan(self.policy.value, *self._episode(), record=self.record_scan.value,
                                operator=self.operator.value.strip() or None, notes=self.notes.value)

    def _start_recording(self) -> None:
        self.service.start_recording(*self._episode(), operator=self.operator.value.strip(), notes=self.notes.value)

    def _reset_view(self) -> None:
        framing = self.scene.framing(self.service.state())
        if framing is not None:
            place_camera(self.client, framing)

    def release(self) -> None:
        """Give the lease back (the tab went away)."""
        if self.lease_id:
            self.service.leases.release(self.lease_id)
            self.lease_id = None

    # --- updates (viser update thread) ----------------------------------------------------------
    def _set(self, key: str, handle: Any, attr: str, value: str) -> None:
        if self._shown.get(key) != value:
            setattr(handle, attr, value)
            self._shown[key] = value

    def show_frame(self, rgb: np.ndarray) -> None:
        self.image.image = rgb

    def show_plots(self, t: np.ndarray, v: np.ndarray, safe: float) -> None:
        if len(t) < 2:
            return
        x = t - t[-1]
        keep = x >= -self.window_s  # the ring may hold more than the window when publishing was slow
        x, v = x[keep], v[keep]
        self.force_plot.data = (x, v[:, 0], v[:, 7], np.full_like(x, safe))
        self.torque_plot.data = (x, v[:, 4], v[:, 5], v[:, 6])

    def show_timeline(self, feed: TimelineFeed) -> None:
        """The current scan's decisions, sent only when this tab has not seen them."""
        if feed.key != self._timeline_key:
            self.timeline_plot.data = feed.data
            self._timeline_key = feed.key

    def show_state(self, snap: dict[str, Any], banner: str, status: str, scan_md: str) -> None:
        latched = bool((snap.get("estop") or {}).get("latched"))
        self._set("banner", self.banner, "content", banner)
        self._set("status", self.status, "content", status)
        self._set("scan", self.scan_md, "content", scan_md)
        if self._shown.get("reset") != str(latched):
            self.reset_btn.visible = latched
            self._shown["reset"] = str(latched)
        ctl = snap.get("control")
        mine = self.lease_id is not None and ctl is not None
        text = (f"**Control:** {html.escape(ctl['holder'])}{' (you)' if mine else ''}" if ctl
                else "**Control:** nobody — enter the token and press *Take control*")
        self._set("control", self.control_md, "content", text)
        mode = snap.get("mode")
        if mode in ("teleop", "autonomous") and self.mode.value != mode and self._shown.get("mode") != mode:
            self._shown["mode"] = mode
            self.mode.value = mode
        self._show_disabled(disabled_reasons(snap))

    def _show_disabled(self, why: dict[str, str | None]) -> None:
        """Disable what cannot act and say why (button groups cannot be disabled: hidden)."""
        key = repr(sorted(why.items()))
        if self._shown.get("why") == key:
            return
        self._shown["why"] = key
        for grp in self.teleop_groups:
            grp.visible = why["teleop"] is None
        self.stop_stage.disabled = why["teleop"] is not None
        self.teleop_why.content = f"*Teleop pad disabled: {why['teleop']}.*" if why["teleop"] else ""
        self.save_btn.disabled = why["save"] is not None
        self.discard_btn.disabled = why["discard"] is not None
        self.rec_btn.disabled = why["start_recording"] is not None
        self.rec_why.content = (f"*Save / Discard disabled: {why['save']}.*" if why["save"] else "") + (
            f" *Start recording disabled: {why['start_recording']}.*" if why["start_recording"] else "")
        self.go_btn.disabled = why["start_scan"] is not None
        self.abort_btn.disabled = why["abort"] is not None
        self.scan_why.content = f"*Start scan disabled: {why['start_scan']}.*" if why["start_scan"] else ""
