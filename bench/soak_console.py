"""Console soak test: resident memory over a long session with repeated scans.

    .venv/bin/python bench/soak_console.py [--minutes 30] [--every 30] [--browser]
        [--policy NAME] [--subjects N] [--max-scan-s S] [--subjects-kept N] [--out DIR]

Runs the full console (API + viser) in this process and keeps it busy like a lab session:
autonomous scans one after another (policies and subjects in turn; every third one recorded),
a short teleop recording now and then, a scripted-trial batch now and then, a WebSocket state
reader and a live-frame reader attached throughout (``--browser`` also opens the operator page
and the viser console in headless Chromium). Prints the process's resident memory (VmRSS)
every ``--every`` seconds, then the maximum against the 1.5 GiB budget. Stops by itself after
``--minutes``.

``--policy NAME`` scans with one policy (``ultrahit``: the learned one; default: rule-based,
expert and rule-based-explore in turn). Each cycle moves on to the next of ``--subjects N``
subjects (the test split, then the validation and training splits: default the 30 of the test
split); ``--max-scan-s S`` aborts a scan after S seconds, so that a short soak switches through
many of them. The memory curve (RSS every ``--sample-s`` seconds, each subject switch marked)
is written to ``memory.json`` and ``memory.png`` in ``--out`` (default: a new temporary
folder), beside the session's dataset (``ds/``) and its scan reports (``ds-reports/``).

``--tracemalloc`` finds what grows: Python's allocation tracer runs from the start (it slows
the console's Python code, so the timing figures of such a run do not count), a snapshot is
taken after the first ``--subjects-kept`` + 2 cycles and another at the end, and the source
lines whose live allocations grew most in between are printed and written to
``tracemalloc.txt`` (numpy arrays are traced; torch's and other native allocations are not).
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from console_clients import StateStreamReader  # noqa: E402

from server.app import ConsoleServer, free_port  # noqa: E402
from server.config import ConsoleConfig  # noqa: E402

TOKEN = "soak-token-0123456789"
BUDGET_MB = 1.5 * 1024


def rss_parts_mb() -> dict[str, float]:
    """VmRSS and its two parts that matter here, in MB: RssAnon (what the console allocated) and
    RssFile (mapped files: mostly the text of the shared libraries, which depends on the kernel's
    page-cache folio sizes as much as on the console; torch's CUDA libraries are mapped even
    without a GPU)."""
    parts = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key = line.split(":", 1)[0]
        if key in ("VmRSS", "RssAnon", "RssFile"):
            parts[key] = int(line.split()[1]) / 1024.0
    return parts


def rss_mb() -> float:
    return rss_parts_mb().get("VmRSS", float("nan"))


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


class MemoryCurve(threading.Thread):
    """RSS every ``period`` seconds on a background thread, and the subject switches to mark."""

    def __init__(self, t_start: float, period: float):
        super().__init__(daemon=True)
        self.t_start, self.period = t_start, period
        self.samples: list[tuple[float, float]] = []  # (seconds, MB)
        self.parts: list[tuple[float, float]] = []  # (RssAnon, RssFile) MB, beside each sample
        self.switches: list[dict] = []  # {t_s, subject, kind}
        self.stop_event = threading.Event()
        self.start()

    def run(self) -> None:
        while not self.stop_event.is_set():
            parts = rss_parts_mb()
            self.samples.append((time.monotonic() - self.t_start, parts.get("VmRSS", float("nan"))))
            self.parts.append((parts.get("RssAnon", float("nan")), parts.get("RssFile", float("nan"))))
            self.stop_event.wait(self.period)

    def mark(self, subject: str, kind: str) -> None:
        """``subject`` now loads (``kind``: scan, recording or trial); a repeat is no switch."""
        last = self.switches[-1]["subject"] if self.switches else None
        if subject != last:
            self.switches.append({"t_s": round(time.monotonic() - self.t_start, 2), "subject": subject,
                                  "kind": kind, "rss_mb": round(rss_mb(), 1)})

    def mb_per_switch(self, skip: int) -> float | None:
        """Least-squares growth of RSS per subject switch, after the first ``skip`` switches
        (while the console's kept subjects fill up); None with fewer than three left."""
        pts = [(i, sw["rss_mb"]) for i, sw in enumerate(self.switches)][skip:]
        if len(pts) < 3:
            return None
        n = len(pts)
        mx, my = sum(i for i, _ in pts) / n, sum(m for _, m in pts) / n
        return sum((i - mx) * (m - my) for i, m in pts) / sum((i - mx) ** 2 for i, _ in pts)

    def write(self, out: Path, meta: dict) -> tuple[Path, Path | None]:
        """``memory.json`` and (with matplotlib) ``memory.png`` in ``out``."""
        js = out / "memory.json"
        js.write_text(json.dumps({**meta, "budget_mb": BUDGET_MB,
                                  "samples": [{"t_s": round(t, 2), "rss_mb": round(m, 1), "anon_mb": round(a, 1),
                                               "file_mb": round(f, 1)}
                                              for (t, m), (a, f) in zip(self.samples, self.parts)],
                                  "switches": self.switches}, indent=1) + "\n")
        try:
            import matplotlib
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            return js, None
        fig, ax = plt.subplots(figsize=(10, 4.5))
        minutes = [t / 60 for t, _ in self.samples]
        ax.plot(minutes, [m for _, m in self.samples], color="k", lw=1.2, label="RSS (VmRSS)")
        ax.plot(minutes[:len(self.parts)], [a for a, _ in self.parts], color="tab:purple", lw=0.9,
                label="of it anonymous (RssAnon)")
        ax.plot(minutes[:len(self.parts)], [f for _, f in self.parts], color="tab:gray", lw=0.9,
                label="of it mapped files (RssFile)")
        colours = {"scan": "tab:blue", "recording": "tab:green", "trial": "tab:orange"}
        for kind, colour in colours.items():
            ts = [sw["t_s"] / 60 for sw in self.switches if sw["kind"] == kind]
            for j, t in enumerate(ts):
                ax.axvline(t, color=colour, lw=0.7, ls=":", label=f"new subject ({kind})" if j == 0 else None)
        ax.axhline(BUDGET_MB, color="tab:red", lw=1.0, ls="--", label=f"budget {BUDGET_MB:.0f} MB")
        ax.set_xlabel("time (min)")
        ax.set_ylabel("resident memory (MB)")
        ax.set_title(f"console soak: policy {meta['policy']}, {len(self.switches)} subject switches over "
                     f"{meta['subjects']} subjects, {meta['subjects_kept']} kept")
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        png = out / "memory.png"
        fig.savefig(png, dpi=110)
        plt.close(fig)
        return js, png


def _growth_report(before: tracemalloc.Snapshot, after: tracemalloc.Snapshot, path: Path, top: int = 25) -> str:
    """The source lines whose live Python allocations grew most between two snapshots (with the
    call stack of the largest), written to ``path``; returns the text."""
    keep = [tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, "<frozen importlib*")]
    a, b = before.filter_traces(keep), after.filter_traces(keep)
    lines = [f"live Python allocations: {sum(s.size for s in a.statistics('filename')) / 2**20:.1f} MB -> "
             f"{sum(s.size for s in b.statistics('filename')) / 2**20:.1f} MB", "", "grew most (by line):"]
    for d in b.compare_to(a, "lineno")[:top]:
        lines.append(f"  {d.size_diff / 2**20:+8.2f} MB  {d.count_diff:+7d} blocks  {d.traceback[0]}")
    lines += ["", "grew most (by call stack):"]
    for d in b.compare_to(a, "traceback")[:5]:
        lines.append(f"  {d.size_diff / 2**20:+8.2f} MB  {d.count_diff:+7d} blocks")
        lines += [f"      {frame}" for frame in d.traceback.format()[-12:]]
    text = "\n".join(lines)
    path.write_text(text + "\n")
    return text


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0, help="session length (default 30)")
    ap.add_argument("--every", type=float, default=30.0, help="seconds between RSS lines")
    ap.add_argument("--browser", action="store_true", help="also keep the pages open in headless Chromium")
    ap.add_argument("--policy", default=None, metavar="NAME",
                    help="scan with this policy only (ultrahit: the learned one; default: rule-based, expert and "
                         "rule-based-explore in turn)")
    ap.add_argument("--subjects", type=int, default=None, metavar="N",
                    help="subjects to cycle through: the test split, then val, then train (default: the test split)")
    ap.add_argument("--max-scan-s", type=float, default=None, metavar="S",
                    help="abort a scan after S seconds (default: every scan runs to its end)")
    ap.add_argument("--subjects-kept", type=int, default=None, metavar="N",
                    help="the console's subjects_kept (default: its own default)")
    ap.add_argument("--backend", default="auto", choices=["auto", "onnx", "torch"],
                    help="what runs the learned policy's networks (the console's --backend; default auto)")
    ap.add_argument("--sample-s", type=float, default=2.0, help="seconds between points of the memory curve (2)")
    ap.add_argument("--tracemalloc", action="store_true",
                    help="trace Python allocations and write the lines that grew most (tracemalloc.txt)")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="folder of the session's dataset, reports and memory curve (default: a new temporary one)")
    args = ap.parse_args()
    if args.minutes <= 0 or args.every <= 0 or args.sample_s <= 0:
        ap.error("--minutes, --every and --sample-s must be positive")
    if args.subjects is not None and args.subjects < 1:
        ap.error("--subjects must be at least 1")
    if args.max_scan_s is not None and args.max_scan_s <= 0:
        ap.error("--max-scan-s must be positive")

    tmp = args.out if args.out is not None else Path(tempfile.mkdtemp(prefix="ultrahit-soak-"))
    tmp.mkdir(parents=True, exist_ok=True)
    extra = {} if args.subjects_kept is None else {"subjects_kept": args.subjects_kept}
    try:
        cfg = ConsoleConfig(api_port=free_port(), viser_port=free_port(), token=TOKEN, dataset_root=tmp / "ds",
                            log_level="warning", lease_timeout_s=60.0, backend=args.backend, **extra)
    except ValueError as e:
        ap.error(str(e))
    if args.tracemalloc:
        tracemalloc.start(8)
    baseline: tracemalloc.Snapshot | None = None
    srv = ConsoleServer(cfg).start()
    # Traced, the console answers a scan request in minutes, not seconds (every allocation
    # records its stack): the client waits that long instead of failing the soak.
    http = httpx.Client(base_url=srv.api_url, timeout=600 if args.tracemalloc else 60)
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
    splits = http.get("/api/subjects").json()["splits"]
    subjects = splits["test"] + splits["val"] + splits["train"]
    subjects = subjects[:args.subjects] if args.subjects is not None else splits["test"]
    policies = [args.policy] if args.policy else ["rule-based", "expert", "rule-based-explore"]
    t_start = time.monotonic()
    end = t_start + 60.0 * args.minutes
    next_print = t_start
    curve = MemoryCurve(t_start, args.sample_s)
    samples: list[tuple[float, float]] = []
    counts = {"scans": 0, "recordings": 0, "trials": 0, "errors": 0}

    def post(path: str, body: dict | None = None) -> dict:
        r = http.post(path, json=body or {}, headers=h)
        if r.status_code != 200:
            raise RuntimeError(f"{path}: {r.status_code} {r.text}")
        return r.json()

    def report() -> None:
        s = http.get("/api/state").json()
        parts = rss_parts_mb()
        m = parts.get("VmRSS", float("nan"))
        samples.append((time.monotonic() - t_start, m))
        print(f"  t={samples[-1][0] / 60:5.1f} min  RSS {m:7.1f} MB (anon {parts.get('RssAnon', float('nan')):6.1f}, "
              f"files {parts.get('RssFile', float('nan')):6.1f})  scans {counts['scans']:3d}  recordings "
              f"{counts['recordings']:2d}  trials {counts['trials']:2d}  RTF {s['rtf']:.2f}  ws msgs "
              f"{reader.count}  frames {frames.frames}", flush=True)

    def wait_scan(sid: str | None) -> None:
        """Until the scan ``sid`` (or whatever scan runs) is over, reporting RSS meanwhile; a scan
        past ``--max-scan-s`` is aborted (and its recording saved, as the operator would: the
        console keeps an interrupted recording open until someone does)."""
        nonlocal next_print
        t_scan, aborted, ended = time.monotonic(), False, False
        while time.monotonic() < end:
            if time.monotonic() >= next_print:
                report()
                next_print += args.every
            cur = http.get(f"/api/scans/{sid}").json() if sid else http.get("/api/scans/current").json()["scan"]
            if not cur or cur.get("state") != "running":
                ended = True
                break
            if sid and not aborted and args.max_scan_s is not None and time.monotonic() - t_scan > args.max_scan_s:
                aborted = True
                acquire()  # the status polls renew no lease: it lapsed during a long scan
                try:
                    post("/api/scans/abort")
                except RuntimeError as e:  # it ended meanwhile (409), or the abort was refused
                    if "409" not in str(e):
                        raise
            time.sleep(0.5)
        if aborted and ended and http.get("/api/recordings").json()["current"].get("active"):
            post("/api/recordings/save", {"notes": f"soak: aborted after {args.max_scan_s:g} s"})

    print(f"soak: {args.minutes:g} min, RSS every {args.every:g} s (budget {BUDGET_MB:.0f} MB); policy "
          f"{args.policy or 'rotation'}, {len(subjects)} subjects, {cfg.subjects_kept} kept; outputs in {tmp}")
    try:
        for k in itertools.count():
            if time.monotonic() >= end:
                break
            if args.tracemalloc and k == cfg.subjects_kept + 2:
                baseline = tracemalloc.take_snapshot()
            try:
                acquire()
                if k % 4 == 3:  # a short teleop recording
                    http.put("/api/mode", json={"mode": "teleop"}, headers=h).raise_for_status()
                    curve.mark(subjects[k % len(subjects)], "recording")
                    post("/api/recordings/start", {"subject": subjects[k % len(subjects)], "operator": "soak"})
                    for a in ("forward", "right", "forward", "stop"):
                        post("/api/teleop/action", {"action": a, "wait": True})
                    post("/api/recordings/save", {"notes": f"soak {k}"})
                    counts["recordings"] += 1
                    continue
                busy = [t for t in http.get("/api/trials").json()["trials"] if t["state"] in ("queued", "running")]
                if k % 5 == 4 and not busy:  # one batch at a time, as a researcher would
                    post("/api/trials", {"policy": "rule-based", "subjects": [subjects[k % len(subjects)]]})
                    curve.mark(subjects[k % len(subjects)], "trial")
                    counts["trials"] += 1
                http.put("/api/mode", json={"mode": "autonomous"}, headers=h).raise_for_status()
                curve.mark(subjects[k % len(subjects)], "scan")
                sid = post("/api/scans", {"policy": policies[k % len(policies)], "subject": subjects[k % len(subjects)],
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
        curve.stop_event.set()
        reader.stop()
        frames.stop_event.set()
        if browser is not None:
            browser.stop()
        srv.stop()
    peak = max(m for _, m in samples)
    print(f"learned policies' backend: {cfg.backend}; torch imported: {'torch' in sys.modules}")
    print(f"soak done: {counts}; RSS first {samples[0][1]:.1f} MB, last {samples[-1][1]:.1f} MB, max {peak:.1f} MB "
          f"-> {'within' if peak < BUDGET_MB else 'OVER'} the {BUDGET_MB:.0f} MB budget")
    if baseline is not None:
        print(_growth_report(baseline, tracemalloc.take_snapshot(), tmp / "tracemalloc.txt"))
    slope = curve.mb_per_switch(skip=cfg.subjects_kept + 1)
    curve_peak = max((m for _, m in curve.samples), default=peak)  # (it sees the peaks of building a subject)
    js, png = curve.write(tmp, {"policy": args.policy or "rotation", "subjects": len(subjects),
                                "subjects_kept": cfg.subjects_kept, "minutes": args.minutes,
                                "max_scan_s": args.max_scan_s, "counts": counts, "max_mb": round(peak, 1),
                                "curve_max_mb": round(curve_peak, 1),
                                "curve_max_anon_mb": round(max((a for a, _ in curve.parts), default=float("nan")), 1),
                                "mb_per_switch": None if slope is None else round(slope, 2),
                                "backend": cfg.backend, "torch_imported": "torch" in sys.modules})
    print(f"memory curve: {len(curve.switches)} subject switches, max {curve_peak:.1f} MB (every {args.sample_s:g} s), "
          f"{'n/a' if slope is None else f'{slope:+.1f}'} MB per switch after the first {cfg.subjects_kept + 1}; "
          f"{js}{'' if png is None else f', {png}'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
