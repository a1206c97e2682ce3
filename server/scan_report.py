"""The report of every autonomous scan, written when it ends.

When a scan ends (it stopped, timed out, lost the carotid, or was aborted / emergency-stopped),
the simulation thread hands :meth:`ScanReports.submit` what the report needs: references to the
scan's bookkeeping, the environment's trace, the anatomy's vessel tree and the frames its
timeline kept, no copies and no drawing. A writer thread of its own, at the policy thread's lowered OS priority,
then writes one folder per scan under the console's reports folder
(:attr:`server.config.ConsoleConfig.reports_dir`, beside the recordings' dataset); it draws the
two figures in a child process (:mod:`server.report_figures`: matplotlib holds the interpreter
lock while it draws, which would starve the simulation thread):

- ``report.png``: the report ``ultrahit scan --out`` writes (probe path over the vessel tree,
  force, view scores, key frames), drawn by the same function,
  :func:`ultrahit.evaluation.plots.scan_report`, from the same trace;
- ``result.json``: the scan (policy, subject, start, run folder) and its metrics as the paper
  counts them (:func:`server.scan_run.build_result`: Final-ICA, Pass-ICA, corrections, failure
  class), with the outcome line the pages show;
- ``timeline.json`` / ``timeline.png``: every decision (:mod:`server.timeline`,
  :mod:`server.report_figures`).

The folder is written under a hidden temporary name and renamed when complete, so a reader never
sees half a report. Its name is the scan's start (UTC) and id: scan ids restart with each console,
the folders never collide. The REST API serves the files (``GET /api/scans/{scan_id}/report``,
``.../report.png``, ``.../timeline``, ``.../timeline.png``), and the pages link them.
"""
from __future__ import annotations

import json
import logging
import pickle
import queue
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ultrahit.env.backend import SimBackend

from .errors import Conflict
from .heap import return_freed_memory
from .report_figures import VesselTree
from .scan_run import POLICY_NICE, ScanRun, lower_thread_priority
from .subjects import public_subject_id

log = logging.getLogger(__name__)

#: How long the figures may take (a loaded 2-core machine: tens of seconds).
FIGURES_TIMEOUT_S = 600.0

#: The report's files, by the name its links use.
FILES = {"report_png": "report.png", "result_json": "result.json", "timeline_json": "timeline.json",
         "timeline_png": "timeline.png"}


def links(scan_id: str) -> dict[str, str]:
    """The REST paths of a scan's report (the JSON with its state, the two figures, the timeline)."""
    base = f"/api/scans/{scan_id}"
    return {"report": f"{base}/report", "report_png": f"{base}/report.png", "timeline": f"{base}/timeline",
            "timeline_png": f"{base}/timeline.png"}


def outcome_line(scan: dict[str, Any]) -> str:
    """One line saying how a scan ended, naming the failure class when it failed: what the
    operator page's scan line, the viser panel and the report's figure title say."""
    res = scan.get("result")
    if scan.get("state") == "running":
        return "running"
    if not res:
        return f"{scan.get('state', 'ended')}: {scan.get('error') or 'no result'}"
    tail = f"{res['scan_time_s']:.1f} s, {res['corrections']} corrections"
    if res.get("final_ica"):
        return f"SUCCESS: Final-ICA, {tail}"
    pass_ica = "yes" if res.get("pass_ica") else "no"
    if res.get("failure_class"):
        return f"FAILED, failure class: {res['failure_class']} (Pass-ICA {pass_ica}, {tail})"
    return f"INTERRUPTED: {res.get('failure') or res.get('ended_by')} (Pass-ICA {pass_ica}, {tail})"


@dataclass
class _Job:
    """What the simulation thread hands over at a scan's end (references only)."""

    run: ScanRun
    trace: list[dict[str, Any]]
    tree: VesselTree | None  # not the anatomy: a report waiting in the queue must not keep its label grid
    safe_force_n: float


