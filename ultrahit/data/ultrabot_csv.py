"""Import / export of UltraBot's training CSV (LeapLabTHU/UltraBot ``action_decision``).

CSV layout (``meta.csv``): columns ``path, action_key, stage, supervise_distance, d1..d6``;
one row per image; ``path`` is relative to the CSV's folder (or absolute); ``action_key`` is
one of ``u i o j k l 9 7 8 5 6 4 x`` (``x`` = stop: the stage is complete at that image).

Key <-> action index: :data:`KEY_OF_ACTION` / :data:`ACTION_OF_KEY`, taken from
``ultrahit.core.actions.ACTIONS`` (the one action table): 0 forward ``i``, 1 back ``k``,
2 right ``l``, 3 left ``j``, 4 down ``o``, 5 up ``u``, 6 roll+ ``6``, 7 roll- ``4``, 8 pitch+ ``8``, 9 pitch- ``5``,
10 yaw+ ``9`` (clockwise), 11 yaw- ``7``.

Import mapping per row: image -> ``observation.images.ultrasound`` (grayscale, resized to
``image_size`` with area interpolation if it differs); key -> ``action`` (``x`` ->
``NO_ACTION`` and ``label.stop = 1``); ``stage`` -> ``label.stage``; ``d1..d6`` ->
``label.distances`` (as written); ``supervise_distance`` -> ``label.supervise_distance``;
``label.gate`` is derived: 0 when the action is the stage's routine action (stage 1 forward,
stage 2 yaw+) or a stop, else 1. UltraBot has no probe state or view scores, so the imported
schema (:func:`ultrabot_schema`) leaves them out.

Episode rule: rows are taken in file order; a new episode starts at a row when (1) it is the
first row, (2) its image folder differs from the previous row's (with
``group_by_folder=True``), (3) its stage is lower than the previous row's, or (4) the previous
row was a stop (``x``) of the same stage. The stage may rise inside an episode (1 then 2), so
a two-stage trajectory in one folder stays one episode.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..core.actions import ACTIONS
from ..core.atomic import atomic_write_bytes
from .meta import EpisodeMeta
from .reader import DatasetReader
from .schema import (
    DISTANCE_NAMES,
    IMAGE_DTYPE,
    NO_ACTION,
    NUM_ACTIONS,
    ULTRASOUND_IMAGE_KEY,
    DatasetSchema,
    Feature,
)
from .writer import DatasetWriter, WriterConfig

STOP_KEY = "x"
CSV_TAG = "csv-sha256:"  # episode-notes token naming the imported CSV's bytes
CSV_COLUMNS = ("path", "action_key", "stage", "supervise_distance", *DISTANCE_NAMES)
ROUTINE_ACTION = {1: 0, 2: 10}  # stage -> routine action index (forward, yaw+)

KEY_OF_ACTION: Mapping[int, str] = {int(a.index): str(a.key) for a in ACTIONS}
ACTION_OF_KEY: Mapping[str, int] = {k: i for i, k in KEY_OF_ACTION.items()}
if sorted(KEY_OF_ACTION) != list(range(NUM_ACTIONS)) or len(ACTION_OF_KEY) != NUM_ACTIONS:
    raise ImportError(f"the action table must map indices 0..{NUM_ACTIONS - 1} to distinct keys; got {KEY_OF_ACTION}")


def ultrabot_schema(image_height: int = 256, image_width: int = 256) -> DatasetSchema:
    """Schema of datasets imported from UltraBot CSVs."""
    return DatasetSchema({
        ULTRASOUND_IMAGE_KEY: Feature(IMAGE_DTYPE, (image_height, image_width, 1)),
        "action": Feature("int64", (1,), ("action_index",), value_range=(NO_ACTION, NUM_ACTIONS - 1)),
        "label.stage": Feature("int64", (1,), ("stage",), value_range=(1, 2)),
        "label.gate": Feature("int64", (1,), ("gate",), value_range=(0, 1)),
        "label.stop": Feature("int64", (1,), ("stop",), value_range=(0, 1)),
        "label.distances": Feature("float32", (6,), DISTANCE_NAMES),
        "label.supervise_distance": Feature("int64", (1,), ("supervise_distance",), value_range=(0, 1)),
    })


@dataclass(frozen=True)
class CsvRow:
    """One parsed CSV row."""

    line: int
    image_path: Path
    key: str
    stage: int
    supervise: int
    distances: tuple[float, ...]


def _parse_bool(text: str, line: int) -> int:
    t = text.strip().lower()
    if t in ("1", "true", "1.0"):
        return 1
    if t in ("0", "false", "0.0", ""):
        return 0
    raise ValueError(f"line {line}: supervise_distance must be 0/1/True/False, got {text!r}")


def read_ultrabot_csv(csv_path: str | os.PathLike[str], image_root: Path | None = None) -> list[CsvRow]:
    """Parse and check every row (columns, keys, stages, numbers, image files exist)."""
    csv_path = Path(csv_path)
    base = Path(image_root) if image_root is not None else csv_path.parent
    with open(csv_path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = [c for c in CSV_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{csv_path}: missing columns {missing}; UltraBot's layout is {list(CSV_COLUMNS)}")
        rows: list[CsvRow] = []
        for rec in reader:
            line = reader.line_num
            key = (rec["action_key"] or "").strip()
            if key != STOP_KEY and key not in ACTION_OF_KEY:
                raise ValueError(f"{csv_path} line {line}: action_key {key!r} is not one of "
                                 f"{sorted(ACTION_OF_KEY)} or {STOP_KEY!r} (stop)")
            try:
                stage = int(float(rec["stage"]))
                dist = tuple(float(rec[c]) for c in DISTANCE_NAMES)
            except (TypeError, ValueError) as e:
                raise ValueError(f"{csv_path} line {line}: stage and d1..d6 must be numbers ({e})") from e
            p = Path(rec["path"].strip())
            path = p if p.is_absolute() else base / p
            if not path.is_file():
                raise FileNotFoundError(f"{csv_path} line {line}: image {path} does not exist")
            rows.append(CsvRow(line, path, key, stage, _parse_bool(rec["supervise_distance"], line), dist))
    if not rows:
        raise ValueError(f"{csv_path} has no data rows")
    return rows


def split_episodes(rows: list[CsvRow], group_by_folder: bool = True) -> list[list[CsvRow]]:
    """Group rows into episodes by the rule in the module docstring."""
    episodes: list[list[CsvRow]] = []
    for i, r in enumerate(rows):
        prev = rows[i - 1] if i else None
        new = (prev is None
               or (group_by_folder and r.image_path.parent != prev.image_path.parent)
               or r.stage < prev.stage
               or (prev.key == STOP_KEY and r.stage == prev.stage))
        if new:
            episodes.append([])
        episodes[-1].append(r)
    return episodes


def _load_image(path: Path, size: tuple[int, int] | None) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError(f"image {path} cannot be read")
    if size is not None and img.shape != size:
        img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    return img[:, :, None]


def import_ultrabot_csv(csv_path: str | os.PathLike[str], dest: str | os.PathLike[str], *,
                        image_root: Path | None = None, image_size: tuple[int, int] | None = (256, 256),
                        fps: float = 1.5, split: str = "train", operator: str = "ultrabot-import",
                        group_by_folder: bool = True, writer_config: WriterConfig | None = None) -> list[int]:
    """Import an UltraBot CSV into a new dataset at ``dest`` (or append to one made by an
    earlier import with the same image size); returns the new episode indices.

    Every row is checked before anything is written. ``image_size=None`` keeps the images'
    own size (all must match). Episode notes record the CSV, its line range and the SHA-256
    of its bytes; importing a CSV whose bytes were imported into ``dest`` before is refused
    (ValueError naming the episodes), so the same demonstrations are never in a dataset twice.
    """
    if not Path(csv_path).is_file():
        raise ValueError(f"UltraBot CSV {csv_path} does not exist or is not a file")
    digest = hashlib.sha256(Path(csv_path).read_bytes()).hexdigest()
    rows = read_ultrabot_csv(csv_path, image_root)
    bad = sorted({r.stage for r in rows} - {1, 2})
    if bad:
        raise ValueError(f"{csv_path}: stages {bad} are not supported; this format has stages 1 and 2")
    if image_size is None:
        probe = cv2.imread(str(rows[0].image_path), cv2.IMREAD_GRAYSCALE)
        if probe is None:
            raise ValueError(f"image {rows[0].image_path} cannot be read")
        image_size = (int(probe.shape[0]), int(probe.shape[1]))
    schema = ultrabot_schema(*image_size)
    dest = Path(dest)
    writer = (DatasetWriter.open(dest, schema, fps, config=writer_config, on_incomplete="raise")
              if (dest / "meta" / "info.json").exists()
              else DatasetWriter(dest, schema, fps, robot_type="ultrabot", config=writer_config))
    saved: list[int] = []
    with writer:
        tag = f"{CSV_TAG}{digest}"
        before = [r["episode_index"] for r in writer.rows if tag in str(r.get("notes", "")).split()]
        if before:
            raise ValueError(f"{csv_path} was already imported into {dest} (episodes {before[0]}..{before[-1]}, "
                             "same CSV bytes); refusing to add it twice. Import an edited CSV, or into "
                             "another dataset")
        for ep_rows in split_episodes(rows, group_by_folder):
            notes = f"imported from {Path(csv_path).name} lines {ep_rows[0].line}-{ep_rows[-1].line}; " \
                    f"folder {ep_rows[0].image_path.parent} {tag}"
            writer.start_episode(EpisodeMeta(operator=operator, split=split, notes=notes,
                                             subject_id=ep_rows[0].image_path.parent.name))
            try:
                for r in ep_rows:
                    stop = r.key == STOP_KEY
                    action = NO_ACTION if stop else ACTION_OF_KEY[r.key]
                    writer.add_frame({
                        ULTRASOUND_IMAGE_KEY: _load_image(r.image_path, image_size),
                        "action": action,
                        "label.stage": r.stage,
                        "label.gate": 0 if stop or action == ROUTINE_ACTION[r.stage] else 1,
                        "label.stop": int(stop),
                        "label.distances": np.array(r.distances, dtype=np.float32),
                        "label.supervise_distance": r.supervise,
                    })
                success = ep_rows[-1].key == STOP_KEY
                saved.append(writer.save_episode(success=success))
            except BaseException:
                writer.discard_episode()
                raise
    return saved


def _fmt(x: float) -> str:
    """Shortest text that reads back to the same float32."""
    return "0" if not math.isfinite(float(x)) else str(np.float32(x))


def export_ultrabot_csv(dataset: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
                        image_key: str = ULTRASOUND_IMAGE_KEY, splits: tuple[str, ...] | None = None) -> Path:
    """Write ``out_dir/meta.csv`` and ``out_dir/images/episode_NNNNNN/frame_NNNNNN.png``.

    ``out_dir`` must not exist or be empty (nothing is overwritten). Stop frames get key
    ``x``; ``supervise_distance`` comes from ``label.supervise_distance`` if present, else
    1 where all distances are finite; non-finite distances are written as 0. The CSV is
    written last and atomically, so an interrupted export leaves no CSV. Returns its path.
    """
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty; export into a new folder")
    reader = DatasetReader(dataset, splits=splits)
    feats = reader.schema.features
    for need in ("action", "label.stage", image_key):
        if need not in feats:
            raise KeyError(f"dataset has no {need!r} feature; UltraBot's CSV needs it")
    if not reader.episode_indices:
        have = sorted({str(r.get("split")) for r in reader.all_episode_rows})
        raise ValueError(f"{dataset} has no episodes in split(s) {', '.join(splits or ())}; "
                         f"its episodes are in: {', '.join(have) or 'none'} (nothing written)")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for ep in reader.episode_indices:
        data = reader.episode_frames(ep, decode_images=False)
        folder = out / "images" / f"episode_{ep:06d}"
        folder.mkdir(parents=True, exist_ok=True)
        positions = reader.episode_positions(ep)
        dist = data.get("label.distances")
        for j in range(len(data["action"])):
            # stored bytes are already lossless PNG: copy them, no re-encoding
            png = reader.image_bytes(image_key, reader.global_index(positions[j]))
            rel = Path("images") / folder.name / f"frame_{j:06d}.png"
            (out / rel).write_bytes(png)
            stop = "label.stop" in data and int(data["label.stop"][j]) == 1
            a = int(data["action"][j])
            if stop:
                key = STOP_KEY
            elif a in KEY_OF_ACTION:
                key = KEY_OF_ACTION[a]
            else:
                raise ValueError(f"episode {ep} frame {j}: action {a} is neither a motion nor a stop frame")
            d = dist[j] if dist is not None else np.zeros(6, np.float32)
            if "label.supervise_distance" in data:
                sup = int(data["label.supervise_distance"][j])
            else:
                sup = int(dist is not None and bool(np.all(np.isfinite(d))))
            w.writerow([rel.as_posix(), key, int(data["label.stage"][j]), sup, *(_fmt(x) for x in d)])
    csv_path = out / "meta.csv"
    atomic_write_bytes(csv_path, buf.getvalue().encode("utf-8"))
    return csv_path
