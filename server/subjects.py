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
# ASCII digits only, as in the document's pattern (Python's \d also takes other scripts' digits).
_ID_RE = re.compile(r"^S[0-9]{4}$")
_SEED_RE = re.compile(r"^seed[:-]([0-9]{1,9})$")


def _any_digits(n: int) -> str:
    return "" if n == 0 else "[0-9]" if n == 1 else f"[0-9]{{{n}}}"


def id_range_pattern(size: int, width: int = 4) -> str:
    """A regular expression (no anchors) matching exactly the zero-padded numbers
    ``0 .. size-1`` of ``width`` digits: ``0000..0199`` is ``00[0-9]{2}|01[0-8][0-9]|019[0-8]|0199``."""
    top = min(int(size), 10 ** width) - 1
    if top < 0:
        raise ValueError(f"a population of {size} subjects has no ids")
    digits = f"{top:0{width}d}"
    alts = []
    for i, d in enumerate(int(c) for c in digits):
        if d > 0:  # the same prefix, a smaller digit here, anything after
            rest = width - i - 1
            alts.append(digits[:i] + ("0" if d == 1 else f"[0-{d - 1}]") + _any_digits(rest))
    return "|".join(alts + [digits])


def public_subject_id(subject_id: str) -> str:
    """The id the console shows for a simulator subject id (``standard-X`` -> ``standard``)."""
    return "standard" if subject_id == _STANDARD_X else subject_id


@dataclass(frozen=True)
class SubjectCatalog:
    """Resolves subject ids of one population."""

    population: Population

    def pattern(self) -> str:
        """Every id :meth:`resolve` accepts, as a JSON-schema pattern (the OpenAPI document's):
        the standard subjects, this population's ids and ``seed:N``."""
        return rf"^(standard(-[FMX])?|S({id_range_pattern(self.population.size)})|seed[:-][0-9]{{1,9}})$"

    def describe_ids(self) -> str:
        return (f"'standard', 'standard-F', 'standard-M', a population id S0000..S{self.population.size - 1:04d} "
                f"or 'seed:N'")

    def resolve(self, spec: str) -> Subject:
        """The subject for an id; InvalidRequest with the valid forms otherwise."""
        spec = self.validate(spec)
        if spec in STANDARD_IDS or spec == _STANDARD_X:
            return Subject.standard() if spec in ("standard", _STANDARD_X) else Subject.standard(spec[-1])
        m = _SEED_RE.match(spec)
        if m:
            return Subject.sample(int(m.group(1)))
        try:
            return self.population.subject(spec)
        except ValueError as e:
            raise InvalidRequest(str(e)) from None

    def validate(self, spec: str) -> str:
        """Check an id without building the subject (a quarter of a second each, and a trial
        batch names hundreds); returns it stripped. Accepts exactly what :meth:`resolve` does."""
        if not isinstance(spec, str) or not spec.strip():
            raise InvalidRequest(f"subject must be one of {self.describe_ids()}")
        spec = spec.strip()
        if spec in STANDARD_IDS or spec == _STANDARD_X or _SEED_RE.match(spec):
            return spec
        if _ID_RE.match(spec):
            if int(spec[1:]) < self.population.size:
                return spec
            raise InvalidRequest(f"unknown subject id {spec!r}: ids are S0000..S{self.population.size - 1:04d}")
        raise InvalidRequest(f"unknown subject {spec!r}: use {self.describe_ids()}")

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
