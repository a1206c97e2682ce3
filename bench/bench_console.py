"""Console benchmark: display frame rate, emergency-stop latency, WebSocket rate, RTF.

    .venv/bin/python bench/bench_console.py [--seconds 10] [--estops 10] [--no-browser]

Starts the full console (API + viser) on loopback ports, runs an autonomous rule-based scan
so that the robot moves and decisions execute, and measures while it runs:

- display fps in a real headless Chromium: the operator page's live image (JPEG frames over
  /api/ws/frames) and the viser console's live image (its image element's updates). Chromium
  renders viser's WebGL in software here, on the same 2 cores as the simulation;
- the simulation's real-time factor during each measurement;
- /api/ws state messages per second;
- emergency-stop latency: HTTP round trip of POST /api/estop, and the console's own
  request-to-hold latency and late control ticks (ticks due after the request that ran
  before the hold; 0 means the hold preceded every later tick).

Figures are printed; nothing is asserted (the tests check behaviour, not speed).

    .venv/bin/python bench/bench_console.py --fuzz /work/venv-fuzz/bin/schemathesis \
        [--fuzz-examples 150] [--fuzz-seconds 420]

instead runs a bounded schema-driven fuzz of the OpenAPI (schemathesis, installed in a side
venv, never in the project's) against a console on 127.0.0.1 and counts the responses by
status from its HAR report: the 5xx count must be 0.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from console_clients import StateStreamReader, browser_display_fps  # noqa: E402

from server.app import ConsoleServer, free_port  # noqa: E402
from server.config import ConsoleConfig  # noqa: E402

TOKEN = "bench-token-0123456789"


def _pct(v: list[float], q: float) -> float:
    v = sorted(v)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))]


class Bench:
    def __init__(self, srv: ConsoleServer):
        self.srv = srv
        self.http = httpx.Client(base_url=srv.api_url, timeout=30)
        self.h = {"Authorization": f"Bearer {TOKEN}"}
        self.acquire()

    def acquire(self) -> None:
        # (Re)take control: a long measurement without heartbeats lets the lease lapse. The
        # current X-Lease goes along: the lease is this client's, renewed only with its id.
        self.h["X-Lease"] = self.post("/api/control/acquire", {"client": "bench"})["lease_id"]

    def post(self, path: str, body: dict | None = None) -> dict:
        r = self.http.post(path, json=body or {}, headers=self.h)
        r.raise_for_status()
        return r.json()

    def state(self) -> dict:
        return self.http.get("/api/state").json()

    def start_scan(self) -> None:
        self.acquire()
        self.post("/api/scans", {"policy": "rule-based", "subject": "standard", "start": "good"})
        end = time.monotonic() + 20
        while time.monotonic() < end and not self.state()["action"]["current"]:
            time.sleep(0.05)

    def ensure_scanning(self) -> None:
        s = self.state()
        if not (s.get("scan") and s["scan"]["state"] == "running"):
            self.start_scan()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each rate measurement")
    ap.add_argument("--estops", type=int, default=10, help="emergency stops to time")
    ap.add_argument("--no-browser", action="store_true", help="skip the headless-Chromium measurement")
    ap.add_argument("--viser-detail", default="full", choices=["full", "light"], help="3-D detail of viser")
    ap.add_argument("--fuzz", metavar="SCHEMATHESIS", default=None,
                    help="run a bounded schemathesis fuzz (path of its executable) instead of the benchmark")
    ap.add_argument("--fuzz-examples", type=int, default=150, help="fuzz: examples per operation")
    ap.add_argument("--fuzz-seconds", type=int, default=420, help="fuzz: time budget")
    args = ap.parse_args()
    if args.fuzz:
        return fuzz(args.fuzz, args.fuzz_examples, args.fuzz_seconds)

    tmp = Path(tempfile.mkdtemp(prefix="ultrahit-bench-"))
    cfg = ConsoleConfig(api_port=free_port(), viser_port=free_port(), token=TOKEN, dataset_root=tmp / "ds",
                        log_level="warning", viser_detail=args.viser_detail)
    srv = ConsoleServer(cfg).start()
    rows: list[tuple[str, str]] = []
    try:
        b = Bench(srv)
        b.http.put("/api/mode", json={"mode": "autonomous"}, headers=b.h).raise_for_status()
        b.start_scan()

        ws = StateStreamReader(srv.api_url)
        time.sleep(1.0)
        rows.append(("WebSocket /api/ws state messages", f"{ws.rate(args.seconds):.1f} /s (configured "
                                                          f"{cfg.stream_hz:g})"))
        ws.stop()

        if not args.no_browser:
            import threading
            for label, url in (("operator page (live image)", srv.api_url + "/"),
                               (f"viser console ({cfg.viser_detail} 3-D detail)", srv.viser_url + "/")):
                b.ensure_scanning()
                rtfs: list[float] = []
                stop = threading.Event()

                def sample() -> None:
                    while not stop.wait(0.5):
                        rtfs.append(b.state()["rtf"])
                t = threading.Thread(target=sample, daemon=True)
                t.start()
                bfps = browser_display_fps(url, args.seconds, settle_s=4.0 if "operator" in label else 12.0)
                stop.set()
                t.join()
                rendered = b.state()["display"]["fps"]
                if bfps is None:
                    rows.append((f"display fps, {label}", "skipped (chromium not installed)"))
                else:
                    shown, arrived = bfps
                    # (viser's own frames are not visible to DevTools' frame events: 'arrived'
                    # is only meaningful for the operator page's /api/ws/frames)
                    extra = f", {arrived:.1f} arrived" if "operator" in label else ""
                    rows.append((f"display fps, {label}", f"{shown:.1f} shown{extra} frames/s in headless "
                                 f"Chromium (rendered {rendered:.1f}/s; RTF meanwhile min {min(rtfs):.2f}, "
                                 f"mean {statistics.mean(rtfs):.2f})"))

        rtt, hold, late, after = [], [], [], []
        for _ in range(args.estops):
            b.ensure_scanning()
            time.sleep(0.8)  # a decision is under way
            t0 = time.perf_counter()
            ack = b.http.post("/api/estop", json={"source": "bench"}).json()
            rtt.append((time.perf_counter() - t0) * 1e3)
            hold.append(ack["latency_ms"])
            late.append(ack["late_ticks"])
            after.append(ack["ticks_after_request"])
            b.post("/api/estop/reset", {"confirm": True})
        rows.append(("e-stop HTTP round trip", f"median {statistics.median(rtt):.1f} ms, p95 {_pct(rtt, 0.95):.1f}, "
                                               f"max {max(rtt):.1f} (n={len(rtt)})"))
        rows.append(("e-stop request -> hold (in console)", f"median {statistics.median(hold):.2f} ms, p95 "
                                                            f"{_pct(hold, 0.95):.2f}, max {max(hold):.2f}"))
        rows.append(("e-stop late control ticks", f"max {max(late)} (ticks due after the request run before the "
                                                  f"hold; 1 tick = 1 ms); ticks run meanwhile max {max(after)}"))
        s = b.state()
        rows.append(("real-time factor (end)", f"{s['rtf']:.3f}, dropped ticks {s['dropped_ticks']}"))
    finally:
        srv.stop()
    width = max(len(k) for k, _ in rows)
    print("\nUltraHiT console benchmark (this machine; Chromium uses software WebGL)")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    return 0


def fuzz(schemathesis: str, examples: int, seconds: int) -> int:
    """Bounded fuzz of the live API; prints the requests by status and the 5xx count."""
    import collections
    import json
    import subprocess
    tmp = Path(tempfile.mkdtemp(prefix="ultrahit-fuzz-"))
    cfg = ConsoleConfig(api_port=free_port(), viser=False, token=TOKEN, dataset_root=tmp / "ds", log_level="error")
    srv = ConsoleServer(cfg).start()
    try:
        lease = Bench(srv).h["X-Lease"]
        cmd = [schemathesis, "run", srv.api_url + "/openapi.json", "--checks", "not_a_server_error",
               "--max-examples", str(examples), "--max-time", str(seconds), "-H", f"Authorization: Bearer {TOKEN}",
               "-H", f"X-Lease: {lease}", "--request-timeout", "20", "--continue-on-failure", "--report", "har",
               "--report-dir", str(tmp / "report"), "--seed", "10", "-w", "1", "--no-color"]
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp)
        statuses: collections.Counter = collections.Counter()
        estop: collections.Counter = collections.Counter()
        for har in (tmp / "report").glob("har-*"):
            for e in json.loads(har.read_text())["log"]["entries"]:
                statuses[e["response"]["status"]] += 1
                if e["request"]["url"].split("?")[0].endswith("/api/estop") and e["request"]["method"] == "POST":
                    estop[e["response"]["status"]] += 1
        alive = srv.service.loop.alive
    finally:
        srv.stop()
    print(f"schemathesis exit {p.returncode}; {sum(statuses.values())} requests; by status "
          f"{dict(sorted(statuses.items()))}; 5xx: {sum(v for k, v in statuses.items() if k >= 500)}; "
          f"POST /api/estop by status {dict(estop)}; simulation alive after: {alive}")
    return 0 if not any(k >= 500 for k in statuses) else 1


if __name__ == "__main__":
    sys.exit(main())
