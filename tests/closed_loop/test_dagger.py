"""DAgger (``ultrahit dagger``): the expert labels states far from its own path, the mixed
control keeps the learned policy's history and stage on what was executed, rollout frames carry
the expert's labels beside the executed action, and a tiny run goes end to end and resumes."""
import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from ultrahit.anatomy import Population, Subject
from ultrahit.anatomy.cohort import Cohort, held_out_subjects
from ultrahit.cli.main import main
from ultrahit.closed_loop.dagger.loop import DaggerConfig, get_dagger_preset, run_dagger
from ultrahit.closed_loop.dagger.rollout import (
    RolloutJob,
    rollout_jobs,
    rollout_subject,
    rollout_subject_ids,
    run_rollout,
)
from ultrahit.core.actions import STOP, get_action
from ultrahit.data import LABEL_ACTION_KEY, NO_ACTION, DatasetReader
from ultrahit.env import EnvConfig, ScanEnv
from ultrahit.env.conditions import perturb_in_probe_frame, start_pose
from ultrahit.policies import make_policy
from ultrahit.policies.expert import Expert, ExpertConfig
from ultrahit.rollout.scan import run_scan
from ultrahit.training import FrameTable


@pytest.fixture(scope="module")
def run(sim_run):
    """A tiny run trained on 256 px frames (the simulator's size), so it can drive the probe."""
    return sim_run


@pytest.fixture(scope="module")
def short_env():
    return ScanEnv(EnvConfig(max_scan_time_s=20.0))


# ----------------------------------------------------------------------------- the expert off its path

@pytest.mark.parametrize("shift_mm, rpy_deg", [((0, 16, 0), (0, 12, 0)), ((0, -15, 0), (11, 0, 6)),
                                               ((0, 12, 0), (0, 0, 20))])
def test_the_labelling_expert_recovers_from_states_far_off_its_path(shift_mm, rpy_deg):
    """Probe 12-16 mm off the CCA (outside the image's useful width), tilted 12-20 degrees and
    pressed to 9 N (above the comfort band): the deterministic expert still brings it back and
    finishes the scan on the ICA view."""
    env = ScanEnv(EnvConfig(press_force_n=9.0))
    subj = Subject.standard()
    env.reset(subj, seed=0)
    T = perturb_in_probe_frame(start_pose(env.anatomy, "good", np.random.default_rng(0)),
                               np.array(shift_mm) * 1e-3, np.radians(rpy_deg))
    res = run_scan(env, Expert(ExpertConfig.labelling()), subj, T, None, seed=1)
    assert res.final_ica, res.failure
    assert res.actions[0] != "forward"  # it corrects first instead of advancing blind


def test_the_labelling_expert_eases_a_probe_pressed_too_hard_and_is_deterministic():
    env = ScanEnv()
    obs, info = env.reset(Subject.standard(), seed=0)
    labels = []
    for seed in (0, 1):
        ex = Expert(ExpertConfig.labelling(seed=seed))
        ex.reset({"anatomy": env.anatomy, "seed": seed})
        assert ex.act(obs, {**info, "contact_force_n": 9.0}).action == "up"
        labels.append(ex.act(obs, info).action)
    assert labels[0] == labels[1]  # no noise, no hesitation: the label depends on the state only


# ----------------------------------------------------------------------------- mixed control

def test_override_keeps_the_policy_history_and_stage_on_what_was_executed(run, short_env):
    pol = make_policy("ultrahit", run=run, stop_threshold=1.0)  # never stops on its own
    obs, _ = short_env.reset(Subject.standard(), seed=0)
    pol.reset()
    dec = pol.act(obs)
    assert dec.action != STOP
    pol.override_last("left")
    assert pol.history.action_history()[0, -1].item() == 12  # padded window, newest action not yet an input
    pol.override_last(STOP)  # the expert ended stage 1
    assert pol.stage == 2 and len(pol.history) == 0
    pol.override_last("right")  # ... no: the executed action was a motion after all
    assert pol.stage == 1 and len(pol.history) == 1
    obs, _ = short_env.step("right")
    pol.act(obs)
    assert pol.history.action_history()[0, -1].item() == get_action("right").index
    with pytest.raises(ValueError):
        pol.override_last("sideways")


