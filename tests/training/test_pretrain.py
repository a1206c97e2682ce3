"""``ultrahit pretrain``: the tiny preset end to end, resume after a kill, targets masked by stage,
and a Stop Model started from (and frozen at) the pre-trained encoder."""
import json
from dataclasses import asdict, replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from ultrahit.cli.main import main
from ultrahit.data.schema import EXPERT_STATE_NAMES
from ultrahit.models import EncoderConfig, StopConfig, StopModel, load_pretrained
from ultrahit.training import TrainingDataError, get_preset, train_run
from ultrahit.training.presets import StopRecipe, read_preset
from ultrahit.training.pretrain import (
    STATE_TARGETS,
    TARGET_NAMES,
    augment,
    get_pretrain_preset,
    load_data,
    pretrain,
    state_targets,
)
from ultrahit.training.recipes import encoder_source, load_encoder_weights

torch.set_num_threads(1)  # 1 thread: far faster on the shared, oversubscribed cores
QUIET = {"log": lambda s: None}
# The tiny train preset on the pre-trained encoder's kind, one window length, one epoch per model.
STOP = {"stop.encoder": "resnet_cifar", "stop.epochs": 1, "stop.imbalance": "none", "seq_len": 1, "lengths": [1],
        "heads.epochs": 1}


@pytest.fixture(scope="module")
def pre(state_data, tmp_path_factory):
    """One uninterrupted ``pretrain --preset tiny`` on the 256 px dataset with the expert's state."""
    out = tmp_path_factory.mktemp("pretrain") / "enc"
    pretrain([state_data], get_pretrain_preset("tiny"), out, **QUIET)
    return out


def _latest_weights(out):
    ts = out / "training_state"
    return load_file(str(ts / json.loads((ts / "latest.json").read_text())["epoch_dir"] / "model.safetensors"))


def test_tiny_end_to_end_writes_model_metrics_card_and_curves(pre, state_data):
    pm = pre / "pretrained_model"
    assert {p.name for p in pm.iterdir()} == {"config.json", "model.safetensors", "train_config.json"}
    cfg = json.loads((pm / "config.json").read_text())
    assert cfg["type"] == "encoder_pretrain" and cfg["encoder"] == {"kind": "resnet_cifar", "img_size": 32}
    assert tuple(cfg["target_names"]) == TARGET_NAMES
    rows = [json.loads(x) for x in (pre / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2]
    assert all("val_state_r2" in r and "val_r2.s1_lateral" in r and "val_sign.s1_lateral" in r for r in rows)
    rec = json.loads((pre / "pretrain.json").read_text())
    from ultrahit.training import dataset_fingerprint
    assert rec["datasets"][0]["fingerprint"] == dataset_fingerprint(state_data)
    card = (pre / "README.md").read_text()
    for must in ("command:", "commit:", dataset_fingerprint(state_data), "wall time", "| state `s1_lateral` |",
                 "sign accuracy", "stop.init_encoder=", "stop.encoder=estimated_state", "curves.png"):
        assert must in card, must
    assert (pre / "curves.png").stat().st_size > 1000
    model = load_pretrained(pm)
    x = torch.rand(3, 1, 32, 32)
    assert model(x).shape == (3, len(TARGET_NAMES))


def test_state_targets_count_on_their_stage_only_and_never_where_the_state_is_nan():
    col = {n: i for i, n in enumerate(EXPERT_STATE_NAMES)}
    raw = np.ones((2, len(EXPERT_STATE_NAMES)), np.float32)
    raw[0, col["s2_score_up"]] = raw[0, col["s2_score_down"]] = np.nan  # stage 1: no focus scores
    raw[1, col["s2_dx_mm"]] = np.nan
    vals, mask = state_targets(raw, np.array([1, 2]))
    j = {n: i for i, n in enumerate(STATE_TARGETS)}
    assert np.isfinite(vals).all()
    assert mask[0, j["force"]] and mask[1, j["force"]] and mask[0, j["stage_steps"]]
    assert mask[0, j["s1_lateral"]] and not mask[1, j["s1_lateral"]]
    assert not mask[0, j["s2_dy"]] and mask[1, j["s2_dy"]] and mask[1, j["s2_focus_up"]]
    assert not mask[1, j["s2_dx"]]  # NaN raw value: left out, though state_features stores it as 0
    assert "s2_focus_known" not in STATE_TARGETS


def test_augmentation_is_seeded_bounded_and_changes_the_frames():
    cfg = get_pretrain_preset("tiny")
    x = torch.rand(4, 1, 32, 32)
    torch.manual_seed(3)
    a = augment(x, cfg)
    torch.manual_seed(3)
    assert torch.equal(a, augment(x, cfg))
    assert a.min() >= 0 and a.max() <= 1 and not torch.allclose(a, x)


def test_a_killed_pretraining_resumes_to_the_uninterrupted_weights(pre, state_data, tmp_path):
    class Kill(Exception):
        pass

    def kill(epoch, step):
        if epoch == 1 and step == 0:
            raise Kill

    cfg = get_pretrain_preset("tiny")
    with pytest.raises(Kill):
        pretrain([state_data], cfg, tmp_path / "a", on_step=kill, **QUIET)
    with pytest.raises(Exception, match="--resume"):
        pretrain([state_data], cfg, tmp_path / "a", **QUIET)
    with pytest.raises(ValueError, match=r"other settings: lr \(saved 0\.001, now 0\.01\)"):
        pretrain([state_data], get_pretrain_preset("tiny", {"lr": 1e-2}), tmp_path / "a", resume=True, **QUIET)
    pretrain([state_data], cfg, tmp_path / "a", resume=True, **QUIET)
    wa, wb = _latest_weights(tmp_path / "a"), _latest_weights(pre)
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wb)
    rows = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2]


