"""Simulated subjects, the population sampler and reproducible subject splits."""
from __future__ import annotations

import hashlib
import json
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .anatomy import Anatomy
from .cache import ANATOMY_CACHE
from .params import SubjectParams
from .sampling import SamplingStats, sample_params_counted, standard_params
from .validity import check_anatomy

SCHEMA = "ultrahit.subject/1"
SPLITS = ("train", "val", "test")
DEFAULT_POPULATION_SEED = 2025


@dataclass(frozen=True)
class Subject:
    """One simulated patient: an id, the seed it was drawn from and every parameter explicit."""

    subject_id: str
    params: SubjectParams
    seed: int | None = None

    @classmethod
    def standard(cls, sex: str = "X") -> "Subject":
        """The population-mean subject (no tortuosity, standard ICA take-off)."""
        return cls(f"standard-{sex}", standard_params(sex), None)

    @classmethod
    def sample(cls, seed: int, sex: str | None = None, subject_id: str | None = None) -> "Subject":
        """Draw a valid subject from the population distributions; sex is drawn 50/50 if not
        given. Impossible anatomy is redrawn (see ``params.sample_params_counted``)."""
        return cls.sample_with_stats(seed, sex, subject_id)[0]

    @classmethod
    def sample_with_stats(cls, seed: int, sex: str | None = None,
                          subject_id: str | None = None) -> "tuple[Subject, SamplingStats]":
        """``sample`` plus what the sampler rejected on the way (draws, reasons)."""
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        rng = np.random.default_rng(int(seed))
        s = sex if sex is not None else ("F" if rng.random() < 0.5 else "M")
        params, stats = sample_params_counted(rng, s)
        return cls(subject_id or f"seed-{seed}", params, int(seed)), stats

    # --- persistence ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMA, "subject_id": self.subject_id, "seed": self.seed,
                "params": self.params.to_dict()}

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent, sort_keys=False)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Subject":
        if d.get("schema") != SCHEMA:
            raise ValueError(f"not a subject file: schema {d.get('schema')!r}, expected {SCHEMA!r}")
        if not isinstance(d.get("subject_id"), str) or not d["subject_id"]:
            raise ValueError("subject_id must be a non-empty string")
        if not isinstance(d.get("params"), dict):
            raise ValueError("params must be an object with every subject parameter")
        params = SubjectParams.from_dict(d["params"])
        check_anatomy(params)  # a subject file must describe a neck that could exist
        return cls(d["subject_id"], params, d.get("seed"))

    @classmethod
    def from_json(cls, text: str) -> "Subject":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"subject JSON is malformed: {e}") from None
        return cls.from_dict(d)

    def save(self, path: str | Path) -> Path:
        """Write the subject's JSON to ``path`` (a file; its folder is created) atomically."""
        path = Path(path)
        if path.is_dir():
            raise ValueError(f"{path} is a folder; give the file to write, e.g. {path / (self.subject_id + '.json')}")
        from ..core.atomic import atomic_write_bytes  # (lazy: the data package loads pyarrow)
        atomic_write_bytes(path, self.to_json().encode("utf-8"))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Subject":
        return cls.from_json(Path(path).read_text())

    def fingerprint(self) -> str:
        """Hash of the parameters: two subjects with equal fingerprints have equal anatomy."""
        return hashlib.sha1(json.dumps(self.params.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

    # --- geometry ------------------------------------------------------------------------
    def anatomy(self) -> Anatomy:
        """The subject's ``Anatomy``: voxelised once and shared while it is in use or among the
        few kept after it (:data:`~ultrahit.anatomy.cache.ANATOMY_CACHE`, by fingerprint)."""
        return ANATOMY_CACHE.get(self.fingerprint(), lambda: Anatomy(self.params))


MAX_POPULATION = 10_000


@dataclass(frozen=True)
class Population:
    """A reproducible population of ``size`` subjects with disjoint train/val/test splits.

    Subject ``i`` is ``S{i:04d}``, drawn from a seed derived from ``(seed, i)``; its split comes
    from a seeded permutation of the ids, so splits never overlap and never change for a given
    ``(seed, size, fractions)``.
    """

    seed: int = DEFAULT_POPULATION_SEED
    size: int = 200
    fractions: tuple[float, float, float] = (0.7, 0.15, 0.15)

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral) or self.seed < 0:
            raise ValueError(f"population seed must be a non-negative integer, got {self.seed!r}")
        # Ids are S + four digits (S0000..S9999): a larger population would name subjects no
        # subject spec can address.
        if (isinstance(self.size, bool) or not isinstance(self.size, numbers.Integral)
                or not 3 <= self.size <= MAX_POPULATION):
            raise ValueError(f"population size must be an integer in [3, {MAX_POPULATION}] (at least one subject per "
                             f"split; ids S0000..S{MAX_POPULATION - 1}), got {self.size!r}")
        if len(self.fractions) != 3 or any(f <= 0 for f in self.fractions) or abs(sum(self.fractions) - 1) > 1e-6:
            raise ValueError(f"fractions must be three positive numbers summing to 1 (train, val, test), "
                             f"got {self.fractions}")

    def subject_seed(self, index: int) -> int:
        return int(np.random.SeedSequence([self.seed, index]).generate_state(1)[0])

    def ids(self) -> list[str]:
        return [f"S{i:04d}" for i in range(self.size)]

    def subject(self, subject_id: str) -> Subject:
        """The subject with this id, e.g. ``'S0007'``."""
        index = self._index(subject_id)
        return Subject.sample(self.subject_seed(index), subject_id=subject_id)

    def _index(self, subject_id: str) -> int:
        ok = isinstance(subject_id, str) and len(subject_id) == 5 and subject_id[0] == "S" and subject_id[1:].isdigit()
        if not ok or int(subject_id[1:]) >= self.size:
            raise ValueError(f"unknown subject id {subject_id!r}: ids are S0000..S{self.size - 1:04d}")
        return int(subject_id[1:])

    def splits(self) -> dict[str, list[str]]:
        """Disjoint, reproducible split lists by subject id."""
        perm = np.random.default_rng(self.seed + 1).permutation(self.size)
        n_train = int(round(self.fractions[0] * self.size))
        n_val = max(1, int(round(self.fractions[1] * self.size)))
        n_train = min(n_train, self.size - n_val - 1)
        ids = self.ids()
        parts = (perm[:n_train], perm[n_train:n_train + n_val], perm[n_train + n_val:])
        return {name: [ids[i] for i in sorted(p)] for name, p in zip(SPLITS, parts)}

    def split(self, name: str) -> list[str]:
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r}; choose one of {list(SPLITS)}")
        return self.splits()[name]

    def split_of(self, subject_id: str) -> str:
        self._index(subject_id)
        for name, ids in self.splits().items():
            if subject_id in ids:
                return name
        raise AssertionError("unreachable: splits cover every id")
