"""Subject specs on the command line: files and folders of them wherever subjects are taken."""
import argparse
import json

import pytest

from ultrahit.anatomy import Population, Subject
from ultrahit.anatomy.specs import population_split, resolve_subject, resolve_subjects
from ultrahit.cli.main import main
from ultrahit.cli.scans import _trial_subjects


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def custom(subject_id: str, seed: int = 5) -> Subject:
    s = Subject.sample(seed)
    return Subject(subject_id, s.params, s.seed)


def test_a_subject_file_whose_id_starts_with_s_but_is_not_a_population_id_loads(tmp_path, capsys):
    path = custom("Smith-left-neck").save(tmp_path / "smith.json")
    assert resolve_subject(str(path)).subject_id == "Smith-left-neck"
    code, out, err = run(capsys, "subject", str(path))
    assert code == 0, err
    d = json.loads(out)
    assert d["subject_id"] == "Smith-left-neck" and "split" not in d
    # a file without the .json suffix is still a file
    other = tmp_path / "S9999"
    other.write_text(custom("S9999").to_json())
    assert resolve_subject(str(other)).subject_id == "S9999"


@pytest.mark.parametrize("text, message", [
    ("[1, 2, 3]", "must hold a JSON object"),
    ('"S0001"', "must hold a JSON object"),
    ("{not json", "is not valid JSON"),
    ('{"schema": "nope"}', "not a subject file"),
])
def test_a_bad_subject_file_is_a_clear_error(tmp_path, capsys, text, message):
    path = tmp_path / "bad.json"
    path.write_text(text)
    code, out, err = run(capsys, "subject", str(path))
    assert code == 2 and message in err and "Traceback" not in err
    code, out, err = run(capsys, "trials", "--subject", str(path))
    assert code == 2 and message in err


def test_saving_a_subject_onto_a_folder_is_a_clear_error_and_leaves_nothing(tmp_path, capsys):
    folder = tmp_path / "subjects"
    (folder / "kept.json").parent.mkdir()
    (folder / "kept.json").write_text("{}")
    code, out, err = run(capsys, "subject", "S0007", "--save", str(folder))
    assert code == 2 and "is a folder" in err and "S0007.json" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["kept.json", "subjects"]  # no stray .tmp


def test_an_edited_population_subject_belongs_to_no_split(tmp_path, capsys):
    pop = Population()
    s7 = pop.subject("S0007")
    assert population_split(s7, pop) == pop.split_of("S0007")
    d = s7.to_dict()
    d["params"]["cca_depth_mm"] = d["params"]["cca_depth_mm"] + 1.0
    path = tmp_path / "s7-edited.json"
    path.write_text(json.dumps(d))
    code, out, err = run(capsys, "subject", str(path))
    assert code == 0, err
    assert "split" not in json.loads(out) and "belongs to no split" in err
    code, out, err = run(capsys, "subject", "S0007")
    assert json.loads(out)["split"] == pop.split_of("S0007")


def test_trials_and_executor_take_subject_files_and_folders(tmp_path):
    folder = tmp_path / "cohort"
    for i, sid in enumerate(["Sam", "S0003", "zed"]):
        custom(sid, seed=i).save(folder / f"{i}-{sid}.json")
    (folder / "notes.txt").write_text("not a subject")
    pop = Population()
    args = argparse.Namespace(subject=[str(folder), "S0001", str(folder / "2-zed.json")], subjects=None,
                              split="test")
    assert [s.subject_id for s in _trial_subjects(args, pop)] == ["Sam", "S0003", "zed", "S0001", "zed"]
    args.subjects = 2
    assert [s.subject_id for s in _trial_subjects(args, pop)] == ["Sam", "S0003"]
    args.subject, args.subjects = None, 3
    assert [s.subject_id for s in _trial_subjects(args, pop)] == pop.split("test")[:3]
    with pytest.raises(ValueError, match="holds no subject .json files"):
        resolve_subjects(str(tmp_path / "cohort" / ".."))
    with pytest.raises(ValueError, match="is a folder; one subject is needed"):
        resolve_subject(str(folder))


def test_executor_runs_on_a_subject_file(tmp_path, capsys):
    """End to end: one real scan of the standard subject given as a file."""
    path = Subject.standard().save(tmp_path / "standard.json")
    code, out, err = run(capsys, "executor", "--subject", str(path))
    assert code == 0, err
    assert "1 given subjects" in out and "rule-based" in out
