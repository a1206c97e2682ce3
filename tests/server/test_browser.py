"""End to end in a real headless Chromium, driven by Playwright: the operator page and the viser
tab as a sonographer uses them: e-stop, one click, disabled controls that say why, the live force
plot, the viser tab's own lease heartbeat and its e-stop shortcut, its 3-D view of the probe on
the neck (follow, reset), and the replay of a recorded episode in both.

Playwright (the ``dev`` extra) drives the system's Chromium (``executable_path``, installed by
``scripts/install_test_deps.sh``): no browser of Playwright's own is downloaded
(``pip install playwright`` brings none, and ``playwright install`` is never run). Clicks and keys
are real input events at the element, after Playwright has seen it visible, enabled and not
covered.
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Any, Iterator

import cv2
import httpx
import numpy as np
import pytest
from console_helpers import TOKEN, Api, fresh_state, live_console, wait_until

from server.viser.camera import ViewFramer, quat_wxyz_to_matrix, segment_hits
from ultrahit.data import ULTRASOUND_IMAGE_KEY, DatasetReader

pytestmark = pytest.mark.browser

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed: pip install -e '.[dev]'")

CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")
CHROMIUM = next((c for c in CHROMIUM_CANDIDATES if os.access(c, os.X_OK)), None) or shutil.which("chromium")
if CHROMIUM is None:
    pytest.skip("chromium is not installed: run scripts/install_test_deps.sh (make test does)",
                allow_module_level=True)

# Software WebGL, so viser's 3-D canvas renders without a GPU; and no network of Chromium's own.
FLAGS = ["--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--disable-default-apps", "--mute-audio"]

#: Where screenshots go besides the test's tmp dir (set to keep them).
SHOTS = os.environ.get("ULTRAHIT_SCREENSHOTS")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """One Chromium for the module; each test opens its own context (a fresh profile)."""
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            yield b
        finally:
            b.close()


def open_page(browser: Any, url: str, width: int, height: int) -> Any:
    """A new tab of its own context on ``url`` (not waiting for the 3-D scene to load)."""
    page = browser.new_context(viewport={"width": width, "height": height}).new_page()
    page.goto(url, wait_until="commit", timeout=60_000)
    return page


def wait_js(page: Any, expression: str, timeout: float = 20.0) -> Any:
    """Poll a JS expression until it is truthy and return its value (an expression that throws,
    e.g. on an element not there yet while the page loads, counts as not yet)."""
    handle = page.wait_for_function(f"() => {{ try {{ return ({expression}); }} catch (e) {{ return false; }} }}",
                                    timeout=timeout * 1000, polling=100)
    return handle.json_value()


def _shot(page: Any, tmp_path: Path, name: str) -> Path:
    out = tmp_path / name
    page.screenshot(path=str(out))
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / name))
    return out


class Clicks:
    """Real mouse clicks at the element's centre (Playwright's), counted."""

    def __init__(self, page: Any):
        self.page, self.n = page, 0

    def __call__(self, selector: str) -> None:
        self.page.click(selector, timeout=10_000)
        self.n += 1


def _type(page: Any, selector: str, text: str) -> None:
    page.fill(selector, text)  # focus, type (an input event), as a person would
    page.dispatch_event(selector, "change")
    page.evaluate(f"document.querySelector({selector!r}).blur()")


def _live(page: Any) -> None:
    wait_js(page, "document.getElementById('conn') && document.getElementById('conn').textContent === 'live'",
            timeout=30)


def test_operator_page_emergency_stop(tmp_path, browser):
    with live_console(tmp_path) as srv:
        api = Api(srv, "browser-test")
        api.acquire()
        api.ok(api.post("/api/teleop/action", {"action": "forward"}))  # a motion in progress
        page = open_page(browser, srv.api_url + "/", 1300, 900)
        _live(page)
        wait_js(page, "document.getElementById('s-estop').textContent === 'released'", timeout=10)
        assert "EMERGENCY" in page.evaluate("document.getElementById('estop').textContent")
        assert fresh_state(api)["estop"]["latched"] is False

        Clicks(page)("#estop")

        banner = wait_js(page, "document.getElementById('banner').className.includes('stop') && "
                         "document.getElementById('banner').textContent", timeout=10)
        assert "EMERGENCY STOP LATCHED" in banner
        assert "LATCHED" in page.evaluate("document.getElementById('s-estop').textContent")
        s = fresh_state(api)
        assert s["estop"]["latched"] is True and s["estop"]["source"] == "operator page"
        assert s["action"]["current"] is None
        r = api.post("/api/teleop/action", {"action": "forward"})
        assert r.status_code == 409
        _shot(page, tmp_path, "operator_estop.png")
        page.context.close()


def test_one_click_scan_disabled_reasons_and_force_plot(tmp_path, browser):
    """With the token typed once, Start scan is ONE click: the page takes control, switches to
    autonomous mode and starts (it took five steps before)."""
    with live_console(tmp_path) as srv:
        api = Api(srv, "observer")
        page = open_page(browser, srv.api_url + "/", 1400, 1500)
        _live(page)
        wait_js(page, "document.querySelectorAll('#pad button').length === 12", timeout=20)
        # Without the token, Start scan is disabled and says why.
        assert page.evaluate("document.getElementById('start-scan').disabled") is True
        assert "token" in page.evaluate("document.getElementById('why-scan').textContent")
        # Nothing recorded: Save/Discard disabled with the reason; e-stop not latched: no reset.
        assert page.evaluate("document.getElementById('rec-save').disabled") is True
        assert "nothing is being recorded" in page.evaluate("document.getElementById('rec-save').title")
        assert page.evaluate("document.getElementById('reset-estop').disabled") is True
        # Plain words: a cohort selector; the scripted trials on their own (research) tab.
        assert page.evaluate("document.querySelector('#split').parentElement.textContent").startswith("Cohort")
        assert page.evaluate("document.getElementById('trials-card').offsetParent") is None
        _type(page, "#token", TOKEN)
        wait_js(page, "!document.getElementById('start-scan').disabled", timeout=5)
        assert fresh_state(api)["mode"] == "teleop" and fresh_state(api)["control"] is None

        click = Clicks(page)
        click("#start-scan")
        s = wait_until(lambda: (lambda st: st if (st.get("scan") or {}).get("state") == "running" else None)(
            api.state()), 30, what="the scan to run")
        assert click.n == 1
        assert s["mode"] == "autonomous" and "operator page" in s["control"]["holder"]
        # During the scan the teleop pad is disabled and says why.
        wait_js(page, "document.getElementById('why-teleop').textContent.includes('autonomous scan is running')",
                timeout=10)
        assert page.evaluate("document.querySelector('#pad button').disabled") is True
        # The force plot is drawn (normal + total + limit) and the legend shows values.
        wait_js(page, "document.getElementById('force-legend').textContent.includes('total')", timeout=10)
        lit = page.evaluate("(() => { const c = document.getElementById('force-plot'); const d = c.getContext('2d')"
                            ".getImageData(0, 0, c.width, c.height).data; let n = 0;"
                            " for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 0) n++; return n; })()")
        assert lit > 500
        time.sleep(1.5)
        _shot(page, tmp_path, "operator_scan.png")
        if not page.evaluate("document.getElementById('abort-scan').disabled"):  # (a quick scan may be over)
            click("#abort-scan")
        wait_until(lambda: (api.state().get("scan") or {}).get("state") in ("aborted", "done"), 30, what="scan end")
        # Start recording: one click too (back to teleop).
        before = click.n
        # The button enables once the page has seen the scan end (one state message later); a
        # click on it before then does nothing, as for a person.
        wait_js(page, "!document.getElementById('rec-start').disabled", timeout=10)
        click("#rec-start")
        wait_until(lambda: api.state()["recording"]["active"], 20, what="recording")
        assert click.n - before == 1 and fresh_state(api)["mode"] == "teleop"
        wait_js(page, "!document.getElementById('rec-save').disabled", timeout=5)
        assert page.evaluate("document.getElementById('why-rec').textContent").find("nothing is being") < 0
        click("#tab-research")
        assert page.evaluate("document.getElementById('trials-card').offsetParent !== null")
        page.context.close()


def _viser_panel(srv):
    """The newest connected tab's panel: a tab whose socket reconnects while it loads (software
    WebGL on a loaded machine) gets a new client, and the old panel's messages go nowhere."""
    return wait_until(lambda: next(reversed(list(srv.viser.panels.values())), None), 60, what="a viser client panel")


