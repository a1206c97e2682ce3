"""What a command will write is checked before it works: a folder, a wrong format or an existing
results file is a one-line error (exit 2) before any scan runs, and nothing saved is replaced."""
import pytest

from server.config import ConsoleConfig
from ultrahit.cli.main import main
from ultrahit.evaluation.table1.run import parse_methods


def _err(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err


def test_trials_never_replace_saved_results_and_refuse_a_folder(tmp_path, capsys):
    saved = tmp_path / "results.json"
    saved.write_text("[1]")
    base = ["trials", "--policy", "rule-based", "--subject", "standard"]
    assert main(base + ["--save", str(saved)]) == 2
    assert "already exists" in _err(capsys) and saved.read_text() == "[1]"
    assert main(base + ["--save", str(tmp_path)]) == 2
    assert "is a folder" in _err(capsys)
    assert main(base + ["--save", ""]) == 2
    assert "--save is empty" in _err(capsys)


def test_scan_report_must_be_a_png_file(tmp_path, capsys):
    assert main(["scan", "--out", str(tmp_path / "report.txt")]) == 2
    assert "must be a .png file" in _err(capsys)
    assert main(["scan", "--out", str(tmp_path)]) == 2
    assert "is a folder" in _err(capsys)
    assert not (tmp_path / "report.txt").exists()


def test_table1_refuses_a_run_folder_for_a_policy_that_takes_none(tmp_path):
    with pytest.raises(ValueError, match="takes no run folder"):
        parse_methods([f"expert={tmp_path}"])
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        parse_methods([f"ultrahit={tmp_path / 'file'}"])


def test_console_refuses_a_file_as_its_dataset_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("keep me")
    for root in (tmp_path / "notes.txt", tmp_path / "notes.txt" / "console"):
        with pytest.raises(ValueError, match="is a file"):
            ConsoleConfig(dataset_root=root)
    assert (tmp_path / "notes.txt").read_text() == "keep me"
    ConsoleConfig(dataset_root=tmp_path / "new" / "console")  # a missing folder is created later


def test_subject_save_never_replaces_a_file_and_refuses_an_empty_path(tmp_path, capsys):
    edited = tmp_path / "mine.json"
    edited.write_text('{"edited": true}')
    assert main(["subject", "S0007", "--save", str(edited)]) == 2
    capsys.readouterr()
    assert edited.read_text() == '{"edited": true}'
    assert main(["subject", "S0007", "--save", ""]) == 2
    assert "--save is empty" in capsys.readouterr().err
    assert main(["subject", "S0007", "--save", str(tmp_path / "new.json")]) == 0
    assert (tmp_path / "new.json").is_file()


def test_population_seed_and_size_are_checked(capsys):
    assert main(["population", "--population-seed", "-1"]) == 2
    assert "population seed must be a non-negative integer" in capsys.readouterr().err
    assert main(["subject", "S0001", "--population-size", "100000"]) == 2
    assert "population size must be an integer in [3, 10000]" in capsys.readouterr().err


def test_help_states_the_defaults_and_the_version_is_printed(capsys):
    with pytest.raises(SystemExit):
        main(["scan", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for said in ("(default: rule-based)", "(default: standard)", "(default: outputs/scan.png)", "(default: good)"):
        assert said in text
    with pytest.raises(SystemExit):
        main(["--version"])
    assert capsys.readouterr().out.startswith("ultrahit ")
