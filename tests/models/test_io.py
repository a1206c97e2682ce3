"""Checkpoints: LeRobot-style folders, identical logits after a round trip, clear mismatch errors;
the Stop Model and E2E baseline heads."""
import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from ultrahit.models import (
    CausalTransformerPolicy,
    CheckpointError,
    E2EConfig,
    E2EModel,
    EncoderConfig,
    PolicyConfig,
    StopConfig,
    StopModel,
    load_pretrained,
    save_pretrained,
)
from ultrahit.models.io import INT8_SCALE, dequantize, quantize_int8

torch.set_num_threads(1)  # 1 thread: far faster on the shared, oversubscribed cores
ENC = EncoderConfig("resnet_small", 32)


def test_round_trip_gives_identical_logits_and_shared_encoder_is_not_duplicated(tmp_path):
    torch.manual_seed(0)
    stop = StopModel(StopConfig(ENC, aux_dims=14)).eval()
    save_pretrained(stop, tmp_path / "stop" / "pretrained_model", {"preset": "t"})
    pol = CausalTransformerPolicy(PolicyConfig(encoder=ENC, d_image=32, d_action_embed=16, d_action=32, n_layers=1,
                                               n_heads=4, encoder_ref="../../stop/pretrained_model"))
    pol.encoder.load_state_dict(stop.encoder.state_dict())
    pol.eval()
    d = save_pretrained(pol, tmp_path / "gate" / "pretrained_model")
    assert sorted(p.name for p in d.iterdir()) == ["config.json", "model.safetensors", "train_config.json"]
    assert not any(k.startswith("encoder.") for k in load_file(str(d / "model.safetensors")))
    assert json.loads((d / "config.json").read_text())["type"] == "causal_transformer_policy"
    x, h, st = torch.rand(2, 5, 1, 32, 32), torch.randint(0, 13, (2, 4)), torch.tensor([1, 2])
    back = load_pretrained(d)
    assert torch.equal(back(x, h), pol(x, h))
    s2 = load_pretrained(tmp_path / "stop" / "pretrained_model", expected_type="stop_model")
    assert torch.equal(s2(x[:, 0], st), stop(x[:, 0], st))


def test_int8_stored_weights_load_as_the_same_fp32_module_within_rounding(tmp_path):
    torch.manual_seed(0)
    pol = CausalTransformerPolicy(PolicyConfig(encoder=ENC, d_image=64, d_action_embed=32, d_action=64, n_layers=2,
                                               n_heads=4)).eval()
    d = save_pretrained(pol, tmp_path / "gate" / "pretrained_model")
    state = load_file(str(d / "model.safetensors"))
    q = quantize_int8(state)
    big = [k for k, v in state.items() if v.dim() >= 2 and v.numel() >= 4096]
    assert big and all(q[k].dtype == torch.int8 and k + INT8_SCALE in q for k in big)
    assert all(torch.equal(q[k], v) for k, v in state.items() if k not in big)  # biases, norms untouched
    save_file(q, str(d / "model.safetensors"))
    back = load_pretrained(d)
    assert all(p.dtype == torch.float32 for p in back.parameters())
    for k in big:  # per-row symmetric int8: error at most half a step of the row's scale
        w, wq = state[k], back.state_dict()[k]
        step = w.abs().reshape(w.shape[0], -1).amax(1) / 127
        assert ((w - wq).abs().reshape(w.shape[0], -1).amax(1) <= step / 2 + 1e-7).all()
    x, h = torch.rand(3, 5, 1, 32, 32), torch.randint(0, 13, (3, 4))
    assert torch.allclose(back(x, h), pol(x, h), atol=0.05)
    assert dequantize(state).keys() == state.keys()  # a plain state comes back as it was


def test_wrong_type_or_config_is_a_clear_error(tmp_path):
    e2e = E2EModel(E2EConfig(ENC))
    save_pretrained(e2e, tmp_path / "m")
    with pytest.raises(CheckpointError, match="holds a e2e_single_frame, not a stop_model"):
        load_pretrained(tmp_path / "m", expected_type="stop_model")
    with pytest.raises(CheckpointError, match="another configuration .*distance_weight"):
        load_pretrained(tmp_path / "m", expected_config=E2EConfig(ENC, distance_weight=0.5))
    with pytest.raises(CheckpointError, match="config.json is missing"):
        load_pretrained(tmp_path / "nothing")


def test_stop_model_is_stage_conditioned_and_e2e_masks_distances():
    torch.manual_seed(0)
    stop = StopModel(StopConfig(ENC)).eval()
    f = torch.rand(3, 128)
    both = stop.head(f).reshape(3, 2, 2)
    out = stop(f, torch.tensor([1, 2, 2]))
    assert torch.equal(out[0], both[0, 0]) and torch.equal(out[1], both[1, 1])
    e2e = E2EModel(E2EConfig(ENC)).eval()
    logits, d = e2e(torch.rand(2, 1, 32, 32), torch.tensor([1, 2]))
    assert logits.shape == (2, 13) and d.shape == (2, 6)
    y = torch.tensor([0, 12])
    nan = torch.full((2, 6), float("nan"))
    ce = torch.nn.functional.cross_entropy(logits, y)
    assert torch.allclose(e2e.loss(logits, d, y, nan), ce)  # no supervised distance: CE only
    far = torch.zeros(2, 6)
    assert torch.allclose(e2e.loss(logits, d, y, far), ce + 0.1 * (d ** 2).mean())
    with pytest.raises(ValueError, match="ResNet"):
        StopConfig(EncoderConfig("deit_tiny", 32))