def test_a_stop_model_starts_from_the_pretrained_encoder_and_a_frozen_one_stays_exact(pre, state_data, tmp_path):
    enc = load_pretrained(pre / "pretrained_model").encoder.state_dict()
    torch.manual_seed(0)
    stop = StopModel(StopConfig(EncoderConfig("resnet_cifar", 32)))
    load_encoder_weights(stop.encoder, pre)
    assert all(torch.equal(stop.encoder.state_dict()[k], v) for k, v in enc.items())
    preset = get_preset("tiny", {**STOP, "stop.init_encoder": str(pre), "stop.freeze_encoder": True})
    run = tmp_path / "run"
    train_run(state_data, preset, run, "stop", **QUIET)
    trained = load_pretrained(run / "stop" / "pretrained_model").encoder.state_dict()
    assert all(torch.equal(trained[k], v) for k, v in enc.items())  # batch-norm statistics included
    tc = json.loads((run / "stop" / "pretrained_model" / "train_config.json").read_text())
    assert tc["init_encoder"] == str(pre) and tc["encoder_frozen"] is True
    train_run(state_data, preset, run, "gate", **QUIET)  # the shared cached features, unchanged downstream
    assert (run / "gate_s2_T1" / "pretrained_model" / "config.json").is_file()
    assert "ultrahit pretrain" in (run / "README.md").read_text()
    # a run folder names its Stop Model's encoder, so another run can start from it
    assert encoder_source(run, EncoderConfig("resnet_cifar", 32)) == run / "stop" / "pretrained_model"