def _settled(page, timeout: float = 90.0) -> None:
    """Wait until the tab's Javascript answers promptly (loading the 3-D scene with software
    WebGL blocks it for seconds: a tab that busy *should* lose a lease, so tests take control
    only once it is responsive, as a person clicking would)."""
    end, quick = time.monotonic() + timeout, 0
    while time.monotonic() < end and quick < 5:
        t = time.monotonic()
        page.evaluate("1")
        quick = quick + 1 if time.monotonic() - t < 0.25 else 0
        time.sleep(0.3)


def test_viser_tab_keeps_its_own_lease_and_loses_it_when_frozen(tmp_path, browser):
    # The product's default lease (10 s): a tab on a starved machine (software WebGL beside the
    # whole suite) can go silent for more than 5 s; the lapse is checked either way.
    with live_console(tmp_path, viser=True, viser_detail="light", lease_timeout_s=10.0) as srv:
        page = open_page(browser, srv.viser_url + "/", 1300, 900)
        wait_js(page, "[...document.querySelectorAll('button')].some(b => b.textContent.includes('EMERGENCY STOP'))",
                timeout=60)
        _settled(page)
        for attempt in range(3):
            panel = _viser_panel(srv)  # (taken after the tab settled: see _viser_panel)
            panel.token.value = TOKEN
            panel._take()
            lease = srv.service.leases.current()
            assert lease is not None and lease.lease_id == panel.lease_id
            # The tab's own heartbeat renews it. A tab still busy (software WebGL on a loaded
            # machine) past the lease before its first heartbeat loses the lease, by design,
            # as does a tab whose socket reconnected (its lease goes with the old client): it
            # then takes control again; one that never keeps a lease in three tries fails.
            got = wait_until(lambda lease=lease: "heartbeat" if lease.last_seen > lease.acquired_at + 0.1 else
                             "lapsed" if srv.service.leases.current() is not lease else None, 30,
                             what="the tab's first heartbeat or the lease's lapse")
            if got == "heartbeat":
                break
            assert attempt < 2, "the viser tab lost its lease before its first heartbeat in 3 tries"
        time.sleep(14.0)  # well past the lease timeout: the tab's heartbeat keeps it
        assert srv.service.leases.current() is not None and "viser" in srv.service.leases.holder()
        _shot(page, tmp_path, "viser.png")
        devtools = page.context.new_cdp_session(page)
        devtools.send("Debugger.enable")
        devtools.send("Debugger.pause")  # the tab freezes (its Javascript stops), the socket stays open
        try:
            wait_until(lambda: srv.service.leases.current() is None, 25, what="the frozen tab's lease to lapse")
            assert srv.viser.panels  # still connected
        finally:
            devtools.send("Debugger.resume")
        page.context.close()


