"""The one override helper of the commands (``--set FIELD=VALUE``, ``table1 --option``) and the
typed read of saved settings (:mod:`ultrahit.core.settings`)."""
from dataclasses import dataclass, field

import pytest

from ultrahit.core.settings import added_later, config_fields, from_saved, override, parse_overrides, values_before


@dataclass(frozen=True)
class Inner:
    width: int = 4
    rate: float = 0.5
    kind: str = "a"


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    count: int = 1
    band: tuple[float, float] | None = (1.0, 2.0)
    steps: tuple[int, ...] = (1, 2)
    flag: bool = False
    limit: int | None = None
    inner: Inner = field(default_factory=Inner)
    late: float = added_later(3.0, before=1.0)

    def __post_init__(self) -> None:
        if self.count < 0:
            raise ValueError(f"count must be at least 0, got {self.count}")


def test_values_are_json_or_the_bare_string():
    assert parse_overrides(["count=3", "inner.kind=b", "band=[1, 2.5]", "limit=null", "flag=true", "name= y z "]) == {
        "count": 3, "inner.kind": "b", "band": [1, 2.5], "limit": None, "flag": True, "name": "y z"}
    assert parse_overrides(["name=a=b"]) == {"name": "a=b"}  # the first '=' splits
    with pytest.raises(ValueError, match="--set takes FIELD=VALUE .*got 'count'"):
        parse_overrides(["count"])
    with pytest.raises(ValueError, match="--option takes FIELD=VALUE"):
        parse_overrides(["=3"], flag="--option")


def test_override_types_values_by_their_fields_and_follows_dotted_paths():
    cfg = override(Outer(), parse_overrides(["count=3", "band=[1, 2.5]", "steps=[4]", "limit=7", "inner.rate=1",
                                             "inner.kind=b", "late=2"]))
    assert cfg == Outer(count=3, band=(1.0, 2.5), steps=(4,), limit=7, inner=Inner(rate=1.0, kind="b"), late=2.0)
    assert isinstance(cfg.inner.rate, float) and isinstance(cfg.band, tuple)
    assert override(cfg, {"band": None, "limit": None}).band is None
    assert override(Outer(), {"inner": {"width": 8}}).inner == Inner(width=8)  # a group as one object
    assert override(Outer(), {}) == Outer()
    assert config_fields(Outer, fixed=("name",)) == ["count", "band", "steps", "flag", "limit", "inner.width",
                                                     "inner.rate", "inner.kind", "late"]


@pytest.mark.parametrize("changes, message", [
    ({"cuont": 3}, "--set: unknown field 'cuont' of Outer; allowed: name, count, band, steps, flag, limit, "
                   "inner.width, inner.rate, inner.kind, late"),
    ({"inner.depth": 3}, "unknown field 'inner.depth'"),
    ({"inner": 3}, "inner is a group of settings; set one of its fields (inner.width, inner.rate, inner.kind)"),
    ({"count": "three"}, "--set count: expected an integer, got 'three'"),
    ({"count": True}, "--set count: expected an integer, got True"),
    ({"flag": 1}, "--set flag: expected true or false, got 1"),
    ({"band": [1, 2, 3]}, "--set band: expected a list of 2 numbers or null, got [1, 2, 3]"),
    ({"steps": [1, "a"]}, "--set steps: expected a list of integers, got [1, 'a']"),
    ({"inner.rate": "fast"}, "--set inner.rate: expected a number, got 'fast'"),
    ({"count": -1}, "count must be at least 0, got -1"),  # the dataclass's own check
])
def test_a_bad_override_is_one_line_naming_the_field(changes, message):
    with pytest.raises(ValueError) as e:
        override(Outer(), changes)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_a_fixed_field_is_refused_and_the_flag_is_named():
    with pytest.raises(ValueError, match=r"^--option: name cannot be set here; allowed: count,"):
        override(Outer(), {"name": "y"}, flag="--option", fixed=("name",))


def test_saved_settings_read_back_typed_with_the_values_of_older_saves():
    assert values_before(Outer) == {"late": 1.0}
    saved = {"name": "x", "count": 2, "band": [1, 3], "steps": [5], "inner": {"rate": 1}}
    cfg = from_saved(Outer, saved)
    assert cfg == Outer(count=2, band=(1.0, 3.0), steps=(5,), inner=Inner(rate=1.0), late=1.0)  # late: as before
    with pytest.raises(ValueError, match="unknown field.*bogus of Outer"):
        from_saved(Outer, {"bogus": 1})
    with pytest.raises(ValueError, match="saved settings inner: width must be an integer, got 'wide'"):
        from_saved(Outer, {"inner": {"width": "wide"}})
