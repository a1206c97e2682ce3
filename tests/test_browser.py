"""End to end in a real headless Chromium: open the operator page, press the emergency stop
with the mouse, see the robot state change (page and API)."""
from __future__ import annotations

import pytest

from console_helpers import Api, fresh_state, live_console
from server.headless import HeadlessChromium, find_chromium

pytestmark = pytest.mark.browser

if find_chromium() is None:
    pytest.skip("chromium is not installed: run scripts/install_test_deps.sh (make test does)",
                allow_module_level=True)


def _click(page, selector: str) -> None:
    """A real mouse click (press + release) at the element's centre."""
    box = page.evaluate(f"(() => {{ const r = document.querySelector({selector!r}).getBoundingClientRect();"
                        f" return [r.x + r.width / 2, r.y + r.height / 2]; }})()")
    for kind in ("mousePressed", "mouseReleased"):
        page.call("Input.dispatchMouseEvent", {"type": kind, "x": box[0], "y": box[1], "button": "left",
                                               "clickCount": 1})


def test_operator_page_emergency_stop(tmp_path):
    with live_console(tmp_path) as srv, HeadlessChromium(width=1300, height=900) as browser:
        api = Api(srv, "browser-test")
        api.acquire()
        api.ok(api.post("/api/teleop/action", {"action": "forward"}))  # a motion in progress
        page = browser.open(srv.api_url + "/")
        page.wait_for("document.getElementById('conn') && document.getElementById('conn').textContent === 'live'",
                      timeout=30)
        page.wait_for("document.getElementById('s-estop').textContent === 'released'", timeout=10)
        assert "EMERGENCY" in page.evaluate("document.getElementById('estop').textContent")
        assert fresh_state(api)["estop"]["latched"] is False

        _click(page, "#estop")

        banner = page.wait_for("document.getElementById('banner').className.includes('stop') && "
                               "document.getElementById('banner').textContent", timeout=10)
        assert "EMERGENCY STOP LATCHED" in banner
        assert "LATCHED" in page.evaluate("document.getElementById('s-estop').textContent")
        s = fresh_state(api)
        assert s["estop"]["latched"] is True and s["estop"]["source"] == "operator page"
        assert s["action"]["current"] is None
        r = api.post("/api/teleop/action", {"action": "forward"})
        assert r.status_code == 409
        page.screenshot(tmp_path / "operator_estop.png")
        page.close()