def test_viser_estop_keyboard_shortcut_and_colours(tmp_path, browser):
    with live_console(tmp_path, viser=True, viser_detail="light") as srv:
        page = open_page(browser, srv.viser_url + "/", 1300, 900)
        wait_js(page, "[...document.querySelectorAll('button')].some(b => b.textContent.includes('EMERGENCY STOP') "
                "&& b.dataset.uhStyled)", timeout=60)
        _settled(page)
        panel = _viser_panel(srv)
        # One click in the viser tab too: Start scan's handler takes control and sets the mode.
        panel.token.value = TOKEN
        assert panel.go_btn.disabled is False and srv.service.state()["mode"] == "teleop"
        panel._do("Start scan", panel._start_scan, auto="autonomous")  # what the button's click runs
        st = wait_until(lambda: (lambda s: s if (s.get("scan") or {}).get("state") == "running" else None)(
            srv.service.state()), 30, what="the viser scan")
        assert st["mode"] == "autonomous" and "viser" in st["control"]["holder"]
        wait_until(lambda: panel.go_btn.disabled and not panel.teleop_groups[0].visible, 10,
                   what="Start scan disabled, teleop pad hidden")
        h = page.evaluate("[...document.querySelectorAll('button')].find(b => b.textContent.includes("
                          "'EMERGENCY STOP')).getBoundingClientRect().height")
        assert h >= 60  # as prominent as the operator page's
        take_bg = page.evaluate("getComputedStyle([...document.querySelectorAll('button')].find(b => "
                                "b.textContent.trim() === 'Take control')).backgroundColor")
        stop_bg = page.evaluate("getComputedStyle([...document.querySelectorAll('button')].find(b => "
                                "b.textContent.includes('EMERGENCY STOP'))).backgroundColor")
        assert take_bg != stop_bg
        page.evaluate("document.activeElement && document.activeElement.blur()")
        page.keyboard.press("Space")
        s = wait_until(lambda: (lambda st: st if st["estop"]["latched"] else None)(srv.service.state()), 10,
                       what="the e-stop from the Space key")
        assert s["estop"]["source"].startswith("viser")
        assert s["scan"]["state"] == "aborted"
        page.context.close()


def test_operator_page_shows_the_learned_policy_live(tmp_path, sim_run, browser):
    """Default policy ``ultrahit`` (and why) preselected; during its scan the page shows the
    stage, the stop probability, the gate's choice and probability and the corrector's top."""
    with live_console(tmp_path, policy="ultrahit", run=sim_run) as srv:
        api = Api(srv, "observer")
        page = open_page(browser, srv.api_url + "/", 1400, 1500)
        _live(page)
        wait_js(page, "document.getElementById('policy').value === 'ultrahit'", timeout=20)
        assert "loaded from" in wait_js(page, "document.getElementById('autonomy').textContent", timeout=10)
        _type(page, "#token", TOKEN)
        wait_js(page, "!document.getElementById('start-scan').disabled", timeout=5)
        Clicks(page)("#start-scan")
        wait_js(page, "document.getElementById('d-stop').textContent.includes('%')", timeout=60)
        wait_js(page, "document.getElementById('d-top').textContent.includes('%')", timeout=30)
        gate = page.evaluate("document.getElementById('d-gate').textContent")
        assert "P(corrective)" in gate and ("routine" in gate or "corrective" in gate)
        assert page.evaluate("document.querySelector('#decision tr.other').classList.contains('hidden')")
        assert (fresh_state(api)["scan"] or {}).get("policy") == "ultrahit"
        _shot(page, tmp_path, "operator_learned.png")
        if not page.evaluate("document.getElementById('abort-scan').disabled"):
            Clicks(page)("#abort-scan")
        page.context.close()


# --- The viser tab's 3-D view and replay (issue 28 §1, §4) -----------------------------------
# The view opens on the probe on the neck: with the camera pose and field of view the tab itself
# reports to viser, the probe's face and its image plane project into the part of the canvas the
# control panel leaves free, large enough to read, with no Panda link on the lines of sight; the
# screenshot shows the image plane's outline there. Follow the probe / Reset view act. A recorded
# episode replays in the tab frame for frame as the dataset reader reads it.

