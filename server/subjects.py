"""Subject ids named over the network: standard subjects, population ids and split lists.

Unlike the CLI's resolver, never a file path. Every id the console *shows* (in the state, a
scan, the recordings list) is one this catalog *accepts*: the simulator calls the default
subject ``standard-X`` and a sampled one ``seed-7``; the console shows ``standard`` and
accepts ``standard-X``, ``seed:7`` and ``seed-7`` alike, so "Continue from here", which sends
the state's ``standard-X`` back, is never refused.

This module sits below :mod:`server.console` and :mod:`server.trial_jobs`, which both use it
(it used to live in ``console.py``, and ``trial_jobs`` importing it from there was a cycle).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

from ultrahit.anatomy import SPLITS, Population, Subject

from .errors import InvalidRequest

#: The standard subjects as the console lists them.
STANDARD_IDS = ("standard", "standard-F", "standard-M")
#: The simulator's own name of the default (sex "X") standard subject.
_STANDARD_X = "standard-X"
_ID_RE = re.compile(r"^S\d{4}$")
_SEED_RE = re.compile(r"^seed[:-](\d{1,9})$")
#: Every accepted form, as a JSON-schema pattern (documented in the OpenAPI schema).
SUBJECT_PATTERN = r"^(standard(-[FMX])?|S\d{4}|seed[:-]\d{1,9})$"


def public_subject_id(subject_id: str) -> str:
    """The id the console shows for a simulator subject id (``standard-X`` -> ``standard``)."""
    return "standard" if subject_id == _STANDARD_X else subject_id


@dataclass(frozen=True)
class SubjectCatalog:
    """Resolves subject ids of one population."""

    population: Population

    def describe_ids(self) -> str:
        return (f"'standard', 'standard-F', 'standard-M', a population id S0000..S{self.population.size - 1:04d} "
                f"or 'seed:N'")

    def resolve(self, spec: str) -> Subject:
        """The subject for an id; InvalidRequest with the valid forms otherwise."""
        if not isinstance(spec, str) or not spec.strip():
            raise InvalidRequest(f"subject must be one of {self.describe_ids()}")
        spec = spec.strip()
        if spec in STANDARD_IDS or spec == _STANDARD_X:
            return Subject.standard() if spec in ("standard", _STANDARD_X) else Subject.standard(spec[-1])
        m = _SEED_RE.match(spec)
        if m:
            return Subject.sample(int(m.group(1)))
        if _ID_RE.match(spec):
            try:
                return self.population.subject(spec)
            except ValueError as e:
                raise InvalidRequest(str(e)) from None
        raise InvalidRequest(f"unknown subject {spec!r}: use {self.describe_ids()}")

    def validate(self, spec: str) -> str:
        """Check an id without building the subject; returns it stripped."""
        self.resolve(spec)
        return spec.strip()

    def split_of(self, spec: str) -> str:
        """Dataset split of a subject: its population split, 'train' for the others."""
        spec = spec.strip()
        if _ID_RE.match(spec):
            return self.population.split_of(spec)
        return "train"

    def splits(self) -> dict[str, list[str]]:
        return _splits(self.population)

    def split(self, name: str) -> list[str]:
        if name not in SPLITS:
            raise InvalidRequest(f"unknown split {name!r}; choose one of {list(SPLITS)}")
        return self.splits()[name]

    def listing(self) -> dict:
        return {"population": {"seed": self.population.seed, "size": self.population.size},
                "standard": list(STANDARD_IDS), "splits": self.splits(),
                "forms": self.describe_ids()}


@lru_cache(maxsize=4)
def _splits(population: Population) -> dict[str, list[str]]:
    return population.splits()
