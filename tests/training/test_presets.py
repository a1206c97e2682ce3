"""The nested training preset: the named presets keep their values, a run.json written with the
flat layout of earlier runs reads into the nested one, and fields added later read as the runs
saved before them were trained."""
import json

import pytest

from ultrahit.core.settings import values_before
from ultrahit.training.presets import FLAT_LAYOUT, PRESETS, TrainPreset, get_preset, nest_flat, read_preset
from ultrahit.training.recipes import policy_config

#: The "preset" of the shipped model's run.json (models/ultrahit-cpu/), written in the flat layout
#: before the E2E baseline's stop weight and shared encoder existed.
SHIPPED_FLAT = {
    "name": "cpu", "img_size": 48, "policy_encoder": "resnet_small", "stop_encoder": "resnet_small",
    "e2e_encoder": "resnet_small", "frozen_shared_encoder": True, "aux_weight": 1.0, "d_image": 128,
    "d_action_embed": 64, "d_action": 128, "n_layers": 4, "n_heads": 8, "mlp_ratio": 4, "dropout": 0.1,
    "seq_len": 5, "lengths": [1, 3, 5, 7], "policy_epochs": 15, "cnn_epochs": 8, "e2e_epochs": 6, "batch_size": 64,
    "lr": 0.0003, "cnn_lr": 0.001, "weight_decay": 0.001, "min_lr": 1e-06, "stop_imbalance": "auto",
    "augment": True, "device": "auto", "threads": 1,
}

#: The named presets as the flat TrainPreset defined them.
FLAT_PRESETS = {
    "paper": {"name": "paper", "img_size": 224, "policy_encoder": "deit_tiny", "stop_encoder": "resnet18",
              "e2e_encoder": "resnet18", "frozen_shared_encoder": False, "aux_weight": 0.0, "d_image": 256,
              "d_action_embed": 128, "d_action": 256, "n_layers": 4, "n_heads": 8, "mlp_ratio": 4, "dropout": 0.1,
              "seq_len": 5, "lengths": [1, 3, 5, 7], "policy_epochs": 10, "cnn_epochs": 10, "e2e_epochs": 10,
              "batch_size": 256, "lr": 0.0001, "cnn_lr": 0.0001, "weight_decay": 0.001, "min_lr": 1e-06,
              "stop_imbalance": "smoothing", "e2e_stop_weight": 1.0, "e2e_shared_encoder": False, "augment": False,
              "device": "auto", "threads": 2},
    "cpu": {**SHIPPED_FLAT, "e2e_epochs": 30, "e2e_stop_weight": 4.0, "e2e_shared_encoder": True},
    "tiny": {"name": "tiny", "img_size": 32, "policy_encoder": "resnet_small", "stop_encoder": "resnet_small",
             "e2e_encoder": "resnet_small", "frozen_shared_encoder": True, "aux_weight": 1.0, "d_image": 32,
             "d_action_embed": 16, "d_action": 32, "n_layers": 2, "n_heads": 4, "mlp_ratio": 2, "dropout": 0.1,
             "seq_len": 5, "lengths": [1, 5], "policy_epochs": 2, "cnn_epochs": 2, "e2e_epochs": 1, "batch_size": 32,
             "lr": 0.001, "cnn_lr": 0.001, "weight_decay": 0.001, "min_lr": 1e-06, "stop_imbalance": "auto",
             "e2e_stop_weight": 1.0, "e2e_shared_encoder": False, "augment": True, "device": "auto", "threads": 1},
}


@pytest.mark.parametrize("name", list(FLAT_PRESETS))
def test_the_named_presets_keep_every_value(name):
    assert read_preset(FLAT_PRESETS[name]) == PRESETS[name]
    flat = {**PRESETS[name].recipe(), "name": name, "device": PRESETS[name].device, "threads": PRESETS[name].threads}
    assert {k: json.loads(json.dumps(flat[path])) for k, path in FLAT_LAYOUT.items()} == FLAT_PRESETS[name]


def test_a_flat_run_json_preset_reads_into_the_nested_one():
    p = read_preset(SHIPPED_FLAT)
    assert p == get_preset("cpu", {"e2e.epochs": 6, "e2e.stop_weight": 1.0, "e2e.shared_encoder": False})
    assert (p.heads.encoder, p.heads.epochs, p.heads.shared_encoder) == ("resnet_small", 15, True)
    assert (p.stop.epochs, p.stop.imbalance, p.optimiser.cnn_lr, p.lengths) == (8, "auto", 1e-3, (1, 3, 5, 7))
    # fields added after the run was made read as it was trained: plain CE, its own encoder
    assert values_before(TrainPreset) == {"e2e.stop_weight": 1.0, "e2e.shared_encoder": False,
                                          "stop.init_encoder": None, "stop.freeze_encoder": False,
                                          "train_subjects": None, "stage_features": False, "seed": 0,
                                          "perceived_by": None}
    assert nest_flat(SHIPPED_FLAT)["architecture"]["d_image"] == 128
    assert read_preset(p.to_dict()) == p  # the nested layout run.json records now reads back the same
    assert read_preset(json.loads(json.dumps(p.to_dict()))) == p
    with pytest.raises(ValueError, match="unknown field.*dropout_rate"):
        read_preset({**SHIPPED_FLAT, "dropout_rate": 0.2})


def test_the_heads_architecture_is_the_presets_field_for_field():
    cfg = policy_config(PRESETS["tiny"], "gate", 1, 5)
    a = PRESETS["tiny"].architecture
    assert (cfg.d_image, cfg.d_action_embed, cfg.d_action, cfg.n_layers, cfg.n_heads, cfg.mlp_ratio, cfg.dropout) == (
        a.d_image, a.d_action_embed, a.d_action, a.n_layers, a.n_heads, a.mlp_ratio, a.dropout)
    assert cfg.encoder_ref == "../../stop/pretrained_model" and cfg.encoder.kind == "resnet_small"


def test_preset_checks_name_the_nested_field():
    with pytest.raises(ValueError, match="e2e.stop_weight must be positive"):
        get_preset("tiny", {"e2e.stop_weight": 0})
    with pytest.raises(ValueError, match="stop.imbalance must be one of none, weights"):
        get_preset("tiny", {"stop.imbalance": "magic"})
    with pytest.raises(ValueError, match="seed must be a non-negative integer, got -1"):
        get_preset("tiny", {"seed": -1})
    with pytest.raises(ValueError, match="unknown preset 'huge'; choose one of paper, cpu, state, tiny"):
        get_preset("huge")
