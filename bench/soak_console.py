"""Console soak test: resident memory over a long session with repeated scans.

    .venv/bin/python bench/soak_console.py [--minutes 30] [--every 30] [--browser]

Runs the full console (API + viser) in this process and keeps it busy like a lab session:
autonomous scans one after another (policies and test-split subjects in turn; every third
one recorded), a short teleop recording now and then, a scripted-trial batch now and then,
a WebSocket state reader and a live-frame reader attached throughout (``--browser`` also
opens the operator page and the viser console in headless Chromium). Prints the process's
resident memory (VmRSS) every ``--every`` seconds, then the maximum against the 1.5 GiB
budget. Stops by itself after ``--minutes``.
"""
from __future__ import annotations

import argparse
import itertools
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from console_clients import StateStreamReader  # noqa: E402

from server.app import ConsoleServer, free_port  # noqa: E402
from server.config import ConsoleConfig  # noqa: E402

TOKEN = "soak-token-0123456789"
BUDGET_MB = 1.5 * 1024


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class FrameReader(threading.Thread):
    """Reads /api/ws/frames (binary JPEG) like a browser would."""

    def __init__(self, api_url: str):
        super().__init__(daemon=True)
        self.url = api_url.replace("http", "ws", 1) + "/api/ws/frames"
        self.frames = 0
        self.stop_event = threading.Event()
        self.start()

    def run(self) -> None:
        from websockets.sync.client import connect
        with connect(self.url, open_timeout=10, max_size=2**24) as ws:
            while not self.stop_event.is_set():
                try:
                    ws.recv(timeout=1.0)
                    self.frames += 1
                except TimeoutError:
                    continue


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0, help="session length (default 30)")
    ap.add_argument("--every", type=float, default=30.0, help="seconds between RSS lines")
    ap.add_argument("--browser", action="store_true", help="also keep the pages open in headless Chromium")
    args = ap.parse_args()
    if args.minutes <= 0 or args.every <= 0:
        ap.error("--minutes and --every must be positive")

    tmp = Path(tempfile.mkdtemp(prefix="ultrahit-soak-"))
    cfg = ConsoleConfig(api_port=free_port(), viser_port=free_port(), token=TOKEN, dataset_root=tmp / "ds",
                        log_level="warning", lease_timeout_s=60.0)
    srv = ConsoleServer(cfg).start()
    http = httpx.Client(base_url=srv.api_url, timeout=60)
    h = {"Authorization": f"Bearer {TOKEN}"}

    def acquire() -> None:
        # Each cycle: GET polling while a scan runs sends no heartbeat, so the lease may lapse.
        # The current X-Lease goes along: only its id renews a live lease.
        h["X-Lease"] = http.post("/api/control/acquire", json={"client": "soak"}, headers=h).json()["lease_id"]
    acquire()
    reader, frames = StateStreamReader(srv.api_url), FrameReader(srv.api_url)
    browser = None
    if args.browser:
        from server.headless import HeadlessChromium
        browser = HeadlessChromium(width=1000, height=700).start()
        browser.open(srv.api_url + "/")
        browser.open(srv.viser_url + "/")
    subjects = http.get("/api/subjects").json()["splits"]["test"]
    policies = ["rule-based", "expert", "rule-based-explore"]
    t_start = time.monotonic()
    end = t_start + 60.0 * args.minutes
    next_print = t_start
    samples: list[tuple[float, float]] = []
    counts = {"scans": 0, "recordings": 0, "trials": 0, "errors": 0}

    def post(path: str, body: dict | None = None) -> dict:
        r = http.post(path, json=body or {}, headers=h)
        if r.status_code != 200:
            raise RuntimeError(f"{path}: {r.status_code} {r.text}")
        return r.json()

    def report() -> None:
        s = http.get("/api/state").json()
        m = rss_mb()
        samples.append((time.monotonic() - t_start, m))
        print(f"  t={samples[-1][0] / 60:5.1f} min  RSS {m:7.1f} MB  scans {counts['scans']:3d}  recordings "
              f"{counts['recordings']:2d}  trials {counts['trials']:2d}  RTF {s['rtf']:.2f}  ws msgs "
              f"{reader.count}  frames {frames.frames}", flush=True)

    def wait_scan(sid: str | None) -> None:
        """Until the scan ``sid`` (or whatever scan runs) is over, reporting RSS meanwhile."""
        nonlocal next_print
        while time.monotonic() < end:
            if time.monotonic() >= next_print:
                report()
                next_print += args.every
            cur = http.get(f"/api/scans/{sid}").json() if sid else http.get("/api/scans/current").json()["scan"]
            if not cur or cur.get("state") != "running":
                return
            time.sleep(0.5)

    print(f"soak: {args.minutes:g} min, RSS every {args.every:g} s (budget {BUDGET_MB:.0f} MB)")
    try:
        for k in itertools.count():
            if time.monotonic() >= end:
                break
            try:
                acquire()
                if k % 4 == 3:  # a short teleop recording
                    http.put("/api/mode", json={"mode": "teleop"}, headers=h).raise_for_status()
                    post("/api/recordings/start", {"subject": subjects[k % len(subjects)], "operator": "soak"})
                    for a in ("forward", "right", "forward", "stop"):
                        post("/api/teleop/action", {"action": a, "wait": True})
                    post("/api/recordings/save", {"notes": f"soak {k}"})
                    counts["recordings"] += 1
                    continue
                busy = [t for t in http.get("/api/trials").json()["trials"] if t["state"] in ("queued", "running")]
                if k % 5 == 4 and not busy:  # one batch at a time, as a researcher would
                    post("/api/trials", {"policy": "rule-based", "subjects": [subjects[k % len(subjects)]]})
                    counts["trials"] += 1
                http.put("/api/mode", json={"mode": "autonomous"}, headers=h).raise_for_status()
                sid = post("/api/scans", {"policy": policies[k % 3], "subject": subjects[k % len(subjects)],
                                          "start": "good" if k % 2 == 0 else "poor", "seed": k,
                                          "record": k % 3 == 0})["scan_id"]
                counts["scans"] += 1
                wait_scan(sid)
                cur = http.get("/api/scans/current").json()["scan"]
                if time.monotonic() >= end and cur and cur["state"] == "running":
                    post("/api/scans/abort")
            except (RuntimeError, httpx.HTTPStatusError) as e:
                counts["errors"] += 1
                body = e.response.text if isinstance(e, httpx.HTTPStatusError) else ""
                print(f"  (cycle {k}: {str(e).splitlines()[0]} {body})", flush=True)
                wait_scan(None)
                time.sleep(1.0)
            if time.monotonic() >= next_print:
                report()
                next_print += args.every
        report()
    finally:
        reader.stop()
        frames.stop_event.set()
        if browser is not None:
            browser.stop()
        srv.stop()
    peak = max(m for _, m in samples)
    print(f"soak done: {counts}; RSS first {samples[0][1]:.1f} MB, last {samples[-1][1]:.1f} MB, max {peak:.1f} MB "
          f"-> {'within' if peak < BUDGET_MB else 'OVER'} the {BUDGET_MB:.0f} MB budget")
    return 0


if __name__ == "__main__":
    sys.exit(main())
