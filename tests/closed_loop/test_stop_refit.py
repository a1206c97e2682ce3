"""``ultrahit stop-refit`` and its stage-2 traces: the replay of a stop rule gives exactly the
closed-loop outcome, the chosen rule is the replay's best, and the refit run folder changes the
Stop Model's stage-2 logits only."""
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from ultrahit.anatomy import Population
from ultrahit.cli.main import main
from ultrahit.closed_loop.stop_refit import StopRefitConfig, run_stop_refit
from ultrahit.closed_loop.stop_replay import (
    StopTrace,
    TraceJob,
    _NoStage2Stop,
    choose_rule,
    first_stop,
    record_trace,
    replay,
    trace_jobs,
)
from ultrahit.env import EnvConfig, ScanEnv
from ultrahit.models import StopModel, load_pretrained
from ultrahit.policies.learned.policy import UltraHiTPolicy
from ultrahit.policies.learned.run import default_run_dir
from ultrahit.rollout.scan import run_scan

SHIPPED = default_run_dir()
needs_shipped = pytest.mark.skipif(not (SHIPPED / "run.json").is_file(), reason="no shipped model in models/")


def _trace(reached, guard=None, probs=None):
    n = len(reached)
    return StopTrace(TraceJob("j", "S", "good", "still", 0), np.zeros((n, 2), np.float32),
                     np.asarray(probs if probs is not None else np.zeros(n), np.float32), np.asarray(reached, bool),
                     np.zeros(n, np.float32), np.asarray(guard if guard is not None else np.zeros(n), bool), "timeout")


def test_first_stop_waits_for_the_required_decisions_in_a_row():
    p = np.array([0.1, 0.5, 0.2, 0.6, 0.7, 0.9])
    assert first_stop(p, 0.5) == 1
    assert first_stop(p, 0.5, consecutive=2) == 4  # 0.5 at 1 is broken by 0.2
    assert first_stop(p, 0.5, consecutive=4) is None
    assert first_stop(np.zeros(0), 0.5) is None


def test_replay_counts_success_timeouts_and_wrong_stops_and_skips_force_guard_decisions():
    good = _trace([0, 0, 1, 1])
    wrong = _trace([0, 0, 0, 1])
    never = _trace([0, 1, 0, 0])
    probs = [np.array([0.1, 0.2, 0.8, 0.9]), np.array([0.1, 0.9, 0.1, 0.9]), np.zeros(4)]
    r = replay([good, wrong, never], probs, 0.5)
    assert (r.n, r.final_ica, r.wrong, r.never, r.reachable) == (3, 1, 1, 1, 3)
    # A force-guard decision is never a stop: the policy does not ask the Stop Model there.
    guarded = _trace([0, 0, 1, 1], guard=[0, 1, 0, 0])
    assert replay([guarded], [np.array([0.1, 0.9, 0.8, 0.8])], 0.5).final_ica == 1


def test_choose_rule_takes_the_best_replay_and_the_middle_of_its_tied_thresholds():
    t = _trace([0, 0, 0, 1, 1])
    p = np.array([0.2, 0.3, 0.1, 0.6, 0.7])  # any threshold in (0.3, 0.7] stops on a passing view
    thr, k, res = choose_rule([t], [p], consecutive=(1, 2))
    assert res.final_ica == 1 and k == 1  # two in a row would also win: the shorter wait is kept
    assert 0.3 < thr <= 0.7 and abs(thr - 0.5) < 0.02


def test_trace_jobs_are_the_val_checks_scans_or_cycle_the_conditions():
    val = trace_jobs("val", ["A", "B"])
    assert [(j.start, j.motion, j.seed) for j in val[:3]] == [("good", "still", 7919), ("good", "still", 7920),
                                                              ("good", "moderate", 7919)]
    train = trace_jobs("train", ["A", "B"], per_subject=2)
    assert len({(j.start, j.motion) for j in train}) == 4
    assert train == trace_jobs("train", ["A", "B"], per_subject=2)  # deterministic


@needs_shipped
def test_replaying_a_threshold_over_a_trace_gives_the_closed_loop_scan_outcome():
    """The claim the refit rests on: the trace recorded with the stop off, cut where a rule
    fires, is the scan the policy makes with that rule (same stop decision, same Final-ICA)."""
    pop = Population()
    sid = pop.split("val")[1]
    env = ScanEnv(EnvConfig(max_scan_time_s=60.0))
    job = TraceJob("t", sid, "good", "still", 3)
    tr = record_trace(env, _NoStage2Stop(run=SHIPPED, device="cpu"), job, pop)
    asked = tr.stop_prob[tr.decided()]
    assert len(asked) > 10
    policy = UltraHiTPolicy(run=SHIPPED, device="cpu")
    k = policy.stop_consecutive_s2  # the run's own rule (run.json runtime)
    lows = np.array([asked[j:j + k].min() for j in range(len(asked) - k + 1)])
    thr = float(np.sort(lows)[-2])  # the rule fires somewhere inside the trace
    i = first_stop(asked, thr, k)
    policy.config = replace(policy.config, stop_threshold_s2=thr)
    res = run_scan(env, policy, pop.subject(sid), "good", None, seed=3)
    stage2_motions = len(res.actions) - (res.stage2_start_step or 0)
    assert stage2_motions == int(np.flatnonzero(tr.decided())[i])  # the same decision, counted over all rows
    assert res.final_ica == bool(tr.reached[tr.decided()][i]) == replay([tr], [tr.stop_prob], thr, k).final_ica


