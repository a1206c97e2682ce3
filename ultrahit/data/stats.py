"""Per-episode and dataset statistics in LeRobot's ``stats.json`` layout.

Every feature gets ``min``, ``max``, ``mean``, ``std``, ``count`` and the quantiles
``q01 q10 q50 q90 q99`` (LeRobot 0.4 keys). Numeric features: one value per vector element,
computed exactly over the episode's frames, ignoring NaN. Images: one value per RGB channel in
``[0, 1]`` with shape ``[3, 1, 1]``, computed exactly over *all* pixels from per-frame
256-bin histograms (LeRobot samples and downsizes frames instead). ``count`` is the number of
frames, shape ``[1]``.

A grayscale image (one channel, stored as a one-channel lossless PNG) gets its statistics
repeated over three channels (:func:`as_rgb_stats`): LeRobot opens every image as RGB to
compute statistics and requires image statistics of shape ``[3, 1, 1]`` when it aggregates
them (``merge_datasets``, ``delete_episodes``, ``split_dataset``, ``MultiLeRobotDataset``,
``save_episode``), so that is what a grey image's statistics are in LeRobot's own datasets.

Dataset statistics aggregate the per-episode ones the way LeRobot does: exact min/max,
count-weighted mean, pooled variance, and count-weighted averages of the quantiles (an
approximation for quantiles only).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(round(q * 100)):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)

FeatureStats = dict[str, np.ndarray]


def image_histogram(image: np.ndarray) -> np.ndarray:
    """Per-channel 256-bin histogram of a ``uint8 [H, W, C]`` image, shape ``[C, 256]`` int64."""
    c = image.shape[2]
    flat = image.reshape(-1, c)
    return np.stack([np.bincount(flat[:, i], minlength=256) for i in range(c)]).astype(np.int64)


def image_stats_from_histograms(histograms: np.ndarray) -> FeatureStats:
    """Statistics of an episode's images from per-frame histograms ``[n_frames, C, 256]``."""
    if histograms.ndim != 3 or histograms.shape[2] != 256 or histograms.shape[0] == 0:
        raise ValueError(f"expected histograms [n_frames>0, C, 256], got {histograms.shape}")
    h = histograms.sum(axis=0).astype(np.float64)  # [C, 256]
    levels = np.arange(256, dtype=np.float64) / 255.0
    total = h.sum(axis=1)
    mean = (h * levels).sum(axis=1) / total
    var = (h * levels**2).sum(axis=1) / total - mean**2
    present = h > 0
    vmin = np.array([levels[np.argmax(p)] for p in present])
    vmax = np.array([levels[255 - np.argmax(p[::-1])] for p in present])
    cdf = np.cumsum(h, axis=1) / total[:, None]
    out: FeatureStats = {
        "min": vmin, "max": vmax, "mean": mean, "std": np.sqrt(np.maximum(var, 0.0)),
        "count": np.array([histograms.shape[0]], dtype=np.int64),
    }
    for q, key in zip(QUANTILES, QUANTILE_KEYS, strict=True):
        # smallest grey level whose cumulative share reaches q
        out[key] = np.array([levels[int(np.searchsorted(row, q - 1e-12))] for row in cdf])
    return {k: (v if k == "count" else v.reshape(-1, 1, 1)) for k, v in out.items()}


def as_rgb_stats(stats: FeatureStats) -> FeatureStats:
    """Image statistics of shape ``[1, 1, 1]`` (grayscale) repeated to ``[3, 1, 1]``, as LeRobot
    computes them for a grey image (it converts to RGB first); other shapes are returned as is."""
    return {k: (v if k == "count" or np.shape(v)[:1] != (1,) else np.repeat(np.asarray(v), 3, axis=0))
            for k, v in stats.items()}


def numeric_stats(values: np.ndarray) -> FeatureStats:
    """Statistics of ``values [n_frames, dim]`` per element, ignoring NaN.

    An element that is NaN on every frame gets NaN statistics.
    """
    if values.ndim != 2 or values.shape[0] == 0:
        raise ValueError(f"expected values [n_frames>0, dim], got {values.shape}")
    x = values.astype(np.float64)
    all_nan = np.all(np.isnan(x), axis=0)
    safe = np.where(all_nan[None, :], 0.0, x)  # avoids numpy's all-NaN warnings; fixed below
    out: FeatureStats = {
        "min": np.nanmin(safe, axis=0),
        "max": np.nanmax(safe, axis=0),
        "mean": np.nanmean(safe, axis=0),
        "std": np.nanstd(safe, axis=0),
        "count": np.array([values.shape[0]], dtype=np.int64),
    }
    qs = np.nanquantile(safe, QUANTILES, axis=0)
    for i, key in enumerate(QUANTILE_KEYS):
        out[key] = qs[i]
    for key in out:
        if key != "count":
            out[key] = np.where(all_nan, np.nan, out[key])
    return out


def aggregate(stats_list: Sequence[Mapping[str, Mapping[str, np.ndarray]]]) -> dict[str, FeatureStats]:
    """Combine per-episode statistics ``[{feature: {stat: array}}]`` into dataset statistics."""
    keys: list[str] = []
    for s in stats_list:
        keys.extend(k for k in s if k not in keys)
    out: dict[str, FeatureStats] = {}
    for key in keys:
        parts = [s[key] for s in stats_list if key in s]
        counts = np.array([float(p["count"][0]) for p in parts])
        means = np.stack([np.asarray(p["mean"], dtype=np.float64) for p in parts])
        stds = np.stack([np.asarray(p["std"], dtype=np.float64) for p in parts])
        mins = np.stack([np.asarray(p["min"], dtype=np.float64) for p in parts])
        maxs = np.stack([np.asarray(p["max"], dtype=np.float64) for p in parts])
        # episodes whose value is NaN (feature never available there) carry no weight
        valid = ~np.isnan(means)
        w = np.where(valid, counts.reshape((-1,) + (1,) * (means.ndim - 1)), 0.0)
        wsum = w.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = (np.where(valid, means, 0.0) * w).sum(axis=0) / wsum
            var = (np.where(valid, stds**2 + (means - mean) ** 2, 0.0) * w).sum(axis=0) / wsum
            agg: FeatureStats = {
                "min": np.where(valid, mins, np.inf).min(axis=0),
                "max": np.where(valid, maxs, -np.inf).max(axis=0),
                "mean": mean,
                "std": np.sqrt(np.maximum(var, 0.0)),
                "count": np.array([int(counts.sum())], dtype=np.int64),
            }
            nothing = wsum == 0
            agg["min"] = np.where(nothing, np.nan, agg["min"])
            agg["max"] = np.where(nothing, np.nan, agg["max"])
            for q in QUANTILE_KEYS:
                if all(q in p for p in parts):
                    qv = np.stack([np.asarray(p[q], dtype=np.float64) for p in parts])
                    agg[q] = (np.where(valid, qv, 0.0) * w).sum(axis=0) / wsum
        out[key] = agg
    return out


def to_jsonable(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    """Nested lists for ``stats.json``."""
    return {k: {s: np.asarray(v).tolist() for s, v in fs.items()} for k, fs in stats.items()}


def from_jsonable(obj: Mapping[str, Mapping[str, Any]]) -> dict[str, FeatureStats]:
    """Inverse of :func:`to_jsonable` (lists become numpy arrays)."""
    return {k: {s: np.asarray(v, dtype=np.int64 if s == "count" else np.float64) for s, v in fs.items()}
            for k, fs in obj.items()}
