"""``scripts/motion_sign_probe.py``: single-frame and frame-pair sign probes on held-out anatomies."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from ultrahit.models.resnets import SmallResNet

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "motion_sign_probe.py"
_spec = importlib.util.spec_from_file_location("motion_sign_probe", SCRIPT)
probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(probe)


def test_previous_frames_stay_in_the_episode_and_stage():
    episode = np.array([0, 0, 0, 0, 1, 1])
    stage = np.array([1, 1, 2, 2, 1, 1])
    action = np.array([3, 5, 7, 12, 2, 4])
    prev, between = probe.previous_frames(episode, stage, action)
    assert prev.tolist() == [0, 0, 2, 2, 4, 4]  # a stage's and an episode's first frame is its own previous
    assert between.tolist() == [probe.NO_ACTION, 3, probe.NO_ACTION, 7, probe.NO_ACTION, 2]


def test_held_out_anatomies_are_half_of_those_with_rollouts_whatever_the_order():
    subject = np.array([f"S{i:04d}" for i in range(40)] * 2)
    rollout = np.r_[np.zeros(40, bool), np.ones(40, bool)]
    rollout[40 + 30:] = False  # S0030..S0039 were never rolled out
    held = probe.held_out(subject, rollout)
    ids = set(subject[held].tolist())
    assert ids and ids < {f"S{i:04d}" for i in range(30)}  # only rolled-out anatomies, not all of them
    assert all(held[subject == s].all() for s in ids)  # every frame of a held-out anatomy
    perm = np.random.default_rng(0).permutation(len(subject))
    assert set(subject[perm][probe.held_out(subject[perm], rollout[perm])].tolist()) == ids


def test_the_pair_probe_starts_as_the_single_frame_encoder():
    torch.manual_seed(0)
    net = SmallResNet("cifar").eval()
    single = probe.SignProbe(SmallResNet("cifar").eval(), "single", 2)
    single.encoder.load_state_dict(net.state_dict())
    pair = probe.SignProbe(SmallResNet("cifar").eval(), "pair", 2)
    state = {k: v for k, v in net.state_dict().items() if k != "conv1.weight"}
    pair.encoder.load_state_dict(state, strict=False)
    with torch.no_grad():
        pair.encoder.conv1.weight[:, :1] = net.conv1.weight
    pair.head.load_state_dict(single.head.state_dict())
    frames = np.random.default_rng(1).integers(0, 255, (4, 32, 32), dtype=np.uint8)
    idx = np.arange(4)
    prev, action = np.array([0, 0, 1, 2]), np.array([12, 3, 5, 1])
    with torch.no_grad():
        a = single(probe.inputs(frames, idx, prev, action, "single"))
        b = pair(probe.inputs(frames, idx, prev, action, "pair"))
    torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="mode must be one of"):
        probe.SignProbe(SmallResNet("cifar"), "triple", 2)


def test_a_probe_learns_a_sign_the_previous_frame_shows(tmp_path):
    # The sign is only in how the frame changed, brighter than the previous frame or darker: a
    # frame's own brightness, the previous frame's level (drawn over a wide range) +- 40, says
    # little about it.
    rng = np.random.default_rng(0)
    n = 256
    level = rng.integers(40, 216, n)
    base = (level[:, None, None] + rng.integers(-8, 9, (n, 16, 16))).astype(np.int16)
    frames = np.empty((2 * n, 16, 16), np.uint8)
    frames[0::2] = base
    sign = rng.choice([-1, 1], n)
    frames[1::2] = np.clip(base + 40 * sign[:, None, None], 0, 255)
    prev = np.arange(2 * n)
    prev[1::2] -= 1
    action = np.zeros(2 * n, np.int64)
    target = np.zeros((2 * n, 1), np.float32)
    target[1::2, 0] = 2.0 * sign
    odd = np.arange(1, 2 * n, 2)
    train, test = odd[: 3 * n // 4], odd[3 * n // 4:]
    res = {m: probe.run_probe(frames, target, prev, action, train, test, SmallResNet("cifar"), m, 10,
                              log=lambda s: None)
           for m in probe.MODES}
    single, pair = res["single"][-1][0], res["pair"][-1][0]
    assert pair < 0.2 and pair < single - 0.1
    png = probe.plot({"features": ["s2_dx"], "modes": {m: [{"s2_dx": r[-1][0]}] for m, r in res.items()},
                      "test_frames": len(test), "held_out_anatomies": 1}, tmp_path / "p.png")
    assert png.stat().st_size > 1000