@needs_shipped
def test_stop_refit_writes_a_run_whose_only_change_is_the_stage2_stop_logits(tmp_path, capsys):
    # 90 s: the shipped model's scans take 80-90 s on average; cut shorter, three scans may end
    # before stage 2 passes once, and the refit rightly refuses traces of one class
    cfg = StopRefitConfig(train_subjects=3, scans_per_subject=1, val_subjects=1, workers=1, epochs=20,
                          max_scan_time_s=90.0)
    out = tmp_path / "refit"
    state = run_stop_refit(SHIPPED, out, cfg, progress=False, log=lambda s: None)
    src = load_pretrained(SHIPPED / "stop" / "pretrained_model", expected_type=StopModel.model_type)
    new = load_pretrained(out / "stop" / "pretrained_model", expected_type=StopModel.model_type)
    for k, v in src.state_dict().items():
        w = new.state_dict()[k]
        if k.startswith("head."):
            assert torch.equal(v[:2], w[:2])  # stage 1 untouched
            assert torch.count_nonzero(w[2]) == 0  # stage 2: logits (0, w . f + b)
        else:
            assert torch.equal(v, w), k  # the shared encoder (and the heads that read it) unchanged
    for name in ("gate_s2_T5", "corrector_s2_T5"):
        assert (out / name / "pretrained_model" / "model.safetensors").read_bytes() == \
            (SHIPPED / name / "pretrained_model" / "model.safetensors").read_bytes()
    assert state["runtime"]["stop_threshold_s2"] == 0.3
    assert state["closed_loop_val"]["n"] == 4
    assert (out / "stop_refit.png").stat().st_size > 5000
    assert "stop-refit" in (out / "README.md").read_text()
    k = state["runtime"]["stop_consecutive_s2"]
    assert json.loads((out / "run.json").read_text())["runtime"] == {"stop_consecutive_s2": k}
    assert UltraHiTPolicy(run=out, device="cpu").stop_consecutive_s2 == k  # the run's own rule, no option needed
    assert UltraHiTPolicy(run=out, device="cpu", stop_consecutive_s2=1).stop_consecutive_s2 == 1
    # The written head at the runtime threshold reproduces the chosen rule's replay on val.
    val = [StopTrace.load(p) for p in sorted((tmp_path / "refit.traces" / "val").glob("*.npz"))]
    with torch.no_grad():
        probs = [torch.softmax(new.forward_features(torch.from_numpy(t.features), torch.full((len(t.features),), 2)),
                               -1)[:, 1].numpy() for t in val]
    rule = state["replay"]["refit head"]
    assert replay(val, probs, 0.3, rule["consecutive"]).to_dict() == rule["val"]
    # An existing folder is never overwritten; the traces make a second refit cheap.
    assert main(["stop-refit", "--run", str(SHIPPED), "--out", str(out), "--no-closed-loop"]) == 2
    assert "already exists" in capsys.readouterr().err


def test_stop_refit_flags_and_set_meet_in_one_config(tmp_path, monkeypatch, capsys):
    """The flags are names for StopRefitConfig fields (their defaults are the config's); ``--set``
    reaches every other one, typed; a bad value is a one-line error before any rollout."""
    import ultrahit.closed_loop.stop_refit as sr
    seen = {}

    def fake(run, out, cfg, executor=None):
        seen["cfg"] = cfg
        return {"runtime": {"stop_threshold_s2": 0.3, "stop_consecutive_s2": 1}}

    monkeypatch.setattr(sr, "run_stop_refit", fake)
    assert main(["stop-refit", "--out", str(tmp_path / "o")]) == 0
    assert seen["cfg"] == StopRefitConfig()
    assert main(["stop-refit", "--out", str(tmp_path / "o"), "--consecutive", "1,2", "--no-closed-loop",
                 "--set", "weight_decay=1e-2", "--set", "train_subjects=null", "--set", "epochs=200"]) == 0
    assert seen["cfg"] == StopRefitConfig(consecutive=(1, 2), closed_loop=False, weight_decay=1e-2, epochs=200)
    capsys.readouterr()
    assert main(["stop-refit", "--out", str(tmp_path / "o"), "--set", "weight_decay=heavy"]) == 2
    err = capsys.readouterr().err
    assert "--set weight_decay: expected a number, got 'heavy'" in err and err.count("\n") == 1