ESTOP_SHOWN = "[...document.querySelectorAll('button')].some(b => b.textContent.includes('EMERGENCY STOP'))"


def _camera(client: Any, timeout: float = 30.0) -> dict[str, Any]:
    """The camera the tab reports (pose, vertical fov, canvas size in pixels)."""
    def get() -> dict[str, Any] | None:
        try:
            c = client.camera
            return {"position": np.array(c.position), "wxyz": np.array(c.wxyz), "look_at": np.array(c.look_at),
                    "fov": float(c.fov), "width": int(c.image_width), "height": int(c.image_height)}
        except AssertionError:  # no report yet
            return None
    return wait_until(get, timeout, what="the tab's camera state")


def project(cam: dict[str, Any], points: np.ndarray) -> np.ndarray:
    """Pixel coordinates ``(N, 3)``: u (right), v (down), depth, of world points seen by ``cam``
    (viser's camera: OpenCV axes, x right, y down, z forward; ``fov`` vertical)."""
    R = quat_wxyz_to_matrix(cam["wxyz"])
    p = (np.atleast_2d(points) - cam["position"]) @ R  # world -> camera: R^T (p - t)
    f = cam["height"] / 2 / np.tan(cam["fov"] / 2)
    u = cam["width"] / 2 + f * p[:, 0] / p[:, 2]
    v = cam["height"] / 2 + f * p[:, 1] / p[:, 2]
    return np.stack([u, v, p[:, 2]], axis=1)


def plane_corners(probe7: np.ndarray, footprint: float, depth: float) -> np.ndarray:
    p, R = np.asarray(probe7[:3]), quat_wxyz_to_matrix(probe7[3:7])
    return np.array([p + R @ np.array([0.0, y, z]) for y in (-footprint / 2, footprint / 2) for z in (0.0, depth)])


def changed_pixels(a_path: Any, b_path: Any, right: float) -> np.ndarray:
    """Where two screenshots differ (left of ``right``: the canvas the panel leaves free)."""
    a, b = (cv2.imread(str(p)).astype(int) for p in (a_path, b_path))
    mask = np.abs(a - b).max(axis=2) > 40
    mask[:, int(right):] = False
    return mask


def settled_shot(page: Any, tmp_path: Path, name: str, right: float, box: tuple[int, int, int, int],
                 timeout: float = 60.0) -> Path:
    """A screenshot once the rendering has settled: two in a row that differ outside ``box``
    in under 0.2 % of the free canvas (software WebGL finishes loading the scene's lighting
    and textures seconds after the first frames)."""
    x0, y0, x1, y1 = box
    prev, end, n = None, time.monotonic() + timeout, 0
    while True:
        n += 1
        path = _shot(page, tmp_path, f"{n}-{name}")
        if prev is not None:
            changed = changed_pixels(prev, path, right)
            changed[max(0, y0):y1, max(0, x0):x1] = False
            if changed.sum() < 0.002 * right * changed.shape[0] or time.monotonic() > end:
                final = tmp_path / name
                final.write_bytes(path.read_bytes())
                return final
        prev = path
        time.sleep(1.0)


