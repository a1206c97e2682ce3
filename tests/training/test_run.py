"""``ultrahit train``: end to end on a tiny dataset, resume after a kill, subject splits, and the
one-line errors for bad input."""
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from training_helpers import synthetic_dataset

from ultrahit.cli.main import main
from ultrahit.training import FrameTable, TrainingDataError, get_preset, train_run
from ultrahit.training.presets import FLAT_LAYOUT
from ultrahit.training.recipes import model_dirs

torch.set_num_threads(1)  # 1 thread: far faster on the shared, oversubscribed cores
FAST = {"lengths": (1, 2), "heads.epochs": 2, "stop.epochs": 2, "e2e.epochs": 1}


@pytest.fixture
def data(learn_data):
    return learn_data


def test_train_tiny_end_to_end_writes_checkpoints_card_and_curves(tiny_run):
    preset = get_preset("tiny")
    for names in model_dirs(preset).values():
        for n in names:
            pm = tiny_run / n / "pretrained_model"
            assert {p.name for p in pm.iterdir()} == {"config.json", "model.safetensors", "train_config.json"}, n
            assert (tiny_run / n / "training_state" / "latest.json").is_file()
            rows = [json.loads(x) for x in (tiny_run / n / "metrics.jsonl").read_text().splitlines()]
            assert rows[-1]["peak_rss_mb"] > 0 and "val_f1" in rows[-1]
    card = (tiny_run / "README.md").read_text()
    for must in ("command:", "commit:", "fingerprint", "wall time", "Deviations", "Stop-label imbalance"):
        assert must in card
    assert (tiny_run / "curves.png").stat().st_size > 1000
    assert json.loads((tiny_run / "stop" / "imbalance.json").read_text())["chosen"]


def test_no_subject_in_two_splits(data):
    subjects = FrameTable.load(data, 32).subjects_by_split()
    assert set(subjects) == {"train", "val"}
    assert not subjects["train"] & subjects["val"]


