"""The console process's C heap (glibc malloc): fewer arenas, and freed memory handed back.

Every episode builds a world (physics model, anatomy, renderer buffers: ~110 MB in arrays of
every size) and frees the previous one. glibc keeps much of what is freed in its heap for reuse, and over
dozens of episodes that free memory fragments: resident memory crept up ~4 MB an episode with
nothing alive to show for it. :func:`return_freed_memory` after each episode change keeps it
flat. Both are no-ops where glibc's functions are unavailable.

Saving a recording rewrites the dataset's data file through pyarrow, whose own allocator
(mimalloc or jemalloc, not glibc's) keeps the freed buffers for reuse: a few times the file's
size, resident for the rest of the session, out of ``malloc_trim``'s reach. So
:func:`return_freed_memory` also asks pyarrow's default pool to release what it holds unused,
and runs after a recording is saved and after a scan's report is written.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_ARENA_MAX = -8


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


_LIBC = _libc()


def limit_malloc_arenas(arenas: int = 2) -> None:
    """Cap glibc's malloc arenas (like MALLOC_ARENA_MAX=2): with a dozen threads allocating
    large numpy/MuJoCo buffers per episode, per-thread arenas fragment and resident memory
    creeps up over a long session. Call it before the console's threads start."""
    try:
        _LIBC.mallopt(_M_ARENA_MAX, int(arenas))  # type: ignore[union-attr]
    except AttributeError:
        pass


def return_freed_memory() -> None:
    """Hand the heap's free pages back to the system (``malloc_trim(0)``), and pyarrow's unused
    pool memory where pyarrow is loaded. It holds each arena while it walks it (milliseconds),
    so call it off the simulation thread: after an episode change, a save, a written report."""
    pa = sys.modules.get("pyarrow")  # (never imported here: a console that saves nothing has no pool)
    if pa is not None:
        try:
            pa.default_memory_pool().release_unused()
        except AttributeError:  # a pyarrow older than 9
            pass
    try:
        _LIBC.malloc_trim(0)  # type: ignore[union-attr]
    except AttributeError:
        pass