def test_viser_view_frames_the_probe_on_the_neck(tmp_path, browser):
    with live_console(tmp_path, viser=True, viser_detail="light") as srv:
        page = open_page(browser, srv.viser_url + "/", 1000, 700)
        page.set_default_timeout(180_000)  # screenshots of software WebGL on a loaded machine
        wait_js(page, ESTOP_SHOWN, timeout=180)
        _settled(page, timeout=180)
        panel = _viser_panel(srv)
        client, scene = panel.client, srv.viser.scene
        framing = scene.framing(srv.service.state())
        assert framing is not None and framing.clear, framing
        # The server placed the tab's camera: the tab reports it back.
        cam = wait_until(lambda: (lambda c: c if np.linalg.norm(c["look_at"] - framing.target) < 1e-3 and
                                  np.linalg.norm(c["position"] - framing.eye) < 1e-3 else None)(_camera(client)),
                         60, what="the tab's camera at the probe framing")
        width, height = page.evaluate("[innerWidth, innerHeight]")
        assert (cam["width"], cam["height"]) == (width, height)
        # The projection is the tab's: what it looks at is the canvas centre.
        u, v, d = project(cam, cam["look_at"])[0]
        assert abs(u - width / 2) < 2 and abs(v - height / 2) < 2 and d > 0

        snap = srv.service.state()
        probe7, q = np.array(snap["robot"]["pose"]), np.array(snap["robot"]["q"])
        free_right = page.evaluate("[...document.querySelectorAll('button')].find(b => b.textContent.includes("
                                   "'EMERGENCY STOP')).getBoundingClientRect().left") - 10
        corners = plane_corners(probe7, scene.footprint, scene.depth)
        pts = project(cam, np.vstack([probe7[:3], corners]))
        assert (pts[:, 2] > 0.05).all(), "the probe is behind the camera or inside its near range"
        assert ((pts[:, 0] > 0) & (pts[:, 0] < free_right) & (pts[:, 1] > 0) & (pts[:, 1] < height)).all(), \
            f"the probe or its image plane lies outside the free canvas (x < {free_right:.0f}): {pts[:, :2]}"
        span = np.ptp(pts[:, :2], axis=0)
        assert span.max() > 60, f"the image plane spans only {span} px: the probe is a speck in the distance"
        # No Panda link between the camera and the probe face, image plane or housing; the eye
        # is not inside the arm.
        framer = ViewFramer(scene.arm, scene.depth)
        tris = framer.arm_triangles(q)
        for target in framer.sight_targets(probe7):
            assert not segment_hits(tris, cam["position"], target), f"an arm link hides {target}"
        assert np.min(np.linalg.norm(tris.reshape(-1, 3) - cam["position"], axis=1)) > 0.05

        # The screenshot shows the probe's image plane (texture, outline, axes) where the
        # projection puts it: shown, hidden, shown again, the pixels that change with it lie in
        # its box. A pixel counts only where the hidden shot differs from both shown ones and
        # those two agree (software WebGL on a loaded machine can still be finishing the scene's
        # textures and lighting, which changes pixels once, not with the probe), and only inside
        # a solid patch: software rasterisation draws the floor grid's one-pixel lines a little
        # differently from frame to frame, which an opening of the mask removes.
        x0, y0 = np.floor(pts[:, :2].min(axis=0)).astype(int) - 15
        x1, y1 = np.ceil(pts[:, :2].max(axis=0)).astype(int) + 15
        box = (int(x0), int(y0), int(x1), int(y1))
        before = settled_shot(page, tmp_path, "viser_view_before.png", free_right, box)
        scene.probe.visible = False
        try:
            hidden = settled_shot(page, tmp_path, "viser_view_plane_hidden.png", free_right, box)
        finally:
            scene.probe.visible = True
        shown = settled_shot(page, tmp_path, "viser_view.png", free_right, box)
        changed = (changed_pixels(hidden, shown, free_right) & changed_pixels(hidden, before, free_right)
                   & ~changed_pixels(before, shown, free_right))
        changed = cv2.morphologyEx(changed.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)) > 0
        inside = int(changed[max(0, y0):y1, max(0, x0):x1].sum())
        assert inside >= 500, f"the image plane is not seen where the probe projects ({inside} px in {box})"
        assert inside >= 0.9 * changed.sum(), f"{changed.sum() - inside} changed pixels lie outside the probe's box"
        assert np.ptp(cv2.imread(str(shown))[:, :int(free_right)]) > 100  # a rendered scene, not a blank canvas

        # Follow the probe (the Scene tab's checkbox; set here as its click would, since a click
        # into a tab busy with software WebGL can wait for minutes): the camera follows the probe.
        page.get_by_role("tab", name="Scene").click()
        panel.follow.value = True
        assert panel.follower.enabled
        api = Api(srv, "view-test")
        api.acquire()
        before_cam, before_probe = _camera(client)["look_at"], probe7[:3]
        for _ in range(2):  # 2 mm sideways, one decision after the other
            api.ok(api.post("/api/teleop/action", {"action": "right", "wait": True}))
            wait_until(lambda: not (lambda a: a["current"] or a["queued"])(api.state()["action"]), 60,
                       what="the motion to finish")
        after_probe = np.array(srv.service.state()["robot"]["pose"][:3])
        assert np.linalg.norm(after_probe - before_probe) > 1e-3  # it moved

        def followed() -> bool:
            moved = _camera(client)["look_at"] - before_cam
            return bool(np.linalg.norm(moved - (np.array(srv.service.state()["robot"]["pose"][:3]) - before_probe))
                        < 1e-3)
        wait_until(followed, 10, what="the camera to follow the probe")
        # Reset view: the camera somewhere else, then back at the probe framing.
        panel.follow.value = False
        assert not panel.follower.enabled
        client.camera.position = (1.5, 1.5, 1.5)
        client.camera.look_at = (0.0, 0.0, 0.0)
        wait_until(lambda: np.linalg.norm(_camera(client)["position"] - 1.5) < 1e-3, 10, what="the camera moved away")
        panel._reset_view()  # what the Reset view button runs
        again = scene.framing(srv.service.state())
        wait_until(lambda: np.linalg.norm(_camera(client)["position"] - again.eye) < 1e-3, 10,
                   what="the camera back at the probe")
        api.close()
        page.context.close()


