"""Clients the console benchmarks use: a WebSocket state reader and headless-Chromium viewers
of the operator page and the viser console. All talk to 127.0.0.1 only and stop by themselves."""
from __future__ import annotations

import json
import threading
import time
from typing import Any


class StateStreamReader:
    """Counts /api/ws state messages on a background thread."""

    def __init__(self, api_url: str):
        self.url = api_url.replace("http", "ws", 1) + "/api/ws"
        self.count = 0
        self.last: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from websockets.sync.client import connect
        with connect(self.url, open_timeout=10) as ws:
            while not self._stop.is_set():
                try:
                    msg = ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                self.count += 1
                self.last = json.loads(msg)

    def rate(self, seconds: float) -> float:
        n0, t0 = self.count, time.perf_counter()
        time.sleep(seconds)
        return (self.count - n0) / (time.perf_counter() - t0)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3)


OBSERVER_JS = """
(() => {
  window.__frames = 0;
  const seen = new WeakSet();
  new MutationObserver((ms) => {
    for (const m of ms) {
      const t = m.target;
      if (t.tagName === 'IMG' && m.attributeName === 'src' && String(t.src).startsWith('blob:')) window.__frames++;
    }
  }).observe(document.body, {attributes: true, subtree: true, attributeFilter: ['src']});
  return true;
})()
"""


def browser_display_fps(url: str, seconds: float = 10.0, width: int = 1000, height: int = 700,
                        settle_s: float = 12.0, min_frame_chars: int = 12000) -> tuple[float, float] | None:
    """Ultrasound frames per second in a real (headless) browser at ``url`` (the viser console
    or the operator page): ``(displayed, arrived)``. *Displayed* counts the live image
    element's source changes; *arrived* counts WebSocket frames big enough to hold a 256x256
    JPEG (DevTools network events, base64 length >= ``min_frame_chars``). None without Chromium."""
    from server.headless import HeadlessChromium, find_chromium
    if find_chromium() is None:
        return None
    with HeadlessChromium(width=width, height=height) as browser:
        page = browser.open(url)
        page.wait_for("document.querySelectorAll('img[src^=\"blob:\"]').length > 0", timeout=60)
        time.sleep(settle_s)
        page.call("Network.enable")
        page.evaluate(OBSERVER_JS)
        page.events.clear()
        t0 = time.perf_counter()
        page.pump(seconds)
        n = page.evaluate("window.__frames")
        dt = time.perf_counter() - t0
        arrived = sum(1 for e in page.events if e.get("method") == "Network.webSocketFrameReceived"
                      and len(e["params"]["response"].get("payloadData", "")) >= min_frame_chars)
        page.close()
        return n / dt, arrived / dt