def _shipped_stop_reads_the_image() -> bool:
    if not (SHIPPED / "stop" / "pretrained_model" / "config.json").is_file():
        return False
    cfg = json.loads((SHIPPED / "stop" / "pretrained_model" / "config.json").read_text())
    return cfg["encoder"]["kind"] != "expert_state"


def test_stop_refit_fine_tuning_refuses_a_stop_model_that_reads_the_state(composed_run, tmp_path):
    cfg = StopRefitConfig(train_subjects=1, val_subjects=0, workers=1, fine_tune_epochs=1, closed_loop=False)
    with pytest.raises(ValueError, match="reads the expert's state"):
        run_stop_refit(composed_run, tmp_path / "ft", cfg, progress=False, log=lambda s: None)
    assert not (tmp_path / "ft").exists() and not (tmp_path / "ft.traces").exists()  # refused before any rollout


# A fine-tuned stage-2 Stop Model starts from the run's image Stop Model: it needs a trained image
# run that reaches the ICA view (a tiny test run does not), and the shipped model is composed.
@pytest.mark.skipif(not _shipped_stop_reads_the_image(), reason="the shipped Stop Model reads the state, not the image")
def test_stop_refit_can_add_a_fine_tuned_stage2_stop_model_that_the_policy_asks_in_stage2(tmp_path):
    # At its own input size (64 px against the shared encoder's 48): the policy encodes each frame
    # once more, at that size, for the stage-2 stop only.
    cfg = StopRefitConfig(train_subjects=5, scans_per_subject=1, val_subjects=1, workers=1, epochs=20,
                          max_scan_time_s=60.0, fine_tune_epochs=1, closed_loop=False, fine_tune_img_size=64)
    out = tmp_path / "ft"
    state = run_stop_refit(SHIPPED, out, cfg, progress=False, log=lambda s: None)
    assert state["mode"] == "stage-2 Stop Model" and "stage-2 Stop Model" in state["replay"]
    # The run's own head on the same held-out scans, for a like-for-like comparison.
    own, ft = state["replay"]["run's own head, held-out train"], state["replay"]["stage-2 Stop Model"]
    assert own["train"]["n"] == ft["train"]["n"] > 0
    # The source Stop Model (and so the encoder the gates and correctors read) is untouched.
    assert (out / "stop" / "pretrained_model" / "model.safetensors").read_bytes() == \
        (SHIPPED / "stop" / "pretrained_model" / "model.safetensors").read_bytes()
    pol = UltraHiTPolicy(run=out, device="cpu")
    assert pol.models.stop_s2 is not None and pol.models.encoder_keys["stop_s2"] != pol.models.encoder_keys["stop"]
    assert pol.models.stop_s2.encoder.config.img_size == 64 and pol.models.stop.encoder.config.img_size == 48
    env = ScanEnv(EnvConfig(max_scan_time_s=30.0))
    obs, _ = env.reset(Population().subject(Population().split("val")[0]), seed=0)
    obs = {**obs, "force_torque": np.array([0, 0, -4.0, 0, 0, 0], np.float32)}  # in the band: no force guard
    pol.reset()
    pol.act(obs)
    pol.override_last("stop")  # now in stage 2
    pol.act(obs)
    n = pol.history.encoded_frames
    assert n[pol.models.encoder_keys["stop_s2"]] == 1  # stage 2 asks its own Stop Model
    tr = StopTrace.load(next((tmp_path / "ft.traces" / "val").glob("*.npz")))
    assert tr.images is not None and tr.images.dtype == np.uint8 and tr.images.shape[1:] == (64, 64)


@pytest.mark.parametrize("bad", [{"fine_tune_img_size": 16}, {"fine_tune_epochs": -1}, {"consecutive": (0,)}])
def test_stop_refit_config_refuses_values_outside_their_range_and_says_what_is_allowed(bad):
    with pytest.raises(ValueError, match="must"):
        StopRefitConfig(**bad)


@pytest.mark.parametrize("field, value, message", [
    ("workers", 0, "workers must be an integer in [1, 64], got 0"),
    ("val_subjects", -1, "val_subjects must be an integer of at least 0, got -1"),
    ("scans_per_subject", 0, "scans_per_subject must be an integer of at least 1, got 0"),
])
def test_stop_refit_config_names_the_bad_count_and_what_is_allowed(field, value, message):
    with pytest.raises(ValueError) as e:
        StopRefitConfig(**{field: value})
    assert message in str(e.value)
