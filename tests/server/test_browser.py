"""End to end in a real headless Chromium, driven by Playwright: the operator page and the viser
tab as a sonographer uses them: e-stop, one click, disabled controls that say why, the live force
plot, the viser tab's own lease heartbeat and its e-stop shortcut.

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

import pytest
from console_helpers import TOKEN, Api, fresh_state, live_console, wait_until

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