def test_viser_replays_a_recorded_episode(tmp_path, browser):
    with live_console(tmp_path, viser=True, viser_detail="light") as srv:
        api = Api(srv, "replay-test")
        api.acquire()
        api.ok(api.post("/api/recordings/start", {"subject": "standard", "start": "good", "operator": "Dr Ada"}))
        for a in ("forward", "l", "stop", "yaw+", "x"):
            api.ok(api.post("/api/teleop/action", {"action": a, "wait": True}))
        wait_until(lambda: api.state()["recording"]["frames"] == 5, 10, what="5 frames")
        api.ok(api.post("/api/recordings/save", {"notes": "replay in viser"}))
        api.close()
        page = open_page(browser, srv.viser_url + "/", 1100, 1100)
        page.set_default_timeout(180_000)  # screenshots of software WebGL on a loaded machine
        wait_js(page, ESTOP_SHOWN, timeout=180)
        _settled(page, timeout=180)
        panel = _viser_panel(srv)
        rp = panel.replay
        page.get_by_role("tab", name="Replay").click()
        wait_until(lambda: rp.index == 0, 30, what="the saved episode listed and its first frame shown")

        reader = DatasetReader(srv.config.dataset_root)
        positions = reader.episode_positions(0)
        # The playback buttons' clicks run command() (called here: a click into a tab busy with
        # software WebGL can wait for minutes).
        rp.command("step ▶")
        rp.command("step ▶")
        assert rp.index == 2 and rp.slider.value == 2 and "stop" in rp.info.content
        rp.command("◀ step")
        assert rp.index == 1
        rp.command("play")
        wait_until(lambda: rp.index == len(positions) - 1 and not rp.playing, 30, what="play to the end")
        time.sleep(0.5)
        _shot(page, tmp_path, "viser_replay.png")
        # Frame for frame: the image shown, the 3-D probe pose and the labels are the reader's.
        for i, p in enumerate(positions):
            rp.show(i)
            want = reader.frame(p)
            assert np.array_equal(rp.image.image[:, :, 0], want[ULTRASOUND_IMAGE_KEY][:, :, 0]), i
            assert rp.shown.png == reader.image_bytes(ULTRASOUND_IMAGE_KEY, reader.global_index(p))
            assert np.allclose(rp.ghost.position, want["observation.state"][:3], atol=0, rtol=0)
            assert np.allclose(rp.ghost.wxyz, want["observation.state"][3:7] / np.linalg.norm(
                want["observation.state"][3:7]), atol=1e-6)
            assert rp.shown.action == int(want["action"]) and rp.shown.labels["stage"] == int(want["label.stage"])
            assert rp.ghost.visible
        page.context.close()


SHIPPED_MODEL = Path(__file__).resolve().parents[2] / "models" / "ultrahit-cpu"


def test_learned_scan_shows_its_timeline_and_links_its_report(tmp_path, browser):
    """A learned scan (the shipped model; scans cut at 8 s of scan time, so it ends by the
    timeout): the decision timeline fills as the decisions arrive, and when the scan ends its
    outcome line names the failure class and the end-of-scan report is linked, its PNGs loading."""
    if not (SHIPPED_MODEL / "stop").is_dir():
        pytest.skip("the shipped model models/ultrahit-cpu is not in this checkout")
    from console_helpers import make_config

    from server.app import ConsoleServer
    from ultrahit.env import EnvConfig
    srv = ConsoleServer(make_config(tmp_path, policy="ultrahit"), EnvConfig(max_scan_time_s=8.0)).start()
    try:
        api = Api(srv, "observer")
        page = open_page(browser, srv.api_url + "/", 1400, 1700)
        _live(page)
        wait_js(page, "document.getElementById('policy').value === 'ultrahit'", timeout=20)
        _type(page, "#token", TOKEN)
        wait_js(page, "!document.getElementById('start-scan').disabled", timeout=5)
        Clicks(page)("#start-scan")
        # During the scan: the decisions reach the plot (P(stop), its threshold, the action lane).
        wait_js(page, "window.uhTimeline.rows().length >= 3", timeout=120)
        lit = page.evaluate("(() => { const c = document.getElementById('timeline-plot'); const d = c.getContext('2d')"
                            ".getImageData(0, 0, c.width, c.height).data; let n = 0;"
                            " for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 0) n++; return n; })()")
        assert lit > 1500
        page.hover("#timeline-plot")
        hover = wait_js(page, "document.getElementById('timeline-hover').textContent", timeout=5)
        assert "P(stop)" in hover and "stage 1" in hover and "view scores (sim only)" in hover
        legend = page.evaluate("document.getElementById('timeline-legend').textContent")
        for text in ("P(stop)", "stop threshold", "P(corrective)", "corrective yaw", "force guard", "loop escape",
                     "revisit", "sim only"):
            assert text in legend, (text, legend)
        scores = page.evaluate("document.getElementById('timeline-scores').parentElement.textContent")
        assert "simulation only" in scores
        # The scan ends by the timeout: a failure, named by its class; the report is linked.
        line = wait_js(page, "document.getElementById('scan-status').textContent.includes('failure class') && "
                       "document.getElementById('scan-status').textContent", timeout=180)
        assert "FAILED" in line and ("timeout" in line or "motion loop" in line)
        wait_js(page, "document.getElementById('report-png') !== null", timeout=300)
        sid = api.state()["scan"]["scan_id"]
        assert page.evaluate("document.getElementById('report-png').getAttribute('href')") == \
            f"/api/scans/{sid}/report.png"
        for link in ("report-png", "timeline-png"):  # each figure loads and decodes in the page
            size = page.evaluate("(id) => new Promise((ok) => { const im = new Image(); im.onload = () => "
                                 "ok([im.naturalWidth, im.naturalHeight]); im.onerror = () => ok(null); "
                                 "im.src = document.getElementById(id).href; })", link)
            assert size and size[0] > 1000 and size[1] > 400, (link, size)
        assert "saved in" in page.evaluate("document.getElementById('scan-report').textContent")
        # Every decision of the scan is on the plot.
        decisions = api.ok(api.get(f"/api/scans/{sid}"))["decisions"]
        assert page.evaluate("window.uhTimeline.rows().length") == decisions
        _shot(page, tmp_path, "operator_timeline_report.png")
        page.context.close()
    finally:
        srv.stop()


