"""The learned runtime policies (``ultrahit``, ``ultrahit-single``, ``e2e-single``) on a model
trained here by ``ultrahit train --preset tiny``: closed-loop scans with ``info=None``, the
feature cache against re-encoding, windows padded exactly as in training, and the one-line
errors of bad run folders."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from ultrahit.anatomy import Subject
from ultrahit.cli.main import main
from ultrahit.data.frame_cache import load_frames
from ultrahit.env import EnvConfig, ScanEnv
from ultrahit.evaluation.trials import policy_kwargs_for
from ultrahit.policies import available_policies, make_policy
from ultrahit.policies.learned.history import preprocess
from ultrahit.policies.learned.policy import E2ESinglePolicy, UltraHiTPolicy, UltraHiTSinglePolicy
from ultrahit.policies.learned.run import DEFAULT_RUN_ENV, RunFolderError, default_run_dir
from ultrahit.policies.registry import LEARNED_POLICIES
from ultrahit.rollout.scan import run_scan
from ultrahit.training import FrameTable
from ultrahit.training.data import windows

LEARNED = ("ultrahit", "ultrahit-single", "e2e-single")


@pytest.fixture(scope="module")
def data(sim_data):
    return sim_data


@pytest.fixture(scope="module")
def run(sim_run):
    return sim_run


@pytest.fixture(scope="module")
def short_env():
    """A real scan environment whose scans time out after 20 s (30 decisions)."""
    return ScanEnv(EnvConfig(max_scan_time_s=20.0))


class Trap:
    """Raises on any use: proves a policy never reads what it is handed."""

    def __getattribute__(self, name):
        raise AssertionError(f"the policy read info.{name}")

    def __getitem__(self, key):
        raise AssertionError(f"the policy read info[{key!r}]")


# ----------------------------------------------------------------------------- closed loop

@pytest.mark.parametrize("name", LEARNED)
def test_learned_policy_completes_a_scan_on_the_standard_subject_without_info(name, run, short_env):
    policy = make_policy(name, run=run)
    assert policy.privileged is False  # so run_scan hands it info=None
    res = run_scan(short_env, policy, Subject.standard(), "good", None, seed=0)
    assert res.policy == name and res.steps >= 1
    assert res.failure is None or isinstance(res.failure, str)


@pytest.mark.skipif(not (default_run_dir() / "run.json").is_file(), reason="no shipped model in models/")
@pytest.mark.parametrize("name", LEARNED)
def test_every_learned_policy_loads_the_shipped_model_and_completes_a_scan(name, short_env):
    policy = make_policy(name)  # run=None: the shipped models/ultrahit-cpu/
    res = run_scan(short_env, policy, Subject.standard(), "good", None, seed=0)
    assert res.policy == name and res.steps >= 1


@pytest.mark.parametrize("cls", [UltraHiTPolicy, UltraHiTSinglePolicy, E2ESinglePolicy])
def test_learned_policies_never_read_info_and_need_only_the_image(cls, run):
    policy = cls(run=run)
    policy.reset({"subject_id": "S", "seed": 0, "anatomy": Trap(), "scoring": Trap()})  # nor the anatomy
    rng = np.random.default_rng(1)
    for _ in range(8):
        d = policy.act({"image": rng.integers(0, 255, (256, 256), dtype=np.uint8)}, Trap())
        assert d.action in {"stop", *(a for a in ("forward", "back", "right", "left", "down", "up", "roll+", "roll-",
                                                   "pitch+", "pitch-", "yaw+", "yaw-"))}
        for key in ("stage", "stop_prob", "gate_prob", "corrector_top", "infer_ms", "T"):
            assert key in d.extras
        assert 0.0 <= d.extras["stop_prob"] <= 1.0


def test_the_policy_tracks_the_stage_from_its_own_stops(run):
    # stops at once: stage 1, stage 2, done
    policy = UltraHiTPolicy(run=run, stop_threshold=1e-9, stop_threshold_s2=1e-9)
    img = np.zeros((256, 256), np.uint8)
    assert [policy.act({"image": img}).extras["stage"] for _ in range(3)] == [1, 2, 2]
    assert policy.finished and len(policy.history) == 0
    policy.reset({"stage": 2})
    assert policy.stage == 2


@pytest.mark.parametrize("cls", [UltraHiTPolicy, E2ESinglePolicy])
def test_the_force_guard_presses_or_eases_from_the_ft_sensor_before_the_learned_heads(cls, run):
    img = np.zeros((256, 256), np.uint8)
    policy = cls(run=run, stop_threshold=1e-9) if cls is UltraHiTPolicy else cls(run=run)
    ft = lambda fz: np.array([0, 0, fz, 0, 0, 0], np.float32)  # noqa: E731  (sensor z out of the patient)
    d = policy.act({"image": img, "force_torque": ft(-9.0)})
    assert (d.action, d.note, d.gate, d.extras["force_guard"]) == ("up", "force guard", 1, True)
    assert policy.act({"image": img, "force_torque": ft(-0.5)}).action == "down"
    assert policy.stage == 1 and len(policy.history) == 2  # the guarded frames stay in the history
    if cls is UltraHiTPolicy:
        assert policy.act({"image": img, "force_torque": ft(-4.0)}).action == "stop"  # in band: the models decide
        off = cls(run=run, stop_threshold=1e-9, force_band_n=None)  # the paper's image-only policy
        assert off.act({"image": img, "force_torque": ft(-9.0)}).action == "stop"
    with pytest.raises(ValueError, match="force_band_n"):
        cls(run=run, force_band_n=(5.0, 2.0))


def test_near_the_band_edge_a_learned_press_or_ease_is_vetoed_for_the_next_choice(run, monkeypatch):
    """At 6.2 N (less than one step below the 6.5 N top) a corrector that wants to press gets
    its next choice instead; at 2.3 N an ease is vetoed the same way; at 4 N both pass."""
    from ultrahit.core.actions import get_action
    policy = UltraHiTPolicy(run=run, stop_threshold=1.0, gate_threshold=1e-9)
    img = np.zeros((256, 256), np.uint8)

    def wants(first, second):
        def logits(task, reencode=False):
            out = torch.zeros(1, 2 if task == "gate" else 12)
            if task == "corrector":
                out[0, get_action(first).index], out[0, get_action(second).index] = 5.0, 4.0
            return out
        monkeypatch.setattr(policy, "head_logits", logits)

    for fz, first, second in ((-6.2, "down", "left"), (-2.3, "up", "roll+")):
        wants(first, second)
        d = policy.act({"image": img, "force_torque": np.array([0, 0, fz, 0, 0, 0], np.float32)})
        assert d.action == second and "vetoed by force" in d.note
        d = policy.act({"image": img, "force_torque": np.array([0, 0, -4.0, 0, 0, 0], np.float32)})
        assert d.action == first


def test_reversal_margin_holds_the_direction_unless_the_reversal_clearly_wins(run, monkeypatch):
    """With ``reversal_margin`` a corrector that wants to undo the last motion (Back after
    Forward) by less than the margin repeats that motion; by more, it reverses; off (the
    default) it is the plain argmax; an override of the executed action counts as the last."""
    from ultrahit.core.actions import get_action
    img = np.zeros((256, 256), np.uint8)
    band = {"force_torque": np.array([0, 0, -4.0, 0, 0, 0], np.float32)}

    def policy_wanting(margin, probs):
        policy = UltraHiTPolicy(run=run, stop_threshold=1.0, gate_threshold=1e-9, reversal_margin=margin)

        def logits(task, reencode=False):
            if task == "gate":
                return torch.zeros(1, 2)
            p = torch.full((1, 12), 1e-6)
            for name, q in probs().items():
                p[0, get_action(name).index] = q
            return p.log()
        monkeypatch.setattr(policy, "head_logits", logits)
        return policy

    wanted = {"forward": 0.9, "back": 0.05}
    p = policy_wanting(0.2, lambda: wanted)
    assert p.act({"image": img, **band}).action == "forward"
    wanted = {"back": 0.5, "forward": 0.45}
    d = p.act({"image": img, **band})
    assert d.action == "forward" and "reversal margin" in d.note
    wanted = {"back": 0.7, "forward": 0.25}
    assert p.act({"image": img, **band}).action == "back"
    p.override_last("forward")  # the executed action, not the policy's, is what a reversal undoes
    wanted = {"back": 0.5, "forward": 0.45}
    assert p.act({"image": img, **band}).action == "forward"
    off = policy_wanting(None, lambda: wanted)
    wanted = {"forward": 0.9, "back": 0.05}
    off.act({"image": img, **band})
    wanted = {"back": 0.5, "forward": 0.45}
    assert off.act({"image": img, **band}).action == "back"
    with pytest.raises(ValueError, match="reversal_margin"):
        UltraHiTPolicy(run=run, reversal_margin=1.5)


def test_loop_escape_takes_the_routine_path_when_the_corrector_dithers_on_one_axis(run, monkeypatch):
    """A corrector alternating Pitch+/Pitch- (a tilt it cannot tell the sign of) is overruled:
    after LOOP_WINDOW dithering motions its choices on that axis become the routine action for
    ``loop_escape_steps`` decisions, other corrections still pass, and then it is heard again.
    Off (``None``, the paper) it dithers until the end."""
    from ultrahit.core.actions import get_action
    from ultrahit.policies.learned.config import LOOP_WINDOW
    img = np.zeros((256, 256), np.uint8)
    band = {"force_torque": np.array([0, 0, -4.0, 0, 0, 0], np.float32)}

    def dithering(steps):
        policy = UltraHiTPolicy(run=run, stop_threshold=1.0, gate_threshold=1e-9, loop_escape_steps=steps)
        want = {"next": "pitch+"}

        def logits(task, reencode=False):
            out = torch.zeros(1, 2 if task == "gate" else 12)
            if task == "corrector":
                out[0, get_action(want["next"]).index] = 5.0
            return out
        monkeypatch.setattr(policy, "head_logits", logits)
        return policy, want

    policy, want = dithering(3)
    taken = []
    for i in range(LOOP_WINDOW):
        want["next"] = "pitch+" if i % 2 == 0 else "pitch-"
        taken.append(policy.act({"image": img, **band}).action)
    assert taken == ["pitch+", "pitch-"] * (LOOP_WINDOW // 2)
    d = policy.act({"image": img, **band})
    assert d.action == "forward" and "loop escape" in d.note and d.extras["loop_escape"]
    want["next"] = "left"
    assert policy.act({"image": img, **band}).action == "left"  # another axis is not suppressed
    want["next"] = "pitch-"
    assert policy.act({"image": img, **band}).action == "forward"
    assert policy.act({"image": img, **band}).action == "pitch-"  # 3 decisions later: heard again
    off, want = dithering(None)
    for i in range(3 * LOOP_WINDOW):
        want["next"] = "pitch+" if i % 2 == 0 else "pitch-"
        assert off.act({"image": img, **band}).action == want["next"]
    with pytest.raises(ValueError, match="loop_escape_steps"):
        UltraHiTPolicy(run=run, loop_escape_steps=0)


# ----------------------------------------------------------------------------- cache

def test_cached_features_give_the_logits_of_re_encoding_the_window(run):
    policy = UltraHiTPolicy(run=run, evaluate_all=True, stop_threshold=1.0)
    m = policy.models
    assert m.seq_len == 5 and len(m.encoders) == 1  # the tiny preset shares the Stop Model's encoder
    rng = np.random.default_rng(2)
    n = 12
    for _ in range(n):
        d = policy.act({"image": rng.integers(0, 255, (256, 256), dtype=np.uint8)})
        for task in ("gate", "corrector"):
            cached, full = policy.head_logits(task), policy.head_logits(task, reencode=True)
            np.testing.assert_allclose(cached, full, rtol=1e-5, atol=1e-5)
        assert d.extras["gate_prob"] is not None and d.extras["corrector_top"] is not None
    # every frame encoded once in total, for the Stop Model, gate and corrector together
    assert policy.history.encoded_frames == {"stop": n}


def test_windows_are_padded_as_in_training(data, run):
    """Frame by frame through each episode: the runtime window's action history and features
    equal the training windows (training.data.windows) of the same steps."""
    policy = UltraHiTPolicy(run=run)
    m, h = policy.models, policy.history
    key = m.encoder_keys["gate_s1_T5"]
    enc = m.encoders[key][0]
    table = FrameTable.load(data, 32)
    raw = load_frames(table.reader, "observation.images.ultrasound", "memory", None, 1)
    np.testing.assert_array_equal(np.rint(preprocess(raw[5], 32)[0, 0] * 255).astype(np.uint8),
                                  table.frames[5])
    for stage in (1, 2):
        ws = windows(table, "train", stage, 5)
        row_of = {int(s): i for i, s in enumerate(ws.step)}
        episode = table.reader.column("episode_index")
        for ep in np.unique(episode[ws.step])[:2]:
            h.reset()
            for idx in np.flatnonzero((episode == ep) & (table.stage == stage)):
                h.push(raw[idx])
                i = row_of[int(idx)]
                np.testing.assert_array_equal(h.action_history()[0], ws.action_history[i])
                with torch.inference_mode():
                    want = enc(table.tensor(ws.window[i]))[None].numpy()
                np.testing.assert_allclose(h.features(key), want, rtol=1e-5, atol=1e-5)
                a = int(table.action[idx])
                h.set_action(a if a >= 0 else None)


# ----------------------------------------------------------------------------- errors

def test_registry_lists_the_learned_policies_without_importing_torch():
    assert set(LEARNED) <= set(available_policies())
    for name, cls in zip(LEARNED, (UltraHiTPolicy, UltraHiTSinglePolicy, E2ESinglePolicy)):
        assert cls.name == name and LEARNED_POLICIES[name] == cls.description
    code = "import sys, ultrahit.policies as p; p.available_policies(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_a_missing_run_folder_is_a_clear_error(tmp_path, monkeypatch):
    with pytest.raises(RunFolderError, match="does not exist"):
        UltraHiTPolicy(run=tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunFolderError, match="not a run folder: it holds no trained models"):
        E2ESinglePolicy(run=tmp_path / "empty")
    monkeypatch.setenv(DEFAULT_RUN_ENV, str(tmp_path / "no-default"))
    assert default_run_dir() == tmp_path / "no-default"
    with pytest.raises(RunFolderError, match="ultrahit train"):
        make_policy("ultrahit")


def test_an_incomplete_or_mismatched_run_folder_is_a_clear_error(run, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(run, bad)
    shutil.rmtree(bad / "gate_s2_T5")
    with pytest.raises(RunFolderError, match=r"lacks the model gate_s2_T5/pretrained_model \(it has: .*"
                                             r"gate_s1_T5, .*stop\).*--model gate --lengths 5`"):
        UltraHiTPolicy(run=bad)
    UltraHiTSinglePolicy(run=bad)  # T = 1 models are all there
    shutil.rmtree(bad / "corrector_s1_T1" / "pretrained_model")
    shutil.copytree(run / "stop" / "pretrained_model", bad / "corrector_s1_T1" / "pretrained_model")
    with pytest.raises(RunFolderError, match="holds a stop_model, not a causal_transformer_policy"):
        UltraHiTSinglePolicy(run=bad)
    with pytest.raises(RunFolderError, match="lacks the model e2e"):
        shutil.rmtree(bad / "e2e")
        E2ESinglePolicy(run=bad)
    with pytest.raises(ValueError, match="T = 1 variant"):
        UltraHiTSinglePolicy(run=run, seq_len=5)


def test_a_run_recommends_its_stage2_stop_rule_and_a_bad_recommendation_is_a_clear_error(run, tmp_path):
    """``run.json`` ``runtime.stop_consecutive_s2`` (written by ``ultrahit stop-refit``) is the
    policy's default; the config's value wins; a value out of range names the file and the range."""
    rec = tmp_path / "rec"
    shutil.copytree(run, rec)
    meta = json.loads((rec / "run.json").read_text())
    (rec / "run.json").write_text(json.dumps({**meta, "runtime": {"stop_consecutive_s2": 3}}))
    assert UltraHiTPolicy(run=rec).stop_consecutive_s2 == 3
    assert UltraHiTPolicy(run=rec, stop_consecutive_s2=2).stop_consecutive_s2 == 2
    assert UltraHiTPolicy(run=run).stop_consecutive_s2 == 1  # no recommendation: the paper's single-frame stop
    (rec / "run.json").write_text(json.dumps({**meta, "runtime": {"stop_consecutive_s2": 0}}))
    with pytest.raises(RunFolderError, match=r"run.json: runtime stop_consecutive_s2 must be an integer in 1..10"):
        UltraHiTPolicy(run=rec)


def test_an_image_of_another_size_than_the_run_was_trained_on_is_a_clear_error(run):
    policy = UltraHiTPolicy(run=run)
    with pytest.raises(RunFolderError, match=r"trained on 256x256 images, this observation is 128x128"):
        policy.act({"image": np.zeros((128, 128), np.uint8)})
    with pytest.raises(ValueError, match=r"obs\['image'\]"):
        policy.act({"image": None})


def test_cli_bad_run_folder_is_exit_2_with_one_line(tmp_path, capsys):
    assert main(["scan", "--policy", "ultrahit", "--run", str(tmp_path / "nope"),
                 "--out", str(tmp_path / "s.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "does not exist" in err
    assert main(["trials", "--policy", "rule-based", "--run", str(tmp_path), "--subject", "standard"]) == 2
    assert "learned policies" in capsys.readouterr().err


def test_run_folder_reaches_only_the_learned_policies():
    assert policy_kwargs_for(["rule-based", "ultrahit"], "runs/x") == {"rule-based": {}, "ultrahit": {"run": "runs/x"}}
    assert policy_kwargs_for(["expert"], None) == {"expert": {}}


def test_bf16_weights_decide_with_nearly_the_same_probabilities(run):
    full = UltraHiTPolicy(run=run, evaluate_all=True, stop_threshold=1.0)
    half = UltraHiTPolicy(run=run, evaluate_all=True, stop_threshold=1.0, precision="bf16")
    assert half.models.stop.head.weight.dtype == torch.bfloat16
    rng = np.random.default_rng(3)
    for _ in range(4):
        img = rng.integers(0, 255, (256, 256), dtype=np.uint8)
        a, b = full.act({"image": img}).extras, half.act({"image": img}).extras
        assert abs(a["gate_prob"] - b["gate_prob"]) < 0.05 and abs(a["stop_prob"] - b["stop_prob"]) < 0.05
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        UltraHiTPolicy(run=run, precision="fp16", device="cpu")


def test_stage_two_stops_at_its_own_threshold(run, monkeypatch):
    """``stop_threshold_s2`` (0.3 by default) applies in stage 2 only; ``None`` falls back to
    ``stop_threshold``; out-of-range values are refused."""
    from ultrahit.policies.learned.config import STOP_THRESHOLD_S2
    img = np.zeros((256, 256), np.uint8)
    band = {"force_torque": np.array([0, 0, -4.0, 0, 0, 0], np.float32)}
    for s2, want in ((STOP_THRESHOLD_S2, ["yaw+", "stop"]), (None, ["yaw+", "yaw+"])):
        policy = UltraHiTPolicy(run=run, stop_threshold=0.5, stop_threshold_s2=s2, gate_threshold=1.0)
        monkeypatch.setattr(policy, "stop_prob", lambda: 0.4)
        assert policy.act({"image": img, **band}).action == "forward"  # stage 1: 0.4 < 0.5
        policy.override_last("stop")
        assert policy.stage == 2 and policy.stop_threshold() == (s2 or 0.5)
        monkeypatch.setattr(policy, "stop_prob", lambda: 0.25)
        got = [policy.act({"image": img, **band}).action]
        monkeypatch.setattr(policy, "stop_prob", lambda: 0.4)
        got.append(policy.act({"image": img, **band}).action)
        assert got == want
    with pytest.raises(ValueError, match="stop_threshold_s2"):
        UltraHiTPolicy(run=run, stop_threshold_s2=0.0)


def test_stage_two_can_require_its_stop_on_consecutive_decisions(run, monkeypatch):
    """``stop_consecutive_s2 = 2``: one decision at the threshold is not a stop, two in a row
    are; a force-guard decision in between neither counts nor breaks the run; stage 1 is unchanged."""
    img = np.zeros((256, 256), np.uint8)
    band = {"force_torque": np.array([0, 0, -4.0, 0, 0, 0], np.float32)}
    light = {"force_torque": np.array([0, 0, -0.5, 0, 0, 0], np.float32)}  # below the band: the guard presses
    policy = UltraHiTPolicy(run=run, stop_threshold_s2=0.3, stop_consecutive_s2=2, gate_threshold=1.0)
    monkeypatch.setattr(policy, "stop_prob", lambda: 0.6)
    assert policy.act({"image": img, **band}).action == "stop"  # stage 1 stops on one decision
    seq = []
    for p, obs in ((0.4, band), (0.1, band), (0.4, band), (0.4, light), (0.4, band)):
        monkeypatch.setattr(policy, "stop_prob", lambda p=p: p)
        seq.append(policy.act({"image": img, **obs}).action)
    assert seq == ["yaw+", "yaw+", "yaw+", "down", "stop"]
    with pytest.raises(ValueError, match="stop_consecutive_s2"):
        UltraHiTPolicy(run=run, stop_consecutive_s2=0)
