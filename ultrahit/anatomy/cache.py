"""The process's cache of built anatomies, which :meth:`Subject.anatomy` goes through.

Voxelising a neck takes 1-3 s and its label grid is ~50 MB. A subject scanned again soon
should not be built again, and a process that scans dozens of subjects (the console over a lab
day, a trial batch, a generation worker) must not keep them all: the cache keeps the
``max_subjects`` anatomies asked for last and lets the older ones go, the oldest one before a
new one is built.

Letting one go only drops the cache's own reference. An anatomy still held elsewhere (the
environment scanning it, a policy reading it) stays alive and is found again among the live
ones (weak references) when it is asked for, so a subject in use is never built a second time
and never freed under its user; it is freed once nobody uses it. A subject built again gives
the same anatomy bit for bit (it is a function of its parameters).
"""
from __future__ import annotations

import numbers
import os
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class AnatomyCacheConfig:
    """How many subjects' anatomies a process keeps for a quick return.

    Attributes:
        max_subjects: anatomies kept after their last use (>= 1; default 4: a handful covers
            a scan session). Each costs ~50 MB (its label grid); one that is let go and asked
            for again is built again (1-3 s). Anatomies in use are kept whatever this says.
    """

    max_subjects: int = 4

    def __post_init__(self) -> None:
        n = self.max_subjects
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
            raise ValueError(f"AnatomyCacheConfig.max_subjects must be an integer >= 1, got {n!r}")


class AnatomyCache:
    """Built objects by key (a subject's fingerprint): the ``max_subjects`` most recently asked
    for, plus any still alive elsewhere. Thread-safe. Builds run one at a time: a build's
    temporaries (the voxeliser's distance fields) are about as large again as what it keeps, and
    two at once (the console's subject switch beside a trial batch's) would hold both sets on top
    of the subjects kept, the peak a console's memory budget must allow; lookups never wait
    for a build."""

    def __init__(self, config: AnatomyCacheConfig | None = None):
        self._config = config or AnatomyCacheConfig()
        self._kept: OrderedDict[str, Any] = OrderedDict()  # oldest first
        self._alive: weakref.WeakValueDictionary[str, Any] = weakref.WeakValueDictionary()
        self._lock = threading.Lock()
        self._build_lock = threading.Lock()  # one build at a time, held outside ``_lock``
        # A process forked while another thread builds (a worker pool started beside the
        # console's simulation) would inherit a lock nobody in it will ever release.
        ref = weakref.ref(self)
        os.register_at_fork(after_in_child=lambda: (c := ref()) is not None and c._new_locks())

    def _new_locks(self) -> None:
        self._lock = threading.Lock()
        self._build_lock = threading.Lock()

    @property
    def config(self) -> AnatomyCacheConfig:
        return self._config

    def configure(self, config: AnatomyCacheConfig) -> AnatomyCacheConfig:
        """Use ``config`` from now on (the oldest kept ones beyond it are let go at once);
        returns the previous one, for a caller that restores it."""
        if not isinstance(config, AnatomyCacheConfig):
            raise ValueError(f"config must be an AnatomyCacheConfig, got {type(config).__name__}")
        with self._lock:
            old, self._config = self._config, config
            self._trim()
        return old

    def get(self, key: str, build: Callable[[], T]) -> T:
        """The object of ``key``: kept, alive elsewhere, or ``build()`` now (and kept)."""
        with self._lock:
            found = self._lookup(key)
        if found is not None:
            return found
        with self._build_lock:
            with self._lock:  # built by another thread while this one waited for its turn
                found = self._lookup(key)
            if found is not None:
                return found
            with self._lock:
                # Room first: the oldest kept one goes before the build, not after, so that
                # a build's peak holds one anatomy fewer (one still in use stays alive anyway).
                self._trim(room=1)
            obj = build()
            with self._lock:
                self._kept[key] = obj
                self._alive[key] = obj
                self._trim()
        return obj

    def kept(self) -> tuple[str, ...]:
        """Keys the cache holds itself, least recently used first."""
        with self._lock:
            return tuple(self._kept)

    def alive(self) -> tuple[str, ...]:
        """Keys of every object built here that is still alive (kept, or used elsewhere)."""
        with self._lock:
            return tuple(self._alive.keys())

    def clear(self) -> None:
        """Let every kept object go (those in use elsewhere stay alive, and are found again)."""
        with self._lock:
            self._kept.clear()

    def _lookup(self, key: str) -> Any:
        obj = self._kept.get(key)
        if obj is not None:
            self._kept.move_to_end(key)
            return obj
        obj = self._alive.get(key)
        if obj is not None:  # let go by the cache but still in use: kept again, not built twice
            self._kept[key] = obj
            self._trim()
        return obj

    def _trim(self, room: int = 0) -> None:
        while self._kept and len(self._kept) > self._config.max_subjects - room:
            self._kept.popitem(last=False)


#: The cache :meth:`ultrahit.anatomy.Subject.anatomy` uses (one per process).
ANATOMY_CACHE = AnatomyCache()
