#!/usr/bin/env python
"""Dataset throughput: writing, size on disk, random frame reads, sequence sampling (T=5).

    .venv/bin/python bench/bench_data.py                     # 16 episodes x 150 frames
    .venv/bin/python bench/bench_data.py --episodes 40 --png fast 1 6

Images are synthetic B-mode-like frames (speckle: Rayleigh envelope blurred by a PSF, depth
attenuation, bright layers, an anechoic vessel, log compression), so PNG sizes resemble real
ultrasound rather than incompressible noise. One process, one thread.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from ultrahit.data import (
    DEFAULT_SCHEMA,
    DatasetReader,
    DatasetWriter,
    EpisodeMeta,
    SequenceConfig,
    SequenceSampler,
    WriterConfig,
)


def synthetic_frames(n: int, seed: int = 0, size: int = 256) -> np.ndarray:
    """``n`` distinct speckle-like uint8 frames ``[n, size, size, 1]``."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    out = np.empty((n, size, size, 1), np.uint8)
    for i in range(n):
        env = rng.rayleigh(1.0, (size, size)).astype(np.float32)
        env = cv2.GaussianBlur(env, (0, 0), sigmaX=1.5, sigmaY=0.7)
        echo = 0.6 + 0.4 * np.sin(yy / 17.0 + i * 0.05) ** 2
        echo[(np.abs(yy - 60 - 3 * np.sin(i / 9)) < 3)] = 2.5  # bright layer (fascia)
        vessel = (xx - 128 - 10 * np.sin(i / 20)) ** 2 + (yy - 150) ** 2 < 28**2
        echo[vessel] = 0.05
        img = env * echo * np.exp(-yy / 400.0)
        db = 20 * np.log10(img + 1e-3)
        out[i, :, :, 0] = np.clip((db + 50) / 55 * 255, 0, 255).astype(np.uint8)
    return out


def frame_dict(img: np.ndarray, i: int, rng: np.random.Generator) -> dict:
    return {
        "observation.images.ultrasound": img,
        "observation.state": rng.normal(size=13).astype(np.float32),
        "action": int(rng.integers(0, 12)),
        "label.stage": 1 if i < 90 else 2,
        "label.gate": int(rng.random() < 0.1),
        "label.stop": 0,
        "label.distances": rng.normal(size=6).astype(np.float32),
        "label.view_scores": rng.random(2).astype(np.float32),
    }


def bench_write(root: Path, episodes: int, length: int, pool: np.ndarray, png: str) -> dict[str, float]:
    rng = np.random.default_rng(1)
    cfg = WriterConfig(png_fast=True) if png == "fast" else WriterConfig(png_fast=False, png_compression=int(png))
    t0 = time.perf_counter()
    with DatasetWriter(root, DEFAULT_SCHEMA, fps=1.5, config=cfg) as w:
        save_s = 0.0
        for ep in range(episodes):
            w.start_episode(EpisodeMeta(subject_id=f"s{ep:03d}"))
            for i in range(length):
                w.add_frame(frame_dict(pool[(ep * length + i) % len(pool)], i, rng))
            ts = time.perf_counter()
            w.save_episode(success=True)
            save_s += time.perf_counter() - ts
    dt = time.perf_counter() - t0
    frames = episodes * length
    data_bytes = sum(p.stat().st_size for p in (root / "data").rglob("*.parquet"))
    all_bytes = sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and ".ultrahit" not in p.parts)
    return {"frames": frames, "write_fps": frames / dt, "save_ms": 1000 * save_s / episodes,
            "mb_per_1000": all_bytes / frames * 1000 / 2**20, "data_mb_per_1000": data_bytes / frames * 1000 / 2**20}


def bench_read(root: Path, n: int = 500) -> dict[str, float]:
    r = DatasetReader(root)
    rng = np.random.default_rng(2)
    idx = rng.integers(0, r.num_frames, n)
    t0 = time.perf_counter()
    for i in idx:
        r.frame(int(i))
    return {"random_frame_per_s": n / (time.perf_counter() - t0)}


def bench_sequences(root: Path, cache: str, batch: int = 256) -> dict[str, float]:
    t0 = time.perf_counter()
    s = SequenceSampler(root, SequenceConfig(length=5, cache=cache, cache_dir=root / ".bench-cache"))
    build = time.perf_counter() - t0
    rng = np.random.default_rng(3)
    n_items = 5000
    idx = rng.integers(0, len(s), n_items)
    t0 = time.perf_counter()
    for i in idx:
        s[int(i)]
    item_rate = n_items / (time.perf_counter() - t0)
    n_batches = 40
    batches = [rng.integers(0, len(s), batch) for _ in range(n_batches)]
    t0 = time.perf_counter()
    for b in batches:
        s.get_batch(b)
    batch_rate = n_batches * batch / (time.perf_counter() - t0)
    return {"cache_build_s": build, "decode_fps": s.reader.total_frames_all / build,
            "item_per_s": item_rate, "batch_per_s": batch_rate}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--length", type=int, default=150, help="frames per episode")
    p.add_argument("--png", nargs="+", default=["fast", "1"],
                   help="PNG settings to compare: 'fast' (default writer setting) or zlib levels 0..9")
    p.add_argument("--workdir", type=Path, default=None, help="where to write (default: a temp folder)")
    args = p.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-data-"))
    pool = synthetic_frames(min(256, args.episodes * args.length))
    rows = []
    try:
        for level in args.png:
            root = work / f"png{level}"
            shutil.rmtree(root, ignore_errors=True)
            w = bench_write(root, args.episodes, args.length, pool, level)
            rows.append((f"write, PNG {level}", f"{w['write_fps']:.0f} frames/s",
                         f"{w['frames']} frames; save_episode {w['save_ms']:.0f} ms/episode"))
            rows.append((f"size on disk, PNG {level}", f"{w['mb_per_1000']:.1f} MB / 1000 frames",
                         f"data files {w['data_mb_per_1000']:.1f} MB / 1000 frames"))
        root = work / f"png{args.png[0]}"
        rows.append(("random frame read (decode)", f"{bench_read(root)['random_frame_per_s']:.0f} frames/s",
                     "DatasetReader.frame(i)"))
        for cache in ("memory", "disk"):
            s = bench_sequences(root, cache)
            rows.append((f"sequence cache build ({cache})", f"{s['decode_fps']:.0f} frames/s",
                         f"{s['cache_build_s']:.1f} s, decode once"))
            rows.append((f"sequence samples T=5, items ({cache})", f"{s['item_per_s']:.0f} samples/s",
                         "sampler[i]"))
            rows.append((f"sequence samples T=5, batch 256 ({cache})", f"{s['batch_per_s']:.0f} samples/s",
                         "sampler.get_batch(idx)"))
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print(f"{'measure':<{w0}}  {'result':>{w1}}  notes")
    print("-" * (w0 + w1 + 40))
    for a, b, c in rows:
        print(f"{a:<{w0}}  {b:>{w1}}  {c}")


if __name__ == "__main__":
    main()
