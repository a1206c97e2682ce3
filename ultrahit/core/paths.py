"""Paths that files written for other machines record: relative to the repository.

A run folder's ``run.json`` and ``train_config.json``, a DAgger round's card, a Table-I report
and a shipped model's ``SHIPPED.json`` travel: they are copied into ``models/``, committed and
read on other machines, where an absolute path of the machine that wrote them means nothing
(and the same folder may hold another dataset later; that is what a dataset's fingerprint,
recorded beside its path, is for). They record a path with :func:`recorded_path`, relative to
the repository root (``data/cpu``, ``runs/cpu/stop``, ``../data/cpu`` for a folder beside the
checkout), and read one back with :func:`resolve_recorded`, which leaves an absolute path (as
older run folders hold) as it is.
"""
from __future__ import annotations

import os
from pathlib import Path

#: The checkout this package runs from (``ultrahit/core/paths.py`` -> the repository root).
REPO_ROOT = Path(__file__).resolve().parents[2]


def recorded_path(path: str | os.PathLike[str]) -> str:
    """``path`` as a file meant for other machines records it: relative to the repository root,
    with ``/`` separators (an absolute path only where no relative one exists, another drive)."""
    p = Path(path).resolve()
    try:
        return Path(os.path.relpath(p, REPO_ROOT)).as_posix()
    except ValueError:  # Windows: another drive than the checkout's
        return p.as_posix()


def resolve_recorded(text: str | os.PathLike[str]) -> Path:
    """The path a :func:`recorded_path` string names (relative: to the repository root)."""
    p = Path(text)
    return p if p.is_absolute() else REPO_ROOT / p
