"""Subject specs: the ways a user names a subject on the command line or in a request.

'standard' (also 'standard-F' / 'standard-M'), a population id like 'S0007', 'seed:123', a
subject JSON file, or (where several are taken) a folder of them. Every way a spec can be wrong
is a ``ValueError`` whose message says what is accepted.
"""
from __future__ import annotations

import json
from pathlib import Path

from .subject import Population, Subject


def load_subject_file(path: Path) -> Subject:
    """A subject from its JSON file; every way the file can be wrong is a ValueError."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"subject file {path} cannot be read: {e}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"subject file {path} is not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"subject file {path} must hold a JSON object (schema, subject_id, seed, params), "
                         f"got a JSON {type(data).__name__}; write one with `ultrahit subject ID --save FILE`")
    try:
        return Subject.from_dict(data)
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        raise ValueError(f"subject file {path}: {e}") from None


def resolve_subject(spec: str, population: Population | None = None) -> Subject:
    """A subject from 'standard', 'standard-F', an id like 'S0007', 'seed:123' or a JSON path.

    A path (anything ending in ``.json``, or an existing file) is always read as a subject file,
    whatever the id inside it looks like.
    """
    population = population or Population()
    if spec in ("standard", "standard-X"):
        return Subject.standard()
    if spec in ("standard-F", "standard-M"):
        return Subject.standard(spec[-1])
    if spec.startswith("seed:"):
        try:
            return Subject.sample(int(spec[5:]))
        except ValueError as e:
            raise ValueError(f"bad subject {spec!r}: {e}") from None
    path = Path(spec)
    # a bare population id ("S0007") means the population subject even if a file of that name
    # happens to lie in the working folder; "./S0007" or "S0007.json" mean the file
    is_id = len(spec) == 5 and spec[0] == "S" and spec[1:].isdigit()
    if spec.endswith(".json") or (path.is_file() and not is_id):
        if not path.is_file():
            raise ValueError(f"subject file {spec} does not exist")
        return load_subject_file(path)
    if path.is_dir():
        raise ValueError(f"{spec} is a folder; one subject is needed here (folders of subject files are "
                         "accepted by `ultrahit trials --subject` and `ultrahit executor --subject`)")
    if spec.startswith("S"):
        return population.subject(spec)
    raise ValueError(f"unknown subject {spec!r}: use 'standard', 'standard-F', 'standard-M', an id "
                     f"S0000..S{population.size - 1:04d}, 'seed:N' or a subject .json file")


def resolve_subjects(spec: str, population: Population | None = None) -> list[Subject]:
    """Like :func:`resolve_subject`, and a folder gives every ``*.json`` subject file in it
    (sorted by file name)."""
    path = Path(spec)
    if path.is_dir():
        files = sorted(p for p in path.glob("*.json") if p.is_file())
        if not files:
            raise ValueError(f"folder {spec} holds no subject .json files")
        return [load_subject_file(p) for p in files]
    return [resolve_subject(spec, population)]


def population_split(subject: Subject, population: Population) -> str | None:
    """The split of a population subject, or None for any other subject (a subject file whose
    id looks like a population id but whose parameters were edited belongs to no split)."""
    try:
        split = population.split_of(subject.subject_id)
    except ValueError:
        return None
    return split if population.subject(subject.subject_id).fingerprint() == subject.fingerprint() else None