def test_a_run_killed_mid_epoch_resumes_to_the_same_weights(data, tmp_path):
    preset = get_preset("tiny", FAST)

    class Kill(Exception):
        pass

    def kill(epoch, step):
        if epoch == 1 and step == 0:
            raise Kill

    with pytest.raises(Kill):
        train_run(data, preset, tmp_path / "a", "stop", on_step=kill, log=lambda s: None)
    # The run's card waits for a finished model; the epoch finished before the kill is readable.
    assert not (tmp_path / "a" / "run.json").exists()
    latest = list((tmp_path / "a" / "stop").rglob("latest.json"))
    assert latest
    for p in latest:
        assert load_file(str(p.parent / json.loads(p.read_text())["epoch_dir"] / "model.safetensors"))
    with pytest.raises(Exception, match="--resume"):
        train_run(data, preset, tmp_path / "a", "stop", log=lambda s: None)
    train_run(data, preset, tmp_path / "a", "stop", resume=True, log=lambda s: None)
    train_run(data, preset, tmp_path / "b", "stop", log=lambda s: None)
    wa = load_file(str(tmp_path / "a" / "stop" / "training_state" / "epoch-0001" / "model.safetensors"))
    wb = load_file(str(tmp_path / "b" / "stop" / "training_state" / "epoch-0001" / "model.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wb)
    rows = [json.loads(x) for x in (tmp_path / "a" / "stop" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2]  # the killed epoch was redone once, not logged twice


def test_bad_input_gives_one_line_errors(data, tmp_path, capsys):
    no_gate = synthetic_dataset(tmp_path / "nogate", size=32, episodes={"train": 1}, frames_per_stage=3,
                                drop=("label.gate",))
    assert main(["train", "--data", str(no_gate), "--preset", "tiny", "--out", str(tmp_path / "r1")]) == 2
    assert "lacks the feature(s) label.gate" in capsys.readouterr().err
    assert not (tmp_path / "r1").exists()  # a refused dataset leaves no empty run folder behind
    small = synthetic_dataset(tmp_path / "small", size=16, episodes={"train": 1}, frames_per_stage=3)
    with pytest.raises(TrainingDataError, match="16x16x1 images"):
        FrameTable.load(small, 32)
    with pytest.raises(TrainingDataError, match="trained on 64x64"):
        FrameTable.load(data, 32, expected_source_size=(64, 64))
    only_train = synthetic_dataset(tmp_path / "only", size=32, episodes={"train": 1}, frames_per_stage=3)
    assert main(["train", "--data", str(only_train), "--preset", "tiny", "--out", str(tmp_path / "r2"),
                 "--model", "stop"]) == 2
    err = capsys.readouterr().err
    assert "no frames in split 'val'" in err and err.count("\n") == 1


def test_resume_with_another_model_config_is_refused(data, tmp_path, capsys):
    preset = get_preset("tiny", FAST)
    train_run(data, preset, tmp_path / "r", "stop", log=lambda s: None)
    other = get_preset("tiny", {**FAST, "architecture.dropout": 0.3})
    with pytest.raises(ValueError, match=r"another preset .*architecture\.dropout \(saved 0\.1, now 0\.3\)"):
        train_run(data, other, tmp_path / "r", "stop", resume=True, log=lambda s: None)
    (tmp_path / "r" / "run.json").unlink()  # even without the run summary, the checkpoint is checked
    with pytest.raises(ValueError, match="another stop_model configuration"):
        train_run(data, other, tmp_path / "r", "stop", resume=True, log=lambda s: None)


def test_policy_epochs_is_part_of_the_run_and_a_mismatch_names_the_field(data, tmp_path, capsys):
    """A large DAgger aggregate is trained with fewer head epochs (--policy-epochs); the second
    call of one run must repeat it, and the refusal says which setting differs."""
    out = tmp_path / "r"
    common = ["train", "--data", str(data), "--preset", "tiny", "--out", str(out), "--lengths", "1"]
    assert main(common + ["--model", "stop", "--policy-epochs", "1"]) == 0
    assert main(common + ["--model", "gate"]) == 2
    err = capsys.readouterr().err
    assert "heads.epochs (saved 1, now 2)" in err and err.count("\n") == 1
    assert main(common + ["--model", "gate", "--policy-epochs", "1"]) == 0
    rows = [json.loads(x) for x in (out / "gate_s1_T1" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1]
    assert json.loads((out / "run.json").read_text())["preset"]["heads"]["epochs"] == 1
    # training ran with float32 subnormals flushed (weight-decayed weights would otherwise make
    # every CPU step several times slower)
    assert (torch.tensor([1e-40]) * 1.0).item() == 0.0
    assert main(common + ["--model", "gate", "--policy-epochs", "0"]) == 2
    assert "heads.epochs must be a positive integer" in capsys.readouterr().err


@pytest.mark.parametrize("threads", [1, 3])
def test_frame_table_resizes_while_decoding_to_the_same_frames(data, threads):
    """FrameTable.load streams the PNGs group by group (a large DAgger aggregate never sits in
    memory at full size); the frames must equal decoding everything first, then resizing."""
    from ultrahit.data.frame_cache import iter_decoded, load_frames
    from ultrahit.models.frames import resize_levels
    table = FrameTable.load(data, 32, decode_threads=threads)
    raw = load_frames(table.reader, "observation.images.ultrasound", "memory", None, 1)
    want = resize_levels(raw[..., 0], 32)[:, 0].astype(np.uint8)
    assert np.array_equal(table.frames, want)
    starts, n = [], 0
    for start, arr in iter_decoded(table.reader, "observation.images.ultrasound", threads):
        starts.append(start)
        assert np.array_equal(arr, raw[start:start + len(arr)])
        n += len(arr)
    assert starts == sorted(starts) and n == len(raw)
    # Only the episodes asked for are decoded; the others' frames stay black.
    first = table.reader.all_episode_rows[0]
    part = FrameTable.load(data, 32, decode_threads=threads,
                           decode_episode=lambda r: r["episode_index"] == first["episode_index"])
    lo, hi = first["dataset_from_index"], first["dataset_to_index"]
    assert np.array_equal(part.frames[lo:hi], want[lo:hi])
    assert not part.frames[hi:].any() and not part.frames[:lo].any()
    with pytest.raises(ValueError, match="one flag per saved frame"):
        next(iter_decoded(table.reader, "observation.images.ultrasound", threads, np.ones(3, bool)))


def test_e2e_stop_weight_raises_the_stop_class_and_is_part_of_the_run(data, tmp_path, capsys):
    """The E2E baseline's stop class is ~2 % of frames: its CE weight (--e2e-stop-weight) must
    reach the loss, be recorded with the run, and a run saved before the field existed resumes
    as trained with plain CE (weight 1)."""
    from ultrahit.models import E2E_STOP_CLASS, E2EConfig, E2EModel
    from ultrahit.models.encoders import EncoderConfig
    torch.manual_seed(0)
    m = E2EModel(E2EConfig(EncoderConfig("resnet_small", 32)))
    logits, d = torch.randn(6, 13), torch.zeros(6, 6)
    y = torch.tensor([E2E_STOP_CLASS, 0, 1, 2, 3, 4])
    plain, weighted = m.loss(logits, d, y, d), m.loss(logits, d, y, d, stop_weight=10.0)
    per = torch.nn.functional.cross_entropy(logits, y, reduction="none")
    assert torch.isclose(weighted, (10 * per[0] + per[1:].sum()) / 15)  # a weighted mean, not a sum
    assert torch.isclose(plain, per.mean())
    out = tmp_path / "r"
    common = ["train", "--data", str(data), "--preset", "tiny", "--out", str(out), "--model", "e2e"]
    assert main(common + ["--e2e-stop-weight", "6"]) == 0
    assert json.loads((out / "run.json").read_text())["preset"]["e2e"]["stop_weight"] == 6.0
    assert json.loads((out / "e2e" / "pretrained_model" / "train_config.json").read_text())["stop_weight"] == 6.0
    assert main(common + ["--resume"]) == 2
    assert "e2e.stop_weight (saved 6.0, now 1.0)" in capsys.readouterr().err
    run = json.loads((out / "run.json").read_text())
    # a run made before the field existed, when run.json recorded the preset flat
    recipe = {**get_preset("tiny").recipe(), "name": "tiny", "device": "auto", "threads": 1}
    run["preset"] = {k: recipe[path] for k, path in FLAT_LAYOUT.items() if k != "e2e_stop_weight"}
    (out / "run.json").write_text(json.dumps(run))
    assert main(common + ["--resume"]) == 0  # a saved run without the field counts as weight 1
    assert main(common + ["--e2e-stop-weight", "0"]) == 2
    assert "e2e.stop_weight must be positive" in capsys.readouterr().err
    # an E2E of an older cpu run (6 epochs, own encoder, plain CE) can still be continued
    assert main(common + ["--resume", "--e2e-epochs", "2"]) == 2
    assert "e2e.epochs (saved 1, now 2)" in capsys.readouterr().err
    assert main(common + ["--e2e-epochs", "0"]) == 2
    assert "e2e.epochs must be a positive integer" in capsys.readouterr().err


def test_a_finished_model_or_another_dataset_is_never_trained_over(data, tmp_path, capsys):
    """A shipped or DAgger run keeps its weights but no training state; training into it, or
    into a run made from other data, is refused before anything is written."""
    preset = get_preset("tiny", FAST)
    out = tmp_path / "r"
    train_run(data, preset, out, "stop", log=lambda s: None)
    weights = (out / "stop" / "pretrained_model" / "model.safetensors").read_bytes()
    card = (out / "run.json").read_bytes()
    other = synthetic_dataset(tmp_path / "other", size=32, episodes={"train": 2, "val": 1}, frames_per_stage=3,
                              seed=5)
    assert main(["train", "--data", str(other), "--preset", "tiny", "--out", str(out), "--model", "stop",
                 "--lengths", "1,2"]) == 2
    err = capsys.readouterr().err
    assert "is another dataset" in err and "use another --out" in err and err.count("\n") == 1
    import shutil
    shutil.rmtree(out / "stop" / "training_state")  # as in a shipped model folder
    with pytest.raises(ValueError, match="already holds a trained model"):
        train_run(data, preset, out, "stop", resume=True, log=lambda s: None)
    assert (out / "stop" / "pretrained_model" / "model.safetensors").read_bytes() == weights
    assert (out / "run.json").read_bytes() == card


@pytest.mark.parametrize("args, message", [
    (["--device", "foo"], "unknown device 'foo'"),
    (["--epochs-scale", "0"], "--epochs-scale must be a positive number"),
    (["--lengths", "0,5"], "lengths (window lengths T) must be integers of at least 1"),
])
def test_bad_training_options_are_one_line_errors(data, tmp_path, capsys, args, message):
    assert main(["train", "--data", str(data), "--preset", "tiny", "--out", str(tmp_path / "r"), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "r").exists()


def test_the_run_card_reads_a_dagger_rounds_model_metrics(tiny_run, tmp_path):
    """A DAgger round's run.json lists each model's metrics directly (not under "best"); a card
    written for such a folder (e.g. after training a missing model into it) must not fail."""
    import shutil

    from ultrahit.training.report import write_card
    run = tmp_path / "round"
    shutil.copytree(tiny_run, run)
    s = json.loads((run / "run.json").read_text())
    name = next(iter(s["models"]))
    s["models"][name] = dict(s["models"][name]["best"])  # the DAgger shape
    card = write_card(run, s).read_text()
    assert f"| {name} |" in card


def test_a_run_folder_continues_with_the_preset_and_dataset_its_run_json_records(data, tmp_path, capsys):
    """``ultrahit train --out RUN`` on an existing run folder takes the preset and the dataset its
    run.json records (as LeRobot resumes from train_config.json): no option needs repeating, one
    that agrees with the record is accepted and one that contradicts it is refused."""
    out = tmp_path / "r"
    assert main(["train", "--data", str(data), "--preset", "tiny", "--out", str(out), "--model", "stop",
                 "--lengths", "1", "--policy-epochs", "1", "--set", "optimiser.min_lr=1e-5"]) == 0
    assert main(["train", "--out", str(out), "--model", "gate"]) == 0
    saved = json.loads((out / "run.json").read_text())["preset"]
    assert saved["heads"]["epochs"] == 1 and saved["lengths"] == [1, 5] and saved["optimiser"]["min_lr"] == 1e-5
    rows = [json.loads(x) for x in (out / "gate_s1_T1" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1]
    assert main(["train", "--out", str(out), "--model", "gate", "--resume", "--policy-epochs", "1"]) == 0
    capsys.readouterr()
    assert main(["train", "--out", str(out), "--model", "gate", "--resume", "--set", "heads.epochs=3"]) == 2
    err = capsys.readouterr().err
    assert "heads.epochs (saved 1, now 3)" in err and err.count("\n") == 1
    assert main(["train", "--out", str(out), "--model", "gate", "--preset", "cpu"]) == 2
    assert "was trained with another preset (tiny)" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "new"), "--preset", "tiny"]) == 2
    assert "--data is required" in capsys.readouterr().err and not (tmp_path / "new").exists()
    assert main(["train", "--out", str(out), "--set", "heads.epochs=many"]) == 2
    assert "--set heads.epochs: expected an integer, got 'many'" in capsys.readouterr().err


def test_train_subjects_trains_on_a_nested_seeded_part_of_the_training_anatomies(data, tmp_path):
    table = FrameTable.load(data, 32)
    all_train = sorted(table.subjects_by_split()["train"])
    val_before = int((table.split == "val").sum())
    one = FrameTable.load(data, 32).keep_train_subjects(1)
    two = table.keep_train_subjects(2)
    assert len(one) == 1 and len(two) == 2 and set(one) <= set(two) <= set(all_train)
    assert table.subjects_by_split()["train"] == set(two) and int((table.split == "val").sum()) == val_before
    with pytest.raises(TrainingDataError, match=f"has {len(all_train)} training anatomies"):
        FrameTable.load(data, 32).keep_train_subjects(len(all_train) + 1)
    out = tmp_path / "sub"
    assert main(["train", "--data", str(data), "--preset", "tiny", "--out", str(out), "--model", "stop",
                 "--set", "train_subjects=1"]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["preset"]["train_subjects"] == 1 and run["subjects"]["train"] == one


def test_the_seed_makes_a_twin_run_and_the_same_seed_the_same_weights(data, tmp_path):
    """A run's seed is part of its recipe: the same seed retrains the same weights, another one a
    twin of the same recipe with other weights."""
    def stop_weights(out, seed):
        assert main(["train", "--data", str(data), "--preset", "tiny", "--out", str(out), "--model", "stop",
                     "--set", "stop.epochs=1", "--set", f"seed={seed}"]) == 0
        assert json.loads((out / "run.json").read_text())["preset"]["seed"] == seed
        return load_file(str(out / "stop" / "pretrained_model" / "model.safetensors"))

    a, b, c = stop_weights(tmp_path / "a", 0), stop_weights(tmp_path / "b", 0), stop_weights(tmp_path / "c", 3)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)