@pytest.mark.parametrize("beta", [0.0, 1.0])
def test_rollout_frames_carry_the_expert_label_and_the_executed_action(run, beta):
    env = ScanEnv(EnvConfig(max_scan_time_s=12.0))
    pol = make_policy("ultrahit", run=run)
    pop = Population()
    job = RolloutJob("r01-test", 1, pop.split("train")[0], "good", "still", 3, beta)
    out = run_rollout(env, pol, job, pop)
    fr = out["frames"]
    assert fr and all(LABEL_ACTION_KEY in f for f in fr)
    label = np.array([int(f[LABEL_ACTION_KEY][0]) for f in fr])
    executed = np.array([int(f["action"][0]) for f in fr])
    if beta == 1.0:  # the expert drives: what it labels is what happens
        assert (label == executed).all()
        assert out["stats"]["expert_executed"] == round((1 - out["stats"]["agreement"]) * len(fr))
    else:  # the policy drives; the labels still come from the expert
        assert out["stats"]["expert_executed"] == 0
    gate = np.array([int(f["label.gate"][0]) for f in fr])
    stage = np.array([int(f["label.stage"][0]) for f in fr])
    routine = np.where(stage == 1, get_action("forward").index, get_action("yaw+").index)
    moving = label != NO_ACTION
    assert (gate[moving] == (label[moving] != routine[moving])).all()


def test_a_state_run_rolls_out_through_the_privileged_policy_and_records_the_experts_state(state_run, run):
    from ultrahit.data.schema import EXPERT_STATE_KEY, EXPERT_STATE_NAMES
    from ultrahit.policies.learned.run import hierarchy_policy_for
    assert hierarchy_policy_for(state_run) == "ultrahit-state" and hierarchy_policy_for(run) == "ultrahit"
    pop = Population()
    job = RolloutJob("r01-x-0", 1, pop.split("train")[0], "good", "still", 5, 0.0)
    pol = make_policy("ultrahit-state", run=str(state_run))
    out = run_rollout(ScanEnv(EnvConfig(max_scan_time_s=6.0)), pol, job, pop, expert_state=True)
    states = np.stack([f[EXPERT_STATE_KEY] for f in out["frames"]])
    assert states.shape == (len(out["frames"]), len(EXPERT_STATE_NAMES))
    assert np.isfinite(states[:, EXPERT_STATE_NAMES.index("s1_lateral_mm")]).all()


def test_rounds_roll_out_on_new_cohort_anatomies_and_on_the_variants_asked_for():
    """Each round meets a block of training anatomies no earlier round rolled out on; with
    variants, only subjects of those ICA variants; never a held-out anatomy."""
    pop = Population()
    r1 = rollout_subject_ids(1, pop, 3, cohort_subjects=2)
    r2 = rollout_subject_ids(2, pop, 3, cohort_subjects=2)
    assert r1[:3] == r2[:3] == pop.split("train")[:3]
    assert r1[3:] == ["C0000", "C0001"] and r2[3:] == ["C0002", "C0003"]
    assert rollout_subject_ids(1, pop, 0, cohort_subjects=2) == ["C0000", "C0001"]
    c = rollout_subject("C0003", pop, cohort_seed=1)
    assert c.to_json() == Cohort(seed=1).subject("C0003").to_json()
    assert rollout_subject("C0003", pop, cohort_seed=2).to_json() != c.to_json()
    assert rollout_subject(pop.split("train")[0], pop).subject_id == pop.split("train")[0]
    want = ("kink", "medial take-off")
    v1, v2 = (rollout_subject_ids(k, pop, 20, cohort_subjects=3, variants=want) for k in (1, 2))
    assert len(v1) == len(v2) and len(v1) >= 3 and not set(v1[-3:]) & set(v2[-3:])
    for sid in v1 + v2:
        assert rollout_subject(sid, pop).params.ica_variant in want
    held = {s.to_json() for s in held_out_subjects(pop)}
    assert not {rollout_subject(sid, pop).to_json() for sid in v1 + v2 + r1 + r2} & held


def test_dagger_config_refuses_unknown_variants_and_no_subjects():
    assert DaggerConfig(variants=["kink"]).variants == ("kink",)
    with pytest.raises(ValueError, match="medial take-off"):
        DaggerConfig(variants=("medial",))
    with pytest.raises(ValueError, match="no subjects"):
        DaggerConfig(train_subjects=0)
    assert DaggerConfig(train_subjects=0, cohort_subjects=4).cohort_subjects == 4


def test_a_rollout_scans_the_cohort_anatomy_its_job_names(run):
    pop = Population()
    job = RolloutJob("r01-C0002-0", 1, "C0002", "good", "still", 4, 1.0)
    out = run_rollout(ScanEnv(EnvConfig(max_scan_time_s=4.0)), make_policy("ultrahit", run=run), job, pop,
                      cohort_seed=1)
    assert out["subject_json"] == Cohort(seed=1).subject("C0002").to_json(indent=None)
    assert out["frames"] and out["result"]["subject_id"] == "C0002"


