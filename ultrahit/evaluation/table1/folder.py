"""The Table-I report folder on disk: ``settings.json`` (created, or checked and extended when a
run continues the folder), one JSON record per finished scan under ``scans/<method>/`` and the
expert's reference views under ``reference/``.

Every file is written atomically (:mod:`ultrahit.core.atomic`): a killed run leaves each file
whole or not there at all, besides temporary files that the next run deletes
(:func:`remove_interrupted_writes`) before it continues from the scans already saved. What the
settings hold is decided by :mod:`.table1` (``settings_of``); this module only compares, merges
and stores them, so it knows nothing of policies or scans.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ...core.atomic import atomic_write_bytes, atomic_write_json, is_temp_file

SETTINGS_SCHEMA = 1


def safe_name(name: str) -> str:
    """``name`` (a method label such as ``ultrahit[cpu]``, a subject id) as a file name."""
    return "".join(c if c.isalnum() or c in "-_.+" else "_" for c in name)


def open_folder(out: Path, settings: dict[str, Any]) -> dict[str, Any]:
    """Create the report folder, or check that an existing one was made with these settings;
    the folder's settings, returned, hold the union of its methods and these (see
    :func:`merge_methods`)."""
    path = out / "settings.json"
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path} is unreadable ({e}); use another --out") from None
        diff = sorted(k for k in set(old) | set(settings) if k != "methods" and old.get(k) != settings.get(k))
        if diff:
            raise ValueError(f"{out} holds a Table-I run with other settings (differs in: {', '.join(diff)}); "
                             "its scans would mix with these: use another --out, or repeat the original options")
        merged = {**old, "methods": merge_methods(out, old.get("methods") or [], settings["methods"])}
        if merged != old:
            atomic_write_json(path, merged)  # (the scans already saved stay; only methods are added)
        return merged
    if out.exists() and any(p for p in out.iterdir() if not p.name.startswith(".")):
        raise ValueError(f"{out} exists and is not a Table-I report folder (no settings.json); use another --out")
    atomic_write_json(path, settings)
    return settings


def merge_methods(out: Path, old: list[dict[str, Any]], new: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The folder's methods, then the new ones it lacks. A method (by label) that both name must
    be the same policy, run folder and options: otherwise its scans would mix."""
    by_label = {m["label"]: m for m in old}
    for m in new:
        was = by_label.get(m["label"])
        if was is not None and was != m:
            keys = sorted(k for k in set(was) | set(m) if was.get(k) != m.get(k))
            raise ValueError(f"{out} holds a Table-I run with other settings (differs in: methods: "
                             f"{m['label']!r} has another {', '.join(keys)}); its scans would mix with these: "
                             "use another --out, another label, or repeat the original options")
    return list(old) + [m for m in new if m["label"] not in by_label]


def remove_interrupted_writes(out: Path) -> None:
    """Delete the temporary files of writes a kill interrupted (they were never renamed into
    place, so no record is lost: their scans simply run again)."""
    for p in out.rglob("*"):
        if is_temp_file(p):
            p.unlink()


def read_scan(path: Path) -> dict[str, Any] | None:
    """The record of a finished scan, or ``None`` when the scan is still to run: not saved yet,
    or unreadable (then kept aside as ``*.json.unreadable``, never deleted)."""
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        path.replace(path.with_suffix(".json.unreadable"))
        return None


def write_scan(path: Path, rec: dict[str, Any]) -> None:
    """Save a finished scan's record where :func:`read_scan` finds it on the next run."""
    atomic_write_bytes(path, json.dumps(rec, indent=1).encode())


def reference_path(out: Path, subject_id: str) -> Path:
    """The expert's reference view of a subject (PNG; its ``.json`` beside it says what it is)."""
    return out / "reference" / f"{safe_name(subject_id)}.png"


def read_reference(out: Path, subject_id: str) -> np.ndarray:
    """The reference view of ``subject_id`` written by :func:`write_reference`."""
    import cv2
    img = cv2.imread(str(reference_path(out, subject_id)), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"reference view of {subject_id} is missing or unreadable: {reference_path(out, subject_id)}")
    return img


def write_reference(out: Path, subject_id: str, img: np.ndarray, meta: dict[str, Any]) -> None:
    """Save a subject's reference view and what it is (``meta``); the PNG last, so that its
    presence means both are complete."""
    import cv2
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError(f"could not encode the reference view of {subject_id}")
    atomic_write_json(reference_path(out, subject_id).with_suffix(".json"), meta)
    atomic_write_bytes(reference_path(out, subject_id), buf.tobytes())
