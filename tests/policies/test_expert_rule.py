"""The expert's state features: what the decision-ceiling models see of the labelling rule's
variables (scaled by the rule's tolerances, order-preserving, NaN-free)."""
import numpy as np
import pytest

from ultrahit.data.schema import EXPERT_STATE_FEATURES, EXPERT_STATE_NAMES
from ultrahit.policies.expert_rule import (
    OTHER_STAGE_FEATURES,
    RuleConfig,
    decide,
    mask_other_stage,
    state_features,
    state_from_vector,
)


def _state(**kw):
    s = dict.fromkeys(EXPERT_STATE_NAMES, 0.0)
    s.update({"force_n": 4.0, "s2_stop_score": 0.7, "s2_score_up": np.nan, "s2_score_down": np.nan, **kw})
    return np.array([s[n] for n in EXPERT_STATE_NAMES], np.float32)


def test_features_scale_each_error_by_its_tolerance_and_keep_which_is_largest():
    c = RuleConfig()
    rows = np.stack([_state(s1_lateral_mm=c.s1_lateral_tol_mm), _state(s1_yaw_deg=2 * c.s1_yaw_tol_deg),
                     _state(s1_lateral_mm=40.0, s1_yaw_deg=70.0)])
    f = state_features(rows)
    assert f.shape == (3, len(EXPERT_STATE_FEATURES)) and f.dtype == np.float32
    i, j = EXPERT_STATE_FEATURES.index("s1_lateral"), EXPERT_STATE_FEATURES.index("s1_yaw")
    assert f[0, i] == pytest.approx(np.arcsinh(1.0))  # at the tolerance, whatever the unit
    assert f[1, j] > f[0, i]
    # 40 mm lateral is 13.3 tolerances, 70 degrees of yaw 10: the rule corrects the lateral error first
    assert f[2, i] > f[2, j]
    assert decide(state_from_vector(rows[2]), 1).action == "right"
    assert np.abs(f).max() < 10  # far errors are compressed, not saturating a small network


def test_stage_one_focus_scores_are_nan_and_become_zero_with_a_flag():
    f = state_features(np.stack([_state(), _state(s2_score=0.5, s2_score_up=0.6, s2_score_down=0.4)]))
    k = EXPERT_STATE_FEATURES.index("s2_focus_known")
    up = EXPERT_STATE_FEATURES.index("s2_focus_up")
    assert np.isfinite(f).all()
    assert f[0, k] == 0 and f[0, up] == 0
    assert f[1, k] == 1 and f[1, up] > 0 > f[1, up + 1]


def test_the_stop_tests_are_given_as_the_rule_reads_them():
    f = state_features(np.stack([_state(s2_reached=1.0, s2_score=0.75), _state(s2_reached=1.0, s2_score=0.65),
                                 _state(s2_reached=0.0, s2_score=0.9)]))
    ready = f[:, EXPERT_STATE_FEATURES.index("s2_stop_ready")]
    assert ready.tolist() == [1.0, 0.0, 0.0]


def test_a_row_of_another_width_is_a_clear_error():
    with pytest.raises(ValueError, match="expert states must be"):
        state_features(np.zeros((2, 5)))


def test_each_stage_sees_its_own_errors_and_the_other_stages_are_zero():
    f = np.arange(1, 2 * len(EXPERT_STATE_FEATURES) + 1, dtype=np.float32).reshape(2, -1)
    m = mask_other_stage(f, np.array([1, 2]))
    for row, stage in ((0, 1), (1, 2)):
        for j, n in enumerate(EXPERT_STATE_FEATURES):
            gone = n in OTHER_STAGE_FEATURES[stage]
            assert (m[row, j] == 0) == gone, (stage, n)
            assert gone == (n.startswith(f"s{3 - stage}_") and n != "s2_focus_known")
    assert "s2_dx" in OTHER_STAGE_FEATURES[1] and "s1_yaw" in OTHER_STAGE_FEATURES[2]
    assert np.array_equal(mask_other_stage(f[1], 2), m[1]) and f[0, 3] != 0  # one row; the input is untouched
    with pytest.raises(ValueError, match="stage must be 1 or 2"):
        mask_other_stage(f, 0)
    with pytest.raises(ValueError, match="state features must be"):
        mask_other_stage(np.zeros((2, 5)), 1)