def test_rollout_jobs_cover_every_condition_and_are_deterministic():
    a = rollout_jobs(2, [f"S{i:04d}" for i in range(8)], 1, 0.25, seed=0)
    assert a == rollout_jobs(2, [f"S{i:04d}" for i in range(8)], 1, 0.25, seed=0)
    assert {(j.start, j.motion) for j in a} == {("good", "still"), ("good", "moderate"), ("poor", "still"),
                                                ("poor", "moderate")}
    assert len({j.job_id for j in a}) == 8 and all(j.beta == 0.25 for j in a)


# ----------------------------------------------------------------------------- end to end

def test_a_resumed_round_reports_every_rollout_saved_for_it(run, sim_data, tmp_path):
    """Rollouts saved before a kill count in the round's record when it resumes: the same frames,
    expert share and agreement as the call that saved them."""
    from ultrahit.closed_loop.dagger.aggregate import collect_rollouts, open_aggregate
    cfg = get_dagger_preset("tiny", train_subjects=2)
    w = open_aggregate(tmp_path / "agg", sim_data, progress=False)
    try:
        first = collect_rollouts(w, 1, cfg, run, Population(), progress=False)
        again = collect_rollouts(w, 1, cfg, run, Population(), progress=False)
    finally:
        w.close()
    assert first["new"] == first["saved"] == 2 and first["frames"] > 0
    assert again["new"] == 0 and again["saved"] == 2
    for key in ("frames", "expert_executed"):
        assert again[key] == first[key], key
    assert abs(again["agreement"] - first["agreement"]) < 1e-5

def test_dagger_tiny_end_to_end_then_resume(run, tmp_path):
    out = tmp_path / "dagger"
    assert main(["dagger", "--run", str(run), "--preset", "tiny", "--out", str(out)]) == 0
    state = json.loads((out / "dagger.json").read_text())
    assert set(state["rounds"]) == {"0", "1"}
    r1 = state["rounds"]["1"]
    assert r1["beta"] == 0.5 and r1["rollouts"]["frames"] > 0
    by = r1["closed_loop"]["by_condition"]
    assert by["all/all"]["n"] == 4 and {"good/still", "poor/moderate"} <= set(by)
    for f in ("learning_curve.png", "learning_curve.md", "round-01/README.md", "round-01/run.json",
              "round-00/closed_loop_val.json"):
        assert (out / f).is_file(), f
    # the aggregate: the expert demonstrations plus rollouts marked as such, in one LeRobot dataset
    r = DatasetReader(out / "data")
    ops = [e["operator"] for e in r.all_episode_rows]
    assert ops.count("policy-rollout") == 1 and len(ops) == 7
    table = FrameTable.load(out / "data", 32)
    assert table.label_action is not None
    # the round's folder is a run the ultrahit policy loads
    pol = make_policy("ultrahit", run=out / "round-01")
    assert pol.models.seq_len == 5
    # resume: nothing is redone, nothing saved is lost
    before = (out / "data" / "meta" / "info.json").read_text()
    state2 = run_dagger(run, out, get_dagger_preset("tiny"), progress=False, log=lambda m: None)
    assert state2["rounds"]["1"]["closed_loop"] == r1["closed_loop"]
    assert (out / "data" / "meta" / "info.json").read_text() == before
    # a run retrained on this aggregate starts its own DAgger with the aggregate as base data:
    # the copied rollouts keep their ids only as base-job tags, so its round 1 is not "done"
    from ultrahit.closed_loop.dagger.aggregate import open_aggregate
    from ultrahit.rollout.jobs import jobs_in
    assert jobs_in(r.all_episode_rows) == {"r01-" + r.all_episode_rows[-1]["subject_id"] + "-0"}
    w2 = open_aggregate(tmp_path / "agg2", out / "data", progress=False)
    try:
        assert len(w2.rows) == 7 and jobs_in(w2.rows) == set()
        assert any("base-job:r01-" in str(e["notes"]) for e in w2.rows)
    finally:
        w2.close()
    # the same folder with another recipe is refused
    with pytest.raises(ValueError, match=r"made differently .*beta0 \(saved 0.5, now 0.9\)"):
        run_dagger(run, out, get_dagger_preset("tiny", beta0=0.9), progress=False, log=lambda m: None)
    # a run saved before the loop escape existed had it off: continuing it with the escape is
    # refused, continuing it as it was made is allowed
    st = json.loads((out / "dagger.json").read_text())
    del st["config"]["recipe"]["loop_escape_steps"]
    (out / "dagger.json").write_text(json.dumps(st))
    with pytest.raises(ValueError, match="loop_escape_steps"):
        run_dagger(run, out, get_dagger_preset("tiny"), progress=False, log=lambda m: None)
    legacy = run_dagger(run, out, replace(get_dagger_preset("tiny"), loop_escape_steps=None), progress=False,
                        log=lambda m: None)
    assert legacy["rounds"]["1"]["closed_loop"] == r1["closed_loop"]