def test_an_estimated_state_run_reads_the_pretrained_heads_estimates_and_serves_the_image_policy(pre, state_data,
                                                                                                   tmp_path):
    from ultrahit.models.encoders import BINARY_ESTIMATES, ESTIMATE_NAMES
    from ultrahit.policies.learned.policy import UltraHiTPolicy
    src = load_pretrained(pre / "pretrained_model")
    preset = get_preset("tiny", {**STOP, "stop.encoder": "estimated_state", "stop.init_encoder": str(pre),
                                 "stop.freeze_encoder": True})
    run = tmp_path / "run"
    for model in ("stop", "gate", "corrector"):
        train_run(state_data, preset, run, model, **QUIET)
    stop = load_pretrained(run / "stop" / "pretrained_model")
    x = torch.rand(4, 1, 32, 32)
    with torch.no_grad():
        est, raw = stop.encoder.eval()(x), src.eval()(x)
    # The features are the pre-trained head's estimates, 0/1 targets as probabilities.
    binary = torch.tensor([n in BINARY_ESTIMATES for n in ESTIMATE_NAMES])
    assert est.shape == (4, len(ESTIMATE_NAMES))
    assert torch.allclose(est[:, ~binary], raw[:, ~binary], atol=1e-5)
    assert torch.allclose(est[:, binary], torch.sigmoid(raw[:, binary]), atol=1e-5)
    # The runtime image policy runs it: the image is all it reads.
    policy = UltraHiTPolicy(run=run)
    rng = np.random.default_rng(0)
    d = policy.act({"image": rng.integers(0, 255, (256, 256), dtype=np.uint8)})
    assert 0.0 <= d.extras["stop_prob"] <= 1.0
    with pytest.raises(ValueError, match="estimated_state reads a pre-trained encoder"):
        StopRecipe(encoder="estimated_state")
    with pytest.raises(ValueError, match="an estimated_state encoder reads a resnet_cifar pre-trained at 48 px"):
        encoder_source(pre, EncoderConfig("estimated_state", 48))


def test_another_kind_or_size_and_data_without_the_expert_state_are_clear_errors(pre, learn_data, tmp_path, capsys):
    small = get_preset("tiny", {**STOP, "stop.encoder": "resnet_small", "stop.init_encoder": str(pre)})
    with pytest.raises(ValueError, match=r"holds a resnet_cifar encoder at 32 px; this Stop Model needs resnet_small"):
        train_run(learn_data, small, tmp_path / "r", "stop", **QUIET)
    assert not (tmp_path / "r").exists()  # refused before the data loads
    assert main(["train", "--data", str(learn_data), "--preset", "tiny", "--out", str(tmp_path / "r2"), "--model",
                 "stop", "--set", "stop.encoder=resnet_cifar", "--set", "img_size=48",
                 "--set", f"stop.init_encoder={pre}"]) == 2
    err = capsys.readouterr().err
    assert "resnet_cifar at 48 px" in err and err.count("\n") == 1
    with pytest.raises(TrainingDataError, match="has no label.expert_state"):
        pretrain([learn_data], get_pretrain_preset("tiny"), tmp_path / "p", **QUIET)
    with pytest.raises(ValueError, match="stop.freeze_encoder needs stop.init_encoder"):
        StopRecipe(freeze_encoder=True)


def test_runs_saved_before_the_init_fields_load_with_a_fresh_encoder():
    saved = asdict(get_preset("tiny"))
    for k in ("init_encoder", "freeze_encoder"):
        del saved["stop"][k]
    p = read_preset(saved)
    assert p.stop.init_encoder is None and p.stop.freeze_encoder is False


def test_command_line_pretrains_and_resumes_with_the_recorded_settings(state_data, tmp_path, capsys):
    out = tmp_path / "enc"
    assert main(["pretrain", "--data", str(state_data), "--preset", "tiny", "--out", str(out),
                 "--set", "epochs=1"]) == 0
    assert json.loads((out / "pretrain.json").read_text())["config"]["epochs"] == 1
    assert main(["pretrain", "--out", str(out), "--resume"]) == 0  # data and settings from pretrain.json
    capsys.readouterr()
    assert main(["pretrain", "--out", str(out), "--resume", "--set", "lr=0.5"]) == 2
    err = capsys.readouterr().err
    assert "lr (saved 0.001, now 0.5)" in err and err.count("\n") == 1
    assert main(["pretrain", "--out", str(tmp_path / "x"), "--preset", "nope", "--data", str(state_data)]) == 2
    assert "choose one of cpu, tiny" in capsys.readouterr().err