#: Upper bound of each wait of the operator-page replay test (they end when the condition holds;
#: generous for a loaded machine: the console and Chromium run at a low priority there).
REPLAY_WAIT_S = 240.0


def _replay_shows(page: Any, index: int, timeout: float = REPLAY_WAIT_S) -> None:
    """Wait until the operator page's replay shows frame ``index`` of episode 0 (loaded, drawn)."""
    wait_js(page, f"(() => {{ const s = uhReplay.state(); return s.episode === 0 && s.frame === {index} && "
            f"s.want === {index} && !s.loading && "
            f"document.getElementById('rp-image').dataset.frame === '0/{index}'; }})()", timeout=timeout)


def _replay_image(page: Any) -> tuple[bytes, np.ndarray]:
    """The replay's image as the page shows it: the PNG bytes of its ``data:`` URL (what the page
    got from GET .../frames/{i}) and the pixels Chromium decoded from them (grey: R = G = B)."""
    import base64
    got = page.evaluate("""async () => {
        const im = document.getElementById('rp-image');
        await im.decode();
        const c = document.createElement('canvas');
        c.width = im.naturalWidth; c.height = im.naturalHeight;
        const g = c.getContext('2d');
        g.drawImage(im, 0, 0);
        const d = g.getImageData(0, 0, c.width, c.height).data;
        const grey = new Array(c.width * c.height);
        let ok = true;
        for (let i = 0; i < grey.length; i++) {
            grey[i] = d[4 * i];
            if (d[4 * i + 1] !== d[4 * i] || d[4 * i + 2] !== d[4 * i] || d[4 * i + 3] !== 255) ok = false;
        }
        return {src: im.src, w: c.width, h: c.height, grey, ok};
    }""")
    head = "data:image/png;base64,"
    assert got["src"].startswith(head) and got["ok"]
    return base64.b64decode(got["src"][len(head):]), np.asarray(got["grey"], np.uint8).reshape(got["h"], got["w"])


def _text(page: Any, element_id: str) -> str:
    return page.evaluate(f"document.getElementById({element_id!r}).textContent")