def test_dagger_on_stage_2_only_keeps_stage_1_the_stop_model_and_the_runs_runtime(run, tmp_path):
    base = tmp_path / "base"
    shutil.copytree(run, base)
    rj = json.loads((base / "run.json").read_text())
    (base / "run.json").write_text(json.dumps({**rj, "runtime": {"stop_consecutive_s2": 3}}))
    out = tmp_path / "dagger"
    assert main(["dagger", "--run", str(base), "--preset", "tiny", "--out", str(out), "--stages", "2",
                 "--no-stop-refit"]) == 0
    rd = out / "round-01"

    def same(name: str) -> bool:
        f = "pretrained_model/model.safetensors"
        return (rd / name / f).read_bytes() == (base / name / f).read_bytes()

    assert same("stop") and same("gate_s1_T5") and same("corrector_s1_T5")
    assert not same("gate_s2_T5") and not same("corrector_s2_T5")
    # the single-frame heads DAgger does not train travel unchanged: the round runs ultrahit-single
    assert all(same(f"{t}_s{s}_T1") for t in ("gate", "corrector") for s in (1, 2))
    assert make_policy("ultrahit-single", run=rd) is not None
    assert json.loads((rd / "run.json").read_text())["runtime"] == {"stop_consecutive_s2": 3}
    card = (rd / "README.md").read_text()
    assert "kept as it was (no refit)" in card and "gate_s1_T5" in card and "carried over unchanged" in card
    assert make_policy("ultrahit", run=rd).stop_consecutive_s2 == 3
    with pytest.raises(ValueError, match="stages"):
        DaggerConfig(stages=(3,))
    assert main(["dagger", "--run", str(base), "--preset", "tiny", "--out", str(tmp_path / "x"), "--stages", "a"]) == 2


def test_bad_dagger_input_is_a_clear_error(tmp_path, capsys):
    assert main(["dagger", "--run", str(tmp_path), "--preset", "tiny", "--out", str(tmp_path / "o")]) == 2
    assert "not a training run folder" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown DAgger preset"):
        get_dagger_preset("huge")
    with pytest.raises(ValueError, match="beta0"):
        DaggerConfig(beta0=1.5)
    with pytest.raises(ValueError, match="history_dropout"):
        DaggerConfig(history_dropout=1.0)
    with pytest.raises(ValueError, match="loop_escape_steps"):
        DaggerConfig(loop_escape_steps=0)
    assert main(["dagger", "--run", str(tmp_path), "--preset", "tiny", "--set", "epochs=two"]) == 2
    err = capsys.readouterr().err
    assert "--set epochs: expected an integer, got 'two'" in err and err.count("\n") == 1


def test_dagger_flags_and_set_meet_in_one_config(tmp_path, monkeypatch):
    """The specific flags are names for DaggerConfig fields; ``--set`` reaches every other one."""
    import ultrahit.closed_loop.dagger.loop as loop
    seen = {}

    def fake(run, out, cfg, data=None, command=None, executor=None):
        seen["cfg"] = cfg
        raise ValueError("stopped before any work")

    monkeypatch.setattr(loop, "run_dagger", fake)
    assert main(["dagger", "--run", str(tmp_path), "--preset", "tiny", "--stages", "2", "--loop-escape-steps", "0",
                 "--set", "history_dropout=0.1", "--set", "force_band_n=[2.5, 6]", "--set", "epochs=3"]) == 2
    assert seen["cfg"] == replace(get_dagger_preset("tiny"), stages=(2,), loop_escape_steps=None, history_dropout=0.1,
                                  force_band_n=(2.5, 6.0), epochs=3)
    # `--stages none`: a composed run's perception rounds alone, every head carried over
    assert main(["dagger", "--run", str(tmp_path), "--preset", "tiny", "--stages", "none", "--no-stop-refit",
                 "--set", "perception_epochs=1"]) == 2
    assert seen["cfg"] == replace(get_dagger_preset("tiny"), stages=(), refit_stop=False, perception_epochs=1)


@pytest.mark.parametrize("field, value, message", [
    ("workers", 0, "workers must be an integer of at least 1, got 0"),
    ("workers", 65, "workers must be an integer in [1, 64], got 65"),
    ("rounds", -1, "rounds must be an integer of at least 0, got -1"),
    ("epochs", True, "epochs must be an integer of at least 1, got True"),
])
def test_dagger_config_names_the_bad_count_and_what_is_allowed(field, value, message):
    with pytest.raises(ValueError) as e:
        DaggerConfig(**{field: value})
    assert message in str(e.value)
