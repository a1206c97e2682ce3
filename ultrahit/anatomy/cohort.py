"""Training anatomies beyond the default population, and the proof that none is a held-out one.

Generalisation to new patients grows with the number of distinct training anatomies, and the
default population (200 subjects, 140 of them for training) is small. A :class:`Cohort` draws
any number of further subjects, ids ``C0000``, ``C0001``, ..., all for training, from a seed
stream of its own. Its subjects never share an id with the default population's ``S`` ids, and
the val and test splits stay exactly as they are, so every figure stays comparable.

Ids alone prove nothing (a larger population of the same seed re-uses the same draws under
another split), so :func:`separation` compares the anatomy parameters themselves: no cohort
subject may equal a held-out one, and the closest pair is reported in units of each parameter's
allowed range.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from .params import PARAM_SPECS, SEXES, TAKEOFF_VARIANTS, TORTUOSITY_TYPES, SubjectParams
from .subject import MAX_POPULATION, Population, Subject

COHORT_PREFIX = "C"
#: Mixed into every cohort subject's seed, so no cohort draw can coincide with a population draw
#: of the same numbers (``Population`` seeds are ``SeedSequence([seed, index])``).
COHORT_STREAM = 0xC0407
#: The smallest normalised distance a training anatomy must keep from every held-out one.
#: Two independent draws are about 0.3 apart; equal parameters are 0.
MIN_SEPARATION = 1e-3
_CATEGORICAL = {"sex": SEXES, "ica_takeoff_variant": TAKEOFF_VARIANTS, "ica_tortuosity": TORTUOSITY_TYPES}


@dataclass(frozen=True)
class Cohort:
    """``size`` training subjects ``C0000``.. drawn from ``seed`` (independent of any population)."""

    seed: int = 1
    size: int = 1000

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral) or self.seed < 0:
            raise ValueError(f"cohort seed must be a non-negative integer, got {self.seed!r}")
        if (isinstance(self.size, bool) or not isinstance(self.size, numbers.Integral)
                or not 0 <= self.size <= MAX_POPULATION):
            raise ValueError(f"cohort size must be an integer in [0, {MAX_POPULATION}] "
                             f"(ids {COHORT_PREFIX}0000..{COHORT_PREFIX}{MAX_POPULATION - 1}), got {self.size!r}")

    def ids(self) -> list[str]:
        return [f"{COHORT_PREFIX}{i:04d}" for i in range(self.size)]

    def subject_seed(self, index: int) -> int:
        return int(np.random.SeedSequence([COHORT_STREAM, self.seed, index]).generate_state(1)[0])

    def subject(self, subject_id: str) -> Subject:
        """The cohort subject with this id, e.g. ``'C0007'``."""
        ok = (isinstance(subject_id, str) and len(subject_id) == 5 and subject_id[0] == COHORT_PREFIX
              and subject_id[1:].isdigit() and int(subject_id[1:]) < self.size)
        if not ok:
            raise ValueError(f"unknown cohort subject id {subject_id!r}: ids are {COHORT_PREFIX}0000.."
                             f"{COHORT_PREFIX}{self.size - 1:04d}")
        return Subject.sample(self.subject_seed(int(subject_id[1:])), subject_id=subject_id)

    def subjects(self) -> list[Subject]:
        return [self.subject(i) for i in self.ids()]


def is_cohort_id(subject_id: str) -> bool:
    """True for a cohort id (``C`` + four digits)."""
    return (isinstance(subject_id, str) and len(subject_id) == 5 and subject_id[0] == COHORT_PREFIX
            and subject_id[1:].isdigit())


def parameter_vector(params: SubjectParams) -> np.ndarray:
    """Continuous parameters scaled to their allowed range ([0, 1] each), categorical ones as
    their index: the space in which two anatomies are compared."""
    cont = [(getattr(params, s.name) - s.lo) / (s.hi - s.lo) for s in PARAM_SPECS]
    cats = [choices.index(getattr(params, n)) for n, choices in _CATEGORICAL.items()]
    return np.array(cont + cats, dtype=np.float64)


@dataclass(frozen=True)
class Separation:
    """How far a set of training anatomies stays from a held-out set."""

    n_train: int
    n_held_out: int
    identical: tuple[tuple[str, str], ...]  # (training id, held-out id) with equal parameters
    min_distance: float  # smallest normalised L-infinity distance over all pairs
    closest: tuple[str, str]

    @property
    def ok(self) -> bool:
        return not self.identical and self.min_distance >= MIN_SEPARATION

    def describe(self) -> str:
        verdict = "separated" if self.ok else "NOT separated"
        return (f"{verdict}: {self.n_train} training anatomies vs {self.n_held_out} held-out ones; "
                f"{len(self.identical)} identical; closest pair {self.closest[0]} / {self.closest[1]} at "
                f"{self.min_distance:.3f} of a parameter's range (minimum allowed {MIN_SEPARATION:g})")


def separation(train: Sequence[Subject], held_out: Sequence[Subject]) -> Separation:
    """Compare every training anatomy with every held-out one by their parameters."""
    if not train or not held_out:
        raise ValueError("separation needs at least one training and one held-out subject")
    a = np.stack([parameter_vector(s.params) for s in train])
    b = np.stack([parameter_vector(s.params) for s in held_out])
    nc = len(PARAM_SPECS)
    best, pair, identical = math.inf, ("", ""), []
    for i, row in enumerate(a):
        cont = np.abs(b[:, :nc] - row[:nc]).max(axis=1)
        same_cat = (b[:, nc:] == row[nc:]).all(axis=1)
        # A differing sex, take-off or tortuosity type is a different anatomy: distance 1.
        d = np.where(same_cat, cont, np.maximum(cont, 1.0))
        j = int(np.argmin(d))
        if d[j] < best:
            best, pair = float(d[j]), (train[i].subject_id, held_out[j].subject_id)
        identical += [(train[i].subject_id, held_out[k].subject_id) for k in np.flatnonzero(d == 0.0)]
    return Separation(len(train), len(held_out), tuple(identical), best, pair)


def held_out_subjects(population: Population | None = None, splits: Iterable[str] = ("val", "test")) -> list[Subject]:
    """The subjects of ``splits`` of ``population`` (default: the default population)."""
    pop = population or Population()
    return [pop.subject(sid) for name in splits for sid in pop.split(name)]


def check_separation(train: Sequence[Subject], population: Population | None = None) -> Separation:
    """Raise ``ValueError`` if a training anatomy equals, or nearly equals, a val or test subject
    of ``population`` (default: the default population); returns the measured separation."""
    sep = separation(train, held_out_subjects(population))
    if not sep.ok:
        raise ValueError(f"training anatomies overlap the held-out subjects: {sep.describe()}")
    return sep
