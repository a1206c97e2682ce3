"""Scan bookkeeping shared by offline trials and the console: corrections, lost abort, results."""

from __future__ import annotations

import pytest

from ultrahit.evaluation import format_table, summarize
from ultrahit.rollout.scan import LOST_ABORT_STEPS, ScanTally

SUMMARY = {"final_ica": True, "pass_ica": True, "scan_time_s": 40.0, "steps": 60, "stage2_start_step": 30}
INFO = {"scores": {"stage2": 0.93}, "reason": "stopped", "view": None}


def test_corrections_are_the_non_routine_motions_of_each_stage() -> None:
    t = ScanTally()
    for action, stage in [("forward", 1), ("left", 1), ("stop", 1), ("yaw+", 2), ("forward", 2), ("stop", 2)]:
        t.note_action(action, stage)
    assert t.actions == ["forward", "left", "yaw+", "forward"]  # stops are not motions
    assert t.corrections == 2  # "left" in stage 1, "forward" in stage 2


def test_lost_view_abort_needs_consecutive_lost_decisions() -> None:
    t = ScanTally()
    for _ in range(LOST_ABORT_STEPS - 1):
        assert not t.note_outcome({"lost": True})
    assert not t.note_outcome({"lost": False})  # a carotid back in view restarts the count
    for _ in range(LOST_ABORT_STEPS - 1):
        assert not t.note_outcome({"lost": True})
    assert t.note_outcome({"lost": True})
    assert t.aborted and t.note_outcome({"lost": False})  # an abort stays an abort


def test_result_carries_metrics_and_names_interruptions() -> None:
    t = ScanTally()
    t.note_action("left", 1)
    ok = t.result("expert", "S0001", "good", None, 3, SUMMARY, INFO)
    assert ok.final_ica and ok.failure is None and ok.motion == "still" and ok.corrections == 1
    stopped = t.result("expert", "S0001", "good", "moderate", 3, SUMMARY, INFO, interrupted="emergency stop")
    assert not stopped.final_ica and stopped.failure == "emergency stop"
    aborted = ScanTally(aborted=True).result("expert", "S0001", "poor", None, 0, dict(SUMMARY, final_ica=False), INFO)
    assert aborted.failure == "complete deviation"
    s = summarize([ok, stopped, aborted])
    assert s["final_ica"] == pytest.approx(1 / 3) and s["failures"]["complete deviation"] == 1
    assert "expert" in format_table([s])


def test_summarize_refuses_an_empty_list() -> None:
    with pytest.raises(ValueError, match="no scan results"):
        summarize([])


def _info(stage2: float, length_mm: float, stage1: float = 0.0) -> dict:
    from ultrahit.env.scoring import ViewScores, ViewScoring

    cfg = ViewScoring()
    view = ViewScores(stage1=stage1, stage2=stage2, bifurcation_visible=cfg.bifurcation_reached(stage1),
                      ica_longitudinal=cfg.ica_view_reached(stage2, length_mm), mistargeted=None, lost=False,
                      ica_visible_length_mm=length_mm)
    return {"scores": {"stage1": stage1, "stage2": stage2}, "view": view}


def test_ground_truth_stop_fires_exactly_when_the_view_counts_as_reached() -> None:
    """The executor's oracle stop and the success test share one definition: a stage-2
    score of 0.65 over 10 mm of ICA is no success, so it is no ground-truth stop either."""
    from ultrahit.policies import make_policy

    ex = make_policy("rule-based")
    ex.reset({})
    assert ex.act({"stage": 2}, _info(0.65, 10.0)).action == "yaw+"
    assert ex.act({"stage": 2}, _info(0.65, 13.0)).action == "stop"
    ex.reset({})
    assert ex.act({"stage": 1}, _info(0.0, 0.0, stage1=0.45)).action == "forward"
    assert ex.act({"stage": 1}, _info(0.0, 0.0, stage1=0.55)).action == "stop"
    with pytest.raises(ValueError, match="info"):
        ex.act({"stage": 2}, None)


@pytest.mark.parametrize("kwargs, message", [({"repeats": 0}, "repeats must be"), ({"repeats": -1}, "repeats must be"),
                                             ({"workers": 0}, "workers must be"), ({"workers": -2}, "workers must be")])
def test_trials_refuse_a_count_below_one_before_any_scan(kwargs, message) -> None:
    from ultrahit.anatomy import Subject
    from ultrahit.evaluation.trials import run_trials
    with pytest.raises(ValueError, match=message):
        run_trials("rule-based", [Subject.standard()], progress=False, **kwargs)