def test_operator_page_replays_a_recorded_episode(tmp_path, browser):
    """The operator page's Replay tab: the empty list says so; an episode recorded meanwhile
    (teleop, 5 steps) opens by itself; step / slider / play show the frame the dataset reader
    returns for that index (the PNG bytes the page shows, and their decoded pixels) with its step,
    action and labels; a failed load shows the server's error; the end of the episode is said.
    The replay only sends GETs (no lease taken, nothing moves), the teleop keys are off while it
    is shown, and the e-stop stays visible and works from it (button, and Space on its slider)."""
    with live_console(tmp_path) as srv:
        page = browser.new_context(viewport={"width": 1300, "height": 1000}).new_page()
        page.set_default_timeout(REPLAY_WAIT_S * 1000)
        page.goto(srv.api_url + "/", wait_until="commit", timeout=REPLAY_WAIT_S * 1000)
        wait_js(page, "document.getElementById('conn').textContent === 'live'", timeout=REPLAY_WAIT_S)

        def click(selector: str) -> None:  # a real click (Playwright: visible, enabled, not covered)
            page.click(selector, timeout=REPLAY_WAIT_S * 1000)

        click("#tab-replay")
        wait_js(page, "document.getElementById('rp-msg').textContent.includes('No saved episodes yet')",
                timeout=REPLAY_WAIT_S)
        assert page.evaluate("document.getElementById('rp-play').disabled && "
                             "document.getElementById('rp-episode').disabled")

        api = Api(srv, "replay-test")
        api.http.timeout = httpx.Timeout(REPLAY_WAIT_S)
        api.acquire()
        api.ok(api.post("/api/recordings/start", {"subject": "standard", "start": "good", "operator": "Dr Ada"}))
        for a in ("forward", "l", "stop", "yaw+", "x"):
            api.ok(api.post("/api/teleop/action", {"action": a, "wait": True}))
        wait_until(lambda: api.state()["recording"]["frames"] == 5, REPLAY_WAIT_S, what="5 frames")
        api.ok(api.post("/api/recordings/save", {"notes": "replay on the page"}))
        api.ok(api.post("/api/control/release"))
        before = api.state()
        requests: list[tuple[str, str]] = []
        page.on("request", lambda r: requests.append((r.method, r.url)))

        _replay_shows(page, 0)  # listed at the next poll, the newest opened by itself
        assert "#0" in page.evaluate("document.getElementById('rp-episode').selectedOptions[0].textContent")
        reader = DatasetReader(srv.config.dataset_root)
        positions = reader.episode_positions(0)

        def check(i: int, step: str, action: str) -> None:
            _replay_shows(page, i)
            p = positions[i]
            png, pixels = _replay_image(page)
            assert png == reader.image_bytes(ULTRASOUND_IMAGE_KEY, reader.global_index(p)), i  # byte for byte
            want = reader.frame(p)
            assert np.array_equal(pixels, want[ULTRASOUND_IMAGE_KEY][:, :, 0]), i
            assert _text(page, "rp-step").startswith(f"{step} / 5 · frame {i} ·"), _text(page, "rp-step")
            assert _text(page, "rp-action") == action
            assert _text(page, "rp-stage").startswith(str(int(want["label.stage"])))
            assert _text(page, "rp-gate").startswith(str(int(want["label.gate"])))
            assert _text(page, "rp-stop").startswith(str(int(want["label.stop"])))
            state = want["observation.state"]
            assert _text(page, "rp-pose").startswith(f"x {1000 * state[0]:.1f} · y {1000 * state[1]:.1f} · "
                                                     f"z {1000 * state[2]:.1f} mm")
            assert _text(page, "rp-force").startswith(f"|f| {np.linalg.norm(state[7:10].astype(np.float64)):.2f} N")
            assert "not recorded in this dataset" in _text(page, "rp-expert")  # a teleop demonstration

        check(0, "1", "forward — routine")
        click("#rp-fwd")
        click("#rp-fwd")
        check(2, "3", "stop — ends the stage")
        click("#rp-back")
        check(1, "2", "right — corrective")
        page.fill("#rp-slider", "3")  # the slider (an input event, as a drag gives)
        check(3, "4", "yaw+ — routine")
        click("#rp-fwd")
        check(4, "5", "stop — ends the stage")
        click("#rp-fwd")  # past the last step
        assert "End of episode 0" in _text(page, "rp-msg")
        page.select_option("#rp-speed", "4")
        drawn = page.evaluate("uhReplay.state().framesShown")
        click("#rp-play")  # from the end: again from the start, to the end (6 steps/s)
        wait_js(page, "!uhReplay.state().playing && document.getElementById('rp-msg').textContent"
                ".includes('End of episode 0')", timeout=REPLAY_WAIT_S)
        assert page.evaluate("uhReplay.state().framesShown") - drawn == 5  # every step, in turn
        check(4, "5", "stop — ends the stage")

        # A failed load says what the server said, and shows no stale frame.
        page.evaluate("uhReplay.open(7)")
        msg = wait_js(page, "document.getElementById('rp-msg').textContent.includes('could not be loaded') && "
                      "document.getElementById('rp-msg').textContent", timeout=REPLAY_WAIT_S)
        assert "no episode 7" in msg and "saved episodes: 0..0" in msg, msg
        assert page.evaluate("!document.getElementById('rp-image').hasAttribute('src')")
        assert _text(page, "rp-step") == "—"
        page.select_option("#rp-episode", "0")
        check(0, "1", "forward — routine")

        # Replay only reads: GETs, none that takes control or moves; nothing moved, nobody holds control.
        assert requests and all(m == "GET" for m, _ in requests), requests
        assert not [u for _, u in requests if any(k in u for k in ("/control", "/teleop", "/mode", "/episode"))]
        after = api.state()
        assert after["action"] == before["action"] and after["episode"]["steps"] == before["episode"]["steps"]
        assert api.ok(api.get("/api/control"))["lease"] is None

        # With this tab holding control, the teleop keys do nothing while the replay is shown; ← / → step.
        click("#tab-operate")
        _type(page, "#token", TOKEN)
        click("#take")
        wait_until(lambda: (api.ok(api.get("/api/control"))["lease"] or {}).get("holder", "").endswith(
            "(operator page)"), REPLAY_WAIT_S, what="the page holds control")
        click("#tab-replay")
        requests.clear()
        for key in ("i", "l", "x", "ArrowRight"):
            page.keyboard.press(key)
        check(1, "2", "right — corrective")
        time.sleep(0.5)
        assert not [u for _, u in requests if "/teleop" in u], requests
        s = api.state()
        assert s["action"]["current"] is None and s["episode"]["steps"] == before["episode"]["steps"]
        assert (api.ok(api.get("/api/control"))["lease"] or {}).get("holder", "").endswith("(operator page)")

        # The emergency stop, from the replay: Space on its slider, then the button (visible, not covered).
        page.focus("#rp-slider")
        page.keyboard.press("Space")
        wait_until(lambda: api.state()["estop"]["latched"], REPLAY_WAIT_S, what="e-stop latched by Space")
        assert api.state()["estop"]["source"] == "operator page (Space)"
        api.ok(api.post("/api/estop/reset", {"confirm": True}))
        wait_until(lambda: not api.state()["estop"]["latched"], REPLAY_WAIT_S, what="e-stop reset")
        assert page.is_visible("#estop")
        click("#estop")
        wait_until(lambda: api.state()["estop"]["latched"], REPLAY_WAIT_S, what="e-stop latched by its button")
        assert api.state()["estop"]["source"] == "operator page"
        wait_js(page, "document.getElementById('banner').textContent.includes('EMERGENCY STOP LATCHED')",
                timeout=REPLAY_WAIT_S)
        click("#rp-fwd")  # the replay goes on under a latched stop (it only reads)
        check(2, "3", "stop — ends the stage")
        _shot(page, tmp_path, "operator_replay.png")
        api.close()
        page.context.close()
