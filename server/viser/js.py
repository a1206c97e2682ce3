"""Javascript the viser console runs in each browser tab (viser's ``RunJavascriptMessage``).

- :func:`estop_js`: makes the EMERGENCY STOP button as prominent as the operator page's and
  binds Space / Esc to it (viser has no keyboard shortcuts of its own).
- :func:`lease_heartbeat_js`: while the tab holds the control lease, *the tab* sends a
  heartbeat every 150 ms over the API's WebSocket, as the operator page does. The server no
  longer renews a viser tab's lease on its behalf: a frozen but connected tab (its Javascript
  stopped) goes silent, the teleop watchdog holds, and the lease lapses like any client's.
"""
from __future__ import annotations

import json

ESTOP_LABEL = "EMERGENCY STOP (Space/Esc)"

_ESTOP = """
(() => {
  if (window.__ultrahitEstop) return;
  window.__ultrahitEstop = true;
  const LABEL = %(label)s;
  const find = () => [...document.querySelectorAll("button")].find((b) => b.textContent.trim() === LABEL);
  const style = () => {
    const b = find();
    if (!b || b.dataset.uhStyled) return;
    b.dataset.uhStyled = "1";
    Object.assign(b.style, {height: "64px", fontSize: "17px", fontWeight: "800", letterSpacing: "0.5px",
                            background: "#c8102e", border: "3px solid #fff", boxShadow: "0 0 0 3px #c8102e"});
    b.title = "Emergency stop: latches; the robot holds with reduced stiffness (keys: Space or Esc)";
  };
  new MutationObserver(style).observe(document.body, {childList: true, subtree: true});
  style();
  document.addEventListener("keydown", (ev) => {
    const t = document.activeElement ? document.activeElement.tagName : "";
    const typing = ["INPUT", "TEXTAREA", "SELECT"].includes(t);
    if (ev.key === "Escape" || (ev.key === " " && !typing)) {
      const b = find();
      if (b) { ev.preventDefault(); ev.stopPropagation(); b.click(); }
    }
  }, true);
})();
"""

_HEARTBEAT = """
(() => {
  const K = "__ultrahitLease";
  if (window[K]) window[K].stop();
  window[K] = null;
  const lease = %(lease)s;
  if (!lease) return;
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const url = proto + "//" + location.hostname + ":" + %(port)d + "/api/ws?stream=false";
  let ws = null, stopped = false;
  const beat = () => { if (ws && ws.readyState === 1) ws.send(JSON.stringify({type: "heartbeat", lease})); };
  const open = () => {
    ws = new WebSocket(url);
    ws.onopen = beat;  // the first heartbeat as soon as the socket is up, not a period later
    ws.onclose = () => { if (!stopped) setTimeout(open, 500); };
  };
  open();
  const timer = setInterval(beat, %(period_ms)d);
  window[K] = {stop() { stopped = true; clearInterval(timer); if (ws) ws.close(); }};
})();
"""


def estop_js() -> str:
    """Style the e-stop button and bind Space / Esc to it (idempotent per tab)."""
    return _ESTOP % {"label": json.dumps(ESTOP_LABEL)}


def lease_heartbeat_js(lease_id: str | None, api_port: int, period_ms: int = 150) -> str:
    """Start (or, with ``lease_id`` None, stop) the tab's own lease heartbeat to the API."""
    return _HEARTBEAT % {"lease": json.dumps(lease_id), "port": int(api_port), "period_ms": int(period_ms)}


def run_js(client: object, source: str) -> None:
    """Run ``source`` in one viser client's tab."""
    from viser import _messages
    conn = client._websock_connection  # type: ignore[attr-defined]
    conn.queue_message(_messages.RunJavascriptMessage(source=source))
