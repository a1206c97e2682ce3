"""The privileged expert: sonographer-like scans with meaningful routine/corrective labels."""
import pytest

from ultrahit.anatomy import Population, Subject
from ultrahit.env import ScanEnv
from ultrahit.policies import make_policy
from ultrahit.policies.expert import Expert
from ultrahit.rollout.scan import run_scan


@pytest.fixture(scope="module")
def env():
    return ScanEnv()


def test_expert_reaches_the_ica_view_on_the_standard_subject(env):
    decisions = []
    res = run_scan(env, Expert(seed=0), Subject.standard(), "good", None, seed=0,
                   on_step=lambda o, i, d: decisions.append(d))
    assert res.final_ica and res.pass_ica and res.failure is None
    assert res.stage2_start_step is not None and res.scan_time_s < 120
    moves = [d for d in decisions if d.action != "stop"]
    routine = [d for d in moves if d.gate == 0]
    # Mostly routine, some corrections: the gate labels are informative either way.
    assert 0.5 < len(routine) / len(moves) < 0.97
    assert all(d.action in ("forward", "yaw+") for d in routine)


def test_expert_corrects_a_poor_start(env):
    subj = Population().subject(Population().split("test")[1])
    res = run_scan(env, Expert(seed=1), subj, "poor", None, seed=3)
    assert res.final_ica, res.failure
    assert res.corrections > 0


def test_expert_trajectories_of_one_subject_differ(env):
    a = run_scan(env, Expert(seed=1), Subject.standard(), "good", None, seed=1)
    b = run_scan(env, Expert(seed=2), Subject.standard(), "good", None, seed=2)
    assert a.actions != b.actions


def test_expert_needs_ground_truth():
    e = make_policy("expert")
    with pytest.raises(ValueError, match="anatomy"):
        e.reset({})


def test_expert_eases_the_pressure_on_a_shallow_ica_pressed_out_of_focus():
    # The valid population keeps every ICA well below the 9L's near focus edge, so the case is
    # built with the scoring the expert is given: a focus band starting at 20 mm puts the
    # standard subject's ICA just inside it, and pressing 3 mm in takes it out of focus.
    from ultrahit.anatomy import Subject
    from ultrahit.env.scoring import ViewScoring, score_view

    anat = Subject.standard().anatomy()
    cfg = ViewScoring(focus_mm=(20.0, 35.0))
    ex = Expert(seed=0)
    ex.reset({"anatomy": anat, "seed": 0, "scoring": cfg})
    target = ex.reader.target2
    pressed = target.copy()
    pressed[:3, 3] += 0.003 * target[:3, 2]
    s = score_view(anat, pressed, cfg).stage2
    assert s < score_view(anat, target, cfg).stage2 - 0.1

    def decide(T, score, force):
        ex._stage, ex._stage_steps, ex._pending = 2, 10, []
        info = {"T_patient_probe": T, "contact_force_n": force, "scores": {"stage2": score},
                "view": score_view(anat, T, cfg)}
        return ex.act({"stage": 2}, info)

    d = decide(pressed, s, force=5.8)
    assert d.action == "up" and d.note == "pressure for focus" and d.gate == 1
    assert decide(pressed, s, force=2.5).action != "up"  # never below the force band
