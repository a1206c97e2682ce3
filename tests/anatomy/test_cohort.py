"""Training anatomies beyond the default population: their ids, their reproducibility, and the
check that compares anatomy parameters (never ids) against the held-out subjects."""
import pytest

from ultrahit.anatomy import Population, Subject
from ultrahit.anatomy.cohort import (
    MIN_SEPARATION,
    Cohort,
    check_separation,
    held_out_subjects,
    is_cohort_id,
    separation,
)


@pytest.fixture(scope="module")
def held_out():
    return held_out_subjects()


def test_a_cohort_is_reproducible_and_never_reuses_a_population_id():
    c = Cohort(seed=3, size=5)
    assert c.ids() == ["C0000", "C0001", "C0002", "C0003", "C0004"] and all(map(is_cohort_id, c.ids()))
    assert c.subject("C0003").fingerprint() == Cohort(seed=3, size=5).subject("C0003").fingerprint()
    assert c.subject("C0003").fingerprint() != Cohort(seed=4, size=5).subject("C0003").fingerprint()
    assert not is_cohort_id("S0003") and c.subject("C0000").subject_id == "C0000"
    with pytest.raises(ValueError, match=r"unknown cohort subject id 'C0005': ids are C0000..C0004"):
        c.subject("C0005")
    with pytest.raises(ValueError, match=r"cohort size must be an integer in \[0, 10000\]"):
        Cohort(size=-1)
    with pytest.raises(ValueError, match="cohort seed must be a non-negative integer"):
        Cohort(seed=-2)


def test_the_held_out_splits_are_the_default_populations_val_and_test(held_out):
    pop = Population()
    assert [s.subject_id for s in held_out] == pop.split("val") + pop.split("test") and len(held_out) == 60


def test_a_cohort_is_separated_from_val_and_test_by_its_parameters(held_out):
    sep = separation(Cohort(seed=1, size=20).subjects(), held_out)
    assert sep.ok and not sep.identical and sep.min_distance > 100 * MIN_SEPARATION
    assert sep.closest[0].startswith("C") and sep.closest[1].startswith("S")
    assert "separated: 20 training anatomies vs 60 held-out ones; 0 identical" in sep.describe()


def test_a_held_out_anatomy_under_another_id_is_caught(held_out):
    """A bigger population of the same seed re-draws the default subjects under other splits:
    a training subject with a val subject's parameters is refused whatever its id."""
    twin = Subject("C0042", held_out[3].params)
    sep = separation([Cohort(seed=1, size=2).subject("C0000"), twin], held_out)
    assert not sep.ok and sep.identical == (("C0042", held_out[3].subject_id),) and sep.min_distance == 0.0
    with pytest.raises(ValueError, match="training anatomies overlap the held-out subjects: NOT separated"):
        check_separation([twin])
    bigger = Population(size=400)
    reused = [bigger.subject(sid) for sid in bigger.split("train") if sid in {s.subject_id for s in held_out}][:3]
    assert reused and separation(reused, held_out).identical
