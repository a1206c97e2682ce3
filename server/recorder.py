"""Recording demonstrations from the live console into a LeRobot v3.0 dataset.

One thread owns the :class:`~ultrahit.data.DatasetWriter` (it is not thread-safe, and saving
rewrites parquet files, which must never stall the 1 kHz simulation thread). The simulation
thread only enqueues frames; start/save/discard are requests the API thread waits for.

Each frame pairs the observation a decision was taken on with that decision
(:class:`~ultrahit.env.recording.EpisodeRecorder`). An episode interrupted by the emergency
stop stays open (flushed to the crash-safe journal) until the operator saves it -- then always
as a failure, with the stop noted -- or discards it.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ultrahit.anatomy import Subject
from ultrahit.core.decisions import Decision
from ultrahit.data import DEFAULT_SCHEMA, DatasetLockedError, DatasetWriter, WriterConfig
from ultrahit.data.layout import INFO_PATH
from ultrahit.data.meta import read_episode_rows
from ultrahit.env.recording import EpisodeRecorder

from .errors import Conflict, ConsoleError, InvalidRequest
from .heap import return_freed_memory
from .subjects import public_subject_id

log = logging.getLogger(__name__)

#: Size (MB) beyond which the console starts a new data file. Saving an episode rewrites the
#: current data file, so over a day of recordings LeRobot's 100 MB files would make each save
#: read and hold up to 100 MB more (resident-memory peaks of a few hundred MB in the console);
#: ~16 MB is three or four scans of 256 px frames. Readers follow the episodes table, so files
#: of either size read alike; a dataset recorded before keeps its existing files.
DATA_FILE_MB = 16.0

#: Episode columns the console lists (the dataset has more: stats, file indices).
LIST_COLUMNS = ("episode_index", "length", "success", "subject_id", "start_condition", "operator", "notes",
                "split", "recorded_at", "recovered", "stage2_start_frame")


@dataclass
class RecordingState:
    """What everyone sees about the recording in progress."""

    active: bool = False
    episode_index: int | None = None
    frames: int = 0
    subject_id: str = ""
    start_condition: str = ""
    operator: str = ""
    notes: str = ""
    split: str = ""
    started_at: float = 0.0
    interrupted: str | None = None  # e.g. "emergency stop at scan time 12.0 s"
    last_saved: int | None = None
    last_error: str | None = None

    def public(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("active", "episode_index", "frames", "subject_id", "start_condition",
                                            "operator", "notes", "split", "interrupted", "last_saved",
                                            "last_error")}
        d["elapsed_s"] = round(time.monotonic() - self.started_at, 1) if self.active else 0.0
        return d


class RecorderService:
    """Owns the dataset writer on its own thread."""

    def __init__(self, root: Path | str, fps: float, request_timeout_s: float = 60.0):
        self.root = Path(root)
        self.fps = float(fps)
        self.request_timeout_s = request_timeout_s
        self._q: queue.Queue = queue.Queue()
        self._state = RecordingState()
        self._lock = threading.Lock()
        self._writer: DatasetWriter | None = None
        self._rec: EpisodeRecorder | None = None
        self._last_ts = -1.0
        self._list_cache: tuple[tuple, list[dict]] | None = None
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        self.recover()

    def recover(self) -> None:
        """Open an existing dataset now, so that an episode a crash left in the journal is
        saved (``recovered``, as a failure) and listed at once -- not only when the next
        recording starts. A dataset another writer holds is left alone (logged)."""
        if not (self.root / INFO_PATH).exists():
            return
        try:
            self._call("open")
        except ConsoleError as e:
            log.warning("recorder: %s is not opened at start: %s", self.root, e.message)

    # --- called from any thread ----------------------------------------------------------
    def state(self) -> dict[str, Any]:
        with self._lock:
            return self._state.public()

    @property
    def active(self) -> bool:
        with self._lock:
            return self._state.active

    def start(self, subject: Subject, start_condition: str, motion_json: str, operator: str, split: str,
              notes: str) -> int:
        return self._call("start", subject=subject, start_condition=start_condition, motion_json=motion_json,
                          operator=operator, split=split, notes=notes)

    def record(self, obs: dict[str, Any], info: dict[str, Any], decision: Decision) -> None:
        """Queue one frame (simulation thread; never blocks)."""
        obs = dict(obs)
        if obs.get("image") is not None:
            obs["image"] = obs["image"].copy()
        self._q.put(("frame", {"obs": obs, "info": info, "decision": decision}, None))

    def interrupt(self, reason: str) -> None:
        """Flag the episode (emergency stop) and flush it to the journal."""
        self._q.put(("interrupt", {"reason": reason}, None))

    def save(self, success: bool, notes: str | None = None) -> int:
        return self._call("save", success=success, notes=notes)

    def request_save(self, success: bool, notes: str | None = None) -> None:
        """Queue a save without waiting (simulation thread, at the end of an autonomous scan).

        The episode counts as closed at once, so that a new recording can be started right
        after; the writer thread saves it first (queue order)."""
        with self._lock:
            self._state.active = False
        self._q.put(("save", {"success": success, "notes": notes, "background": True}, None))

    def discard(self) -> None:
        self._call("discard")

    def close(self) -> None:
        """Release the dataset; an unsaved episode stays in the journal for the next open."""
        if self._thread.is_alive():
            try:
                self._call("close")
            except ConsoleError:
                pass
            self._q.put(("quit", {}, None))
            self._thread.join(timeout=10)

    def list_episodes(self) -> list[dict[str, Any]]:
        """Saved episodes (newest last), re-read only when the dataset changed."""
        info = self.root / INFO_PATH
        if not info.exists():
            return []
        st = info.stat()
        key = (st.st_mtime_ns, st.st_size)
        if self._list_cache is not None and self._list_cache[0] == key:
            return self._list_cache[1]
        rows = [{k: r.get(k) for k in LIST_COLUMNS} for r in read_episode_rows(self.root)]
        self._list_cache = (key, rows)
        return rows

    # --- writer thread -------------------------------------------------------------------
    def _call(self, kind: str, **payload: Any) -> Any:
        reply: dict[str, Any] = {"done": threading.Event()}
        self._q.put((kind, payload, reply))
        if not reply["done"].wait(self.request_timeout_s):
            raise ConsoleError(f"the recorder did not answer within {self.request_timeout_s:.0f} s")
        if "error" in reply:
            raise reply["error"]
        return reply.get("result")

    def _run(self) -> None:
        handlers: dict[str, Callable[..., Any]] = {"start": self._start, "frame": self._frame, "save": self._save,
                                                   "discard": self._discard, "interrupt": self._interrupt,
                                                   "close": self._close, "open": self._open_writer}
        while True:
            kind, payload, reply = self._q.get()
            if kind == "quit":
                return
            try:
                result = handlers[kind](**payload)
                if reply is not None:
                    reply["result"] = result
            except ConsoleError as e:
                self._fail(reply, e)
            except (ValueError, TypeError) as e:
                self._fail(reply, InvalidRequest(str(e)))
            except Exception as e:  # keep the thread alive; report instead
                log.exception("recorder: %s failed", kind)
                self._fail(reply, ConsoleError(f"recorder {kind} failed: {e}"))
            finally:
                if reply is not None:
                    reply["done"].set()

    def _fail(self, reply: dict | None, err: ConsoleError) -> None:
        with self._lock:
            self._state.last_error = err.message
        if reply is not None:
            reply["error"] = err

    def _open_writer(self) -> DatasetWriter:
        if self._writer is not None:
            return self._writer
        try:
            if (self.root / INFO_PATH).exists():
                self._writer = DatasetWriter.open(self.root, data_files_size_in_mb=DATA_FILE_MB)
            else:
                self.root.mkdir(parents=True, exist_ok=True)
                self._writer = DatasetWriter(self.root, DEFAULT_SCHEMA, fps=self.fps,
                                             config=WriterConfig(data_files_size_in_mb=DATA_FILE_MB))
        except DatasetLockedError as e:
            raise Conflict(str(e)) from None
        except FileExistsError as e:
            raise Conflict(f"cannot record into {self.root}: {e}") from None
        self._rec = EpisodeRecorder(self._writer)
        return self._writer

    def _start(self, subject: Subject, start_condition: str, motion_json: str, operator: str, split: str,
               notes: str) -> int:
        if self._rec is not None and self._rec.active:
            raise Conflict("an episode is already being recorded: save or discard it first")
        self._open_writer()
        assert self._rec is not None
        ep = self._rec.start(subject, start_condition, motion_json=motion_json, operator=operator, split=split,
                             notes=notes)
        self._last_ts = -1.0
        with self._lock:
            self._state = RecordingState(active=True, episode_index=ep,
                                         subject_id=public_subject_id(subject.subject_id),
                                         start_condition=start_condition, operator=operator, notes=notes,
                                         split=split, started_at=time.monotonic(),
                                         last_saved=self._state.last_saved)
        return ep

    def _frame(self, obs: dict[str, Any], info: dict[str, Any], decision: Decision) -> None:
        if self._rec is None or not self._rec.active:
            return  # the episode was saved/discarded while this frame was queued
        # A stage-1 "stop" takes no scan time, so the next frame has the same scan time; the
        # writer wants strictly increasing timestamps: nudge by 1 ms.
        ts = float(obs["time"])
        if ts <= self._last_ts:
            ts = self._last_ts + 1e-3
        obs["time"] = ts
        self._rec.record(obs, info, decision)
        self._last_ts = ts
        with self._lock:
            self._state.frames = self._rec.frames

    def _interrupt(self, reason: str) -> None:
        if self._rec is None or not self._rec.active:
            return
        assert self._writer is not None
        self._writer.flush()
        with self._lock:
            self._state.interrupted = reason

    def _save(self, success: bool, notes: str | None, background: bool = False) -> int | None:
        if self._rec is None or not self._rec.active:
            raise Conflict("nothing is being recorded")
        if self._rec.frames == 0:
            if background:  # an autonomous scan that ended before its first decision
                self._discard()
                return None
            raise Conflict("the episode has no frames yet: move the probe first, or discard it")
        with self._lock:
            interrupted = self._state.interrupted
        text = self._state.notes if notes is None else notes
        if interrupted:
            success = False  # an interrupted scan is never a success
            text = f"{text} [interrupted: {interrupted}]".strip()
        ep = self._rec.save(success=bool(success), notes=text)
        with self._lock:
            self._state = RecordingState(last_saved=ep)
        return_freed_memory()  # the save rewrote the data file: pyarrow holds what it used
        return ep

    def _discard(self) -> None:
        if self._rec is None or not self._rec.active:
            raise Conflict("nothing is being recorded")
        self._rec.discard()
        with self._lock:
            self._state = RecordingState(last_saved=self._state.last_saved)

    def _close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer, self._rec = None, None