class ScanReports:
    """Writes each ended scan's report on its own thread and says where it stands.

    Args:
        root: the reports folder (created at the first report).
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self._status: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._queue: queue.Queue[_Job | None] = queue.Queue()
        # Started with the first report, so that a console built and never started (the
        # OpenAPI contract test) leaves no thread behind.
        self._thread: threading.Thread | None = None

    # --- the simulation thread ---------------------------------------------------------------
    def submit(self, run: ScanRun, backend: SimBackend) -> None:
        """Queue the report of ``run``, which has just ended (simulation thread: no work here)."""
        env = backend.env
        trace = list(env.trace) if env is not None else []
        if run.timeline is not None:  # the frame the scan ended on (the last trace entry's)
            run.timeline.note_final(backend.last_obs, len(trace) - 1)
        with self._lock:
            self._status[run.scan_id] = {"state": "writing", "folder": None, "error": None}
        anatomy = env.anatomy if env is not None else None
        self._queue.put(_Job(run, trace, None if anatomy is None else VesselTree.of(anatomy),
                             float(backend.env_config.sim.impedance.safe_force_n)))
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="scan-reports", daemon=True)
            self._thread.start()

    # --- any thread --------------------------------------------------------------------------
    def status(self, scan_id: str) -> dict[str, Any] | None:
        """``{state: writing | ready | failed, folder, error}`` of a scan's report (None: none queued)."""
        with self._lock:
            st = self._status.get(scan_id)
            return None if st is None else dict(st)

    def annotate(self, scan: dict[str, Any]) -> dict[str, Any]:
        """A scan's REST resource with its report: state and links (``state: running`` while it runs)."""
        sid = scan["scan_id"]
        st = self.status(sid) or {"state": "running" if scan.get("state") == "running" else "none",
                                  "folder": None, "error": None}
        return {**scan, "report": {**st, "links": links(sid)}}

    def view(self, scan: dict[str, Any]) -> dict[str, Any]:
        """``GET /api/scans/{scan_id}/report``: the report's state, folder, links and files, the
        scan's metrics and its outcome line (with the failure class of a failed scan)."""
        rep = self.annotate(scan)["report"]
        res = scan.get("result") or {}
        files = {k: name for k, name in FILES.items()
                 if rep["state"] == "ready" and rep["folder"] and (Path(rep["folder"]) / name).is_file()}
        return {"scan_id": scan["scan_id"], "state": rep["state"], "folder": rep["folder"], "error": rep["error"],
                "links": rep["links"], "files": files, "outcome": outcome_line(scan),
                "failure_class": res.get("failure_class"), "ended_by": res.get("ended_by"),
                "result": scan.get("result")}

    def path(self, scan_id: str, name: str) -> Path:
        """A written report file of ``scan_id`` (``name`` a key of :data:`FILES`), a scan the
        console knows: Conflict while it runs (the report is written when it ends), while the
        report is being written, or if writing it failed."""
        st = self.status(scan_id)
        if st is None:
            raise Conflict(f"scan {scan_id} has no report yet: it is written when the scan ends")
        if st["state"] != "ready":
            why = st["error"] if st["state"] == "failed" else "it is being written; try again in a moment"
            raise Conflict(f"the report of scan {scan_id} is not there: {why}")
        p = Path(st["folder"]) / FILES[name]
        if not p.is_file():
            raise Conflict(f"the report of scan {scan_id} has no {FILES[name]} (its folder {st['folder']} "
                           "was changed since it was written)")
        return p

    def saved_timeline(self, scan_id: str, since: int = 0) -> dict[str, Any]:
        """The timeline a written report saved (for a scan that is no longer the console's current one)."""
        data = json.loads(self.path(scan_id, "timeline_json").read_text())
        data["decisions"] = data.get("decisions", [])[max(0, int(since)):]
        data["since"] = int(since)
        return data

    def close(self, timeout: float = 5.0) -> None:
        """Stop after the report being written; the figures' child process of a scan that ended
        just before finishes that report on its own (it renames the folder itself)."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout)
            self._thread = None

    # --- the writer thread -------------------------------------------------------------------
    def _run(self) -> None:
        lower_thread_priority(POLICY_NICE)  # drawing must never take the 1 kHz thread's core
        while True:
            job = self._queue.get()
            if job is None:
                return
            sid = job.run.scan_id
            try:
                folder = self._write(job)
                update = {"state": "ready", "folder": str(folder)}
            except Exception as e:  # a report that fails must not take the console (or the next report) down
                log.exception("writing the report of scan %s failed", sid)
                update = {"state": "failed", "error": f"writing the report failed: {e}"}
            finally:
                if job.run.timeline is not None:
                    job.run.timeline.release_frames()
            with self._lock:
                self._status[sid] = {**self._status[sid], **update}
            # Else the finished job (its trace and vessel tree) would stay referenced while the
            # thread waits for the next scan.
            del job
            return_freed_memory()  # the frames and their pickled copy, freed now, not at the next scan

    def _folder(self, run: ScanRun) -> Path:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(run.started_wall))
        base = self.root / f"{stamp}-{run.scan_id}"
        out, k = base, 1
        while out.exists():  # two consoles writing here in the same second
            out, k = base.with_name(f"{base.name}-{k}"), k + 1
        return out

    def _write(self, job: _Job) -> Path:
        run = job.run
        scan = run.public()
        final = self._folder(run)
        tmp = final.with_name(f".{final.name}.partial")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        outcome = outcome_line(scan)
        spec = run.spec
        title = (f"{run.scan_id} {run.policy_name} on {public_subject_id(spec.subject.subject_id)} "
                 f"({spec.start_label} start, {spec.motion or 'still'}): {outcome}")
        (tmp / FILES["result_json"]).write_text(json.dumps(
            {"scan": scan, "outcome": outcome, "failure_class": (run.result or {}).get("failure_class"),
             "files": FILES}, indent=1, default=str) + "\n")
        timeline = run.timeline.public() if run.timeline is not None else {"scan_id": run.scan_id, "decisions": []}
        (tmp / FILES["timeline_json"]).write_text(json.dumps(timeline, indent=1) + "\n")
        # The figures in a child process (server.report_figures says why), fed on its stdin.
        figures = {"folder": str(tmp), "final": str(final), "title": title, "timeline": timeline, "trace": job.trace,
                   "frames": dict(run.timeline.frames) if run.timeline is not None else {},
                   "tree": job.tree,
                   "safe_force_n": job.safe_force_n}
        proc = subprocess.run([sys.executable, "-m", "server.report_figures"], input=pickle.dumps(figures),
                              capture_output=True, timeout=FIGURES_TIMEOUT_S, check=False)
        if proc.returncode != 0:
            last = (proc.stderr.decode(errors="replace").strip().splitlines() or ["no message"])[-1]
            raise RuntimeError(f"drawing the figures failed (exit {proc.returncode}): {last}")
        if not final.is_dir():  # (the child renames the folder once its figures are in)
            raise RuntimeError(f"the report folder {final} is missing after the figures were drawn")
        return final