def test_a_pretraining_can_start_from_an_earlier_one_and_refuses_another_kind(pre, state_data, tmp_path):
    src = load_pretrained(pre / "pretrained_model")
    cfg = get_pretrain_preset("tiny")
    first_step = {}

    def record(step: int, total: int) -> None:
        first_step.setdefault("seen", step)

    out = pretrain([state_data], replace(cfg, epochs=1, init=str(pre), lr=1e-12, min_lr=1e-12), tmp_path / "more",
                   on_step=record, **QUIET)
    assert out["config"]["init"] == str(pre) and first_step
    cont = load_pretrained(tmp_path / "more" / "pretrained_model")
    # A vanishing learning rate: the continued weights are the earlier ones, not fresh weights
    # (batch-norm statistics still follow the data).
    mine = dict(cont.named_parameters())
    for k, v in src.named_parameters():
        assert torch.allclose(mine[k], v, atol=1e-6), k
    with pytest.raises(ValueError, match="init: .* holds no pre-trained model"):
        pretrain([state_data], replace(cfg, init=str(tmp_path)), tmp_path / "bad", **QUIET)
    with pytest.raises(ValueError, match="init: .*another configuration .*img_size"):
        pretrain([state_data], replace(cfg, init=str(pre), img_size=48), tmp_path / "bad2", **QUIET)


def test_frames_are_tagged_with_their_subjects_ica_variant_and_can_be_drawn_more_often():
    from ultrahit.anatomy import Population, Subject
    from ultrahit.training.pretrain import _variants
    pop = Population()
    kinked = next(s for s in pop.split("train") if pop.subject(s).params.ica_variant == "kink")
    eps = [{"subject_id": kinked, "subject_json": pop.subject(kinked).to_json(indent=None)},
           {"subject_id": "standard", "subject_json": Subject.standard().to_json(indent=None)},
           {"subject_id": "old", "subject_json": "{}"}]
    assert _variants(eps) == {kinked: "kink", "standard": "none", "old": "unknown"}
    assert "variant_weight" not in get_pretrain_preset("cpu").recipe()  # older folders resume unchanged
    assert get_pretrain_preset("cpu", {"variant_weight": 2.0}).recipe()["variant_weight"] == 2.0
    with pytest.raises(ValueError, match="variant_weight must be in"):
        get_pretrain_preset("cpu", {"variant_weight": 0.0})


def test_validation_reports_the_state_r2_of_each_variants_frames(pre):
    rows = [json.loads(x) for x in (pre / "metrics.jsonl").read_text().splitlines()]
    assert "val_state_r2.unknown" in rows[-1]  # the synthetic subjects record no parameters


def test_a_variant_weighted_pretraining_runs_and_records_its_weight(state_data, tmp_path):
    out = tmp_path / "w"
    pretrain([state_data], get_pretrain_preset("tiny", {"epochs": 1, "variant_weight": 3.0}), out, **QUIET)
    rec = json.loads((out / "pretrain.json").read_text())
    assert rec["recipe"]["variant_weight"] == 3.0 and (out / "pretrained_model" / "model.safetensors").is_file()


def _data(subjects, split):
    from ultrahit.training.pretrain import NS, PretrainData
    n = len(subjects)
    return PretrainData(frames=np.arange(n, dtype=np.uint8)[:, None, None].repeat(4, 1).repeat(4, 2),
                        split=np.array(split), stage=np.ones(n, np.int64), state=np.zeros((n, NS), np.float32),
                        state_mask=np.ones((n, NS), bool), view_scores=np.zeros((n, 2), np.float32),
                        success=np.full(n, np.nan, np.float32), datasets=[],
                        variant=np.array(["none"] * n, dtype=object), subject=np.array(subjects, dtype=object))


