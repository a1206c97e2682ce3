"""Small statistics for the closed-loop reports: Wilson intervals, mean (min-max), force figures.

Kept apart from the runners so that any report (Table I, robustness, the console's trials) can
state a success rate with its uncertainty the same way.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

#: Force the subject feels above which a second counts as uncomfortable (N). Probe forces in
#: carotid scanning are a few newtons; robotic ultrasound designs cap around 10 N.
HIGH_FORCE_N = 8.0


@dataclass(frozen=True)
class Proportion:
    """``k`` successes of ``n`` with a Wilson score interval at ``confidence``."""

    k: int
    n: int
    lo: float
    hi: float
    confidence: float = 0.95

    @property
    def rate(self) -> float:
        return self.k / self.n if self.n else float("nan")

    def format(self) -> str:
        """``80% (16/20) [58-92]``: rate, counts and the interval in percent."""
        if not self.n:
            return "n/a (0 scans)"
        return f"{self.rate:.0%} ({self.k}/{self.n}) [{self.lo * 100:.0f}-{self.hi * 100:.0f}]"


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> Proportion:
    """Wilson score interval of a binomial proportion (scipy's ``binomtest``).

    Why Wilson and not the normal approximation: with the paper's 10-20 trials and rates near
    0 or 1, the normal interval leaves [0, 1] or collapses to zero width; Wilson's does neither.
    """
    if not (isinstance(k, (int, np.integer)) and isinstance(n, (int, np.integer))):
        raise ValueError(f"k and n must be integers, got k={k!r}, n={n!r}")
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n == 0:
        return Proportion(0, 0, float("nan"), float("nan"), confidence)
    from scipy.stats import binomtest
    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return Proportion(int(k), int(n), float(ci.low), float(ci.high), confidence)


def mean_min_max(values: Sequence[float], fmt: str = "{:.1f}") -> str:
    """``mean (min-max)`` as the paper's Table I writes it; ``-`` for no values."""
    v = [float(x) for x in values]
    if not v:
        return "-"
    return f"{fmt.format(np.mean(v))} ({fmt.format(min(v))}-{fmt.format(max(v))})"


@dataclass(frozen=True)
class ForceFigures:
    """Contact force a subject feels over a set of scans."""

    mean_n: float
    p95_n: float
    seconds_above_mean: float  # per scan, seconds above HIGH_FORCE_N
    seconds_above_max: float


def scan_force_figures(samples: Sequence[float], period_s: float,
                       threshold_n: float = HIGH_FORCE_N) -> dict[str, float]:
    """Per-scan force figures from one force sample per decision.

    Each sample stands for the decision period that produced it, so the seconds above the
    threshold are ``period_s`` times the samples above it.
    """
    f = np.asarray(samples, dtype=float)
    if f.size == 0:
        return {"mean_n": float("nan"), "p95_n": float("nan"), "max_n": float("nan"), "seconds_above": 0.0}
    return {"mean_n": float(f.mean()), "p95_n": float(np.percentile(f, 95)), "max_n": float(f.max()),
            "seconds_above": float((f > threshold_n).sum() * period_s)}


def pooled_force_figures(per_scan_samples: Iterable[Sequence[float]], period_s: float,
                         threshold_n: float = HIGH_FORCE_N) -> ForceFigures | None:
    """Force figures of a method: mean and 95th percentile over every decision of every
    scan (pooled), seconds above the threshold per scan (mean and max). None if no samples."""
    scans = [np.asarray(s, dtype=float) for s in per_scan_samples]
    scans = [s for s in scans if s.size]
    if not scans:
        return None
    allf = np.concatenate(scans)
    above = [float((s > threshold_n).sum() * period_s) for s in scans]
    return ForceFigures(float(allf.mean()), float(np.percentile(allf, 95)), float(np.mean(above)), float(max(above)))


def cosine_max(features: np.ndarray, reference: np.ndarray) -> float:
    """Maximum over rows of ``features [N, F]`` of the cosine similarity to ``reference [F]``."""
    f = np.asarray(features, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64).reshape(-1)
    if f.ndim != 2 or f.shape[1] != r.size or f.shape[0] == 0:
        raise ValueError(f"features must be [N>0, {r.size}] for a reference of {r.size}, got {list(f.shape)}")
    num = f @ r
    den = np.linalg.norm(f, axis=1) * np.linalg.norm(r)
    sims = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
    return float(sims.max())
