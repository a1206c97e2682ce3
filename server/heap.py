"""The console process's C heap (glibc malloc): fewer arenas, and freed memory handed back.

Every episode builds a world (physics model, renderer buffers: ~130 MB in arrays of every size)
and frees the previous one. glibc keeps much of what is freed in its heap for reuse, and over
dozens of episodes that free memory fragments: resident memory crept up ~4 MB an episode with
nothing alive to show for it. :func:`return_freed_memory` after each episode change keeps it
flat. Both are no-ops where glibc's functions are unavailable.
"""
from __future__ import annotations

import ctypes
import ctypes.util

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
    """Hand the heap's free pages back to the system (``malloc_trim(0)``). It holds each arena
    while it walks it (milliseconds), so call it off the simulation thread, once per episode."""
    try:
        _LIBC.malloc_trim(0)  # type: ignore[union-attr]
    except AttributeError:
        pass