def test_train_subjects_keeps_nested_anatomies_across_datasets_and_every_val_frame():
    subjects = [f"C{i:04d}" for i in range(10) for _ in range(3)] + ["S0140"] * 2
    split = ["train"] * 30 + ["val"] * 2
    small, large = _data(subjects, split), _data(subjects, split)
    kept3, kept7 = small.keep_train_subjects(3), large.keep_train_subjects(7)
    assert len(kept3) == 3 and set(kept3) <= set(kept7)  # a curve's points grow by adding anatomies
    assert sorted(set(small.subject[small.split == "train"].tolist())) == kept3
    assert (small.split == "train").sum() == 9 and (small.split == "val").sum() == 2
    assert len(small.frames) == len(small.state) == len(small.variant) == 11  # every field follows
    with pytest.raises(TrainingDataError, match="together has 10 training anatomies"):
        _data(subjects, split).keep_train_subjects(11)
    assert "train_subjects" not in get_pretrain_preset("cpu").recipe()  # older folders resume unchanged
    with pytest.raises(ValueError, match="train_subjects must be a positive integer"):
        get_pretrain_preset("cpu", {"train_subjects": 0})


def test_a_pretraining_on_fewer_anatomies_trains_on_fewer_frames(state_data, tmp_path):
    lines = []
    out = tmp_path / "few"
    pretrain([state_data], get_pretrain_preset("tiny", {"epochs": 1, "train_subjects": 1}), out, log=lines.append)
    assert any("train_subjects 1: the train frames of 1 anatomies" in s for s in lines)
    rec = json.loads((out / "pretrain.json").read_text())
    assert rec["recipe"]["train_subjects"] == 1
    every = [int(s.split()[1]) for s in lines if s.startswith("pretrain: ") and " train / " in s]
    assert every and every[0] < sum(r["train_frames"] for r in rec["datasets"])


def test_a_subset_of_anatomies_decodes_only_its_frames_and_loads_what_the_full_decode_keeps(state_data):
    full = load_data([state_data, state_data], 16)
    full.keep_train_subjects(1)
    sub = load_data([state_data, state_data], 16, train_subjects=1)
    sub.keep_train_subjects(1)
    for f in ("frames", "split", "subject", "state", "state_mask", "view_scores", "stage", "dataset"):
        np.testing.assert_array_equal(getattr(sub, f), getattr(full, f), err_msg=f)
    assert sub.frames.any(axis=(1, 2)).all()  # every frame kept was decoded, none left black


def test_dataset_shares_give_each_dataset_its_part_of_an_epoch_whatever_its_size():
    from ultrahit.training.pretrain import _share_weights
    dataset = np.array([0] * 90 + [1] * 10)
    variant = np.where(np.arange(100) % 2 == 0, 2.0, 1.0)  # the variant weighting stays within a dataset
    w = _share_weights(dataset, (1.0, 1.0), variant, lambda s: None)
    assert np.isclose(w[dataset == 0].sum(), w[dataset == 1].sum())
    assert np.isclose(w[0] / w[1], 2.0)
    with pytest.raises(ValueError, match="2 entries for 3 datasets"):
        _share_weights(np.array([0, 1, 2]), (1.0, 1.0), None, lambda s: None)
    with pytest.raises(ValueError, match="dataset_shares must be >= 0"):
        get_pretrain_preset("cpu", {"dataset_shares": [-1, 2]})
    assert not {"dataset_shares", "epoch_frames"} & set(get_pretrain_preset("cpu").recipe())


def test_an_epoch_can_be_shorter_than_the_train_frames(state_data, tmp_path):
    steps = []
    cfg = get_pretrain_preset("tiny", {"epochs": 1, "epoch_frames": 32, "dataset_shares": [3, 1]})
    pretrain([state_data, state_data], cfg, tmp_path / "short", on_step=lambda e, b: steps.append(b), **QUIET)
    assert len(steps) == 2  # 32 frames at the tiny preset's batch of 16
