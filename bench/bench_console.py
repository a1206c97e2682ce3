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

    .venv/bin/python bench/bench_console.py --fuzz ../venv-fuzz/bin/schemathesis \
        [--fuzz-examples 150] [--fuzz-seconds 420]

    .venv/bin/python bench/bench_console.py --learned-run RUN_DIR [--scans 2] [--policy-nice 10] [--live]

instead measures the simulation's timing during autonomous scans of a learned policy against
the rule-based one and an idle console, in one console process: real-time factor (sampled every
0.2 s), control ticks that ran late (> ``late_tick_s`` after they fell due), the largest tick
lag, dropped ticks, and the policy's inference time and answer time per decision; then the
resident memory of a separate ``ultrahit serve --policy ultrahit --run RUN_DIR`` process (VmRSS
after start and after a scan, VmHWM peak). ``--live`` runs it as a user watches: viser on, and
the operator page (live image, force plot, decision timeline) and the viser tab (the 3-D scene
with the ultrasound image plane textured with the live frame, the timeline chart) open in
headless Chromium throughout, so every display's server-side work runs beside the simulation.

    .venv/bin/python bench/bench_console.py --fuzz of the OpenAPI (schemathesis, installed in a side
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
    ap.add_argument("--learned-run", default=None, metavar="RUN_DIR",
                    help="measure loop timing and memory with a learned policy from this run folder instead")
    ap.add_argument("--scans", type=int, default=2, help="--learned-run: scans per policy")
    ap.add_argument("--learned-policy", default="ultrahit", help="--learned-run: the learned policy")
    ap.add_argument("--live", action="store_true",
                    help="--learned-run: viser on and both pages open in headless Chromium during the scans")
    ap.add_argument("--policy-nice", type=int, default=None,
                    help="--learned-run: nice steps of the policy thread (default: the console's)")
    ap.add_argument("--fuzz", metavar="SCHEMATHESIS", default=None,
                    help="run a bounded schemathesis fuzz (path of its executable) instead of the benchmark")
    ap.add_argument("--fuzz-examples", type=int, default=150, help="fuzz: examples per operation")
    ap.add_argument("--fuzz-seconds", type=int, default=420, help="fuzz: time budget")
    args = ap.parse_args()
    if args.fuzz:
        return fuzz(args.fuzz, args.fuzz_examples, args.fuzz_seconds)
    if args.learned_run:
        return learned(args)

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

                def sample(stop: threading.Event = stop, rtfs: list[float] = rtfs) -> None:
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


def _timed_scans(b: Bench, policy: str | None, scans: int, idle_s: float = 8.0) -> dict:
    """Timing of the simulation over ``scans`` scans of ``policy`` (None: idle for idle_s)."""
    import threading
    rtfs: list[float] = []
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(0.2):
            rtfs.append(b.state()["rtf"])
    s0 = b.state()
    t = threading.Thread(target=sample, daemon=True)
    t.start()
    infer, wait, decisions, outcomes, lag = [], [], 0, [], 0.0
    t0 = time.monotonic()
    if policy is None:
        time.sleep(idle_s)
        lag = b.state()["max_tick_lag_ms"]
    for _ in range(scans if policy else 0):
        b.acquire()
        scan_id = b.post("/api/scans", {"policy": policy, "subject": "standard", "start": "good"})["scan_id"]
        seen = -1
        while True:
            st = b.state()
            sc, d = st.get("scan") or {}, st.get("decision")
            if sc.get("scan_id") == scan_id and d and sc["decisions"] != seen:
                seen = sc["decisions"]
                if d.get("infer_ms") is not None:
                    infer.append(float(d["infer_ms"]))
                if d.get("wait_ms") is not None:
                    wait.append(float(d["wait_ms"]))
            if sc.get("scan_id") == scan_id and sc["state"] != "running":
                decisions += sc["decisions"]
                res = sc.get("result")
                outcomes.append(sc["state"] + ("" if not res else
                                               f" ({'Final-ICA' if res['final_ica'] else res['failure']})"))
                lag = max(lag, st["max_tick_lag_ms"])
                break
            time.sleep(0.05)
    stop.set()
    t.join()
    s1 = b.state()
    return {"wall_s": time.monotonic() - t0, "rtf_min": min(rtfs), "rtf_mean": statistics.mean(rtfs),
            "late": s1["late_ticks"] - s0["late_ticks"], "dropped": s1["dropped_ticks"] - s0["dropped_ticks"],
            "ticks": s1["tick"] - s0["tick"], "max_lag_ms": lag, "decisions": decisions, "outcomes": outcomes,
            "infer": infer, "wait": wait}


def _rss_of_serve(run: str | None, policy: str) -> str:
    """Resident memory of ``ultrahit serve`` with the learned model loaded (own process)."""
    import os
    import subprocess
    port, vport = free_port(), free_port()
    env = dict(os.environ, ULTRAHIT_TOKEN=TOKEN)
    p = subprocess.Popen([sys.executable, "-m", "ultrahit", "serve", "--policy", policy,
                          *(["--run", run] if run else []), "--port", str(port), "--viser-port", str(vport),
                          "--log-level", "warning",
                          "--dataset", tempfile.mkdtemp(prefix="ultrahit-bench-")],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def mem() -> dict[str, float]:
        out = {}
        for line in Path(f"/proc/{p.pid}/status").read_text().splitlines():
            if line.startswith(("VmRSS", "VmHWM")):
                k, v = line.split(":")
                out[k] = int(v.split()[0]) / 1024
        return out
    try:
        url = f"http://127.0.0.1:{port}"
        end = time.monotonic() + 120
        while time.monotonic() < end:
            try:
                if httpx.get(url + "/api/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.5)
        time.sleep(3.0)
        started = mem()
        http = httpx.Client(base_url=url, timeout=30)
        h = {"Authorization": f"Bearer {TOKEN}"}
        h["X-Lease"] = http.post("/api/control/acquire", json={"client": "bench"}, headers=h).json()["lease_id"]
        http.put("/api/mode", json={"mode": "autonomous"}, headers=h).raise_for_status()
        http.post("/api/scans", json={"policy": policy, "subject": "standard", "start": "good"},
                  headers=h).raise_for_status()
        end = time.monotonic() + 300
        while time.monotonic() < end and (http.get("/api/state").json().get("scan") or {}).get("state") == "running":
            time.sleep(0.5)
        after = mem()
    finally:
        p.terminate()
        p.wait(30)
    return (f"VmRSS {started['VmRSS']:.0f} MiB after start, {after['VmRSS']:.0f} MiB after a {policy} scan; "
            f"peak VmHWM {after['VmHWM']:.0f} MiB (target < 1536 MiB; viser on)")


def learned(args: argparse.Namespace) -> int:
    """Simulation timing during learned vs rule-based scans, and the console's memory."""
    if args.policy_nice is not None:
        import server.scan_run as scan_run
        scan_run.POLICY_NICE = args.policy_nice
    tmp = Path(tempfile.mkdtemp(prefix="ultrahit-bench-"))
    live = {"viser_port": free_port(), "viser_detail": args.viser_detail} if args.live else {"viser": False}
    cfg = ConsoleConfig(api_port=free_port(), token=TOKEN, dataset_root=tmp / "ds", log_level="warning",
                        policy=args.learned_policy, run=Path(args.learned_run), **live)
    srv = ConsoleServer(cfg).start()
    rows: list[tuple[str, str]] = []
    browser = None
    try:
        b = Bench(srv)
        b.http.put("/api/mode", json={"mode": "autonomous"}, headers=b.h).raise_for_status()
        if args.live:
            from server.headless import HeadlessChromium, find_chromium
            if find_chromium() is None:
                raise SystemExit("bench_console --live: no Chromium found (the browser tests' setup installs it)")
            browser = HeadlessChromium(width=1000, height=700).start()
            for url in (srv.api_url + "/", srv.viser_url + "/"):
                page = browser.open(url)
                page.wait_for("document.querySelectorAll('img[src^=\"blob:\"]').length > 0", timeout=120)
            time.sleep(12.0)  # software WebGL finishes loading the scene
        time.sleep(2.0)
        for label, pol in (("idle console", None), ("rule-based scans", "rule-based"),
                           (f"{args.learned_policy} scans", args.learned_policy)):
            r = _timed_scans(b, pol, args.scans)
            v = (f"RTF min {r['rtf_min']:.3f} mean {r['rtf_mean']:.3f}; late ticks {r['late']} of {r['ticks']}, "
                 f"dropped {r['dropped']}, max tick lag {r['max_lag_ms']:.1f} ms; {r['wall_s']:.0f} s")
            if pol:
                v += f"; {r['decisions']} decisions, {', '.join(r['outcomes'])}"
            rows.append((label, v))
            if r["infer"]:
                rows.append((f"  {pol} inference per decision", f"median {statistics.median(r['infer']):.1f} ms, "
                             f"p95 {_pct(r['infer'], 0.95):.1f}, max {max(r['infer']):.1f} (policy thread, "
                             f"n={len(r['infer'])})"))
            if r["wait"]:
                rows.append((f"  {pol} answer time", f"median {statistics.median(r['wait']):.1f} ms, "
                             f"max {max(r['wait']):.1f} (act() wall time on its thread)"))
    finally:
        if browser is not None:
            browser.stop()
        srv.stop()
    rows.append((f"ultrahit serve --policy {args.learned_policy} memory",
                 _rss_of_serve(args.learned_run, args.learned_policy)))
    rows.append(("ultrahit serve --policy expert memory", _rss_of_serve(None, "expert")))
    width = max(len(k) for k, _ in rows)
    print(f"\nUltraHiT console, learned policy timing (policy thread nice +"
          f"{args.policy_nice if args.policy_nice is not None else 'default'}"
          + (f"; live: viser ({cfg.viser_detail} detail) and the operator page open in headless Chromium)"
             if args.live else "; no display open)"))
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
        exe = str(Path(schemathesis).resolve()) if "/" in schemathesis else schemathesis  # runs with cwd=tmp
        cmd = [exe, "run", srv.api_url + "/openapi.json", "--checks", "not_a_server_error",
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
