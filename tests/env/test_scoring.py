"""Ground-truth view scoring and start conditions (no physics needed)."""
import numpy as np
import pytest

from ultrahit.env import MotionSchedule, ViewScoring, score_view, start_pose
from ultrahit.env.conditions import perturb_in_probe_frame


def test_bifurcation_transverse_scores_stage1_only(anat, views):
    s = score_view(anat, views["bifurcation_transverse"])
    assert s.bifurcation_visible and s.stage1 > 0.9
    assert not s.ica_longitudinal
    assert {"ICA", "ECA"} <= set(s.vessels_in_view)


def test_cca_low_on_the_neck_is_not_the_bifurcation(anat, views):
    s = score_view(anat, views["cca_transverse"])
    assert s.stage1 == 0.0 and not s.lost
    assert "CCA" in s.vessels_in_view and "ICA" not in s.vessels_in_view


def test_ica_longitudinal_is_a_high_quality_stage2_view(anat, views):
    s = score_view(anat, views["ica_longitudinal"])
    assert s.ica_longitudinal and s.stage2 > 0.8
    assert s.ica_visible_length_mm >= ViewScoring().ica_min_length_mm
    assert s.mistargeted is None


def test_score_drops_with_out_of_plane_offset_and_tilt(anat, views):
    T = views["ica_longitudinal"]
    base = score_view(anat, T).stage2
    off = score_view(anat, perturb_in_probe_frame(T, np.array([0.002, 0, 0]), np.zeros(3))).stage2
    tilt = score_view(anat, perturb_in_probe_frame(T, np.zeros(3), np.radians([0, 0, 12]))).stage2
    assert off < 0.5 * base and tilt < 0.6 * base


def test_eca_longitudinal_is_flagged_as_mistargeted(anat, views):
    s = score_view(anat, views["eca_longitudinal"])
    assert s.mistargeted == "ECA" and not s.ica_longitudinal


def test_no_contact_or_far_away_is_lost(anat, views):
    assert score_view(anat, views["cca_transverse"], in_contact=False).lost
    T = views["cca_transverse"].copy()
    T[:3, 3] += np.array([0.0, -0.09, 0.0])  # over the other side of the neck
    assert score_view(anat, T).lost


def test_bad_pose_is_rejected(anat):
    with pytest.raises(ValueError, match="4x4"):
        score_view(anat, np.eye(3))
    T = np.eye(4)
    T[0, 3] = np.nan
    with pytest.raises(ValueError):
        score_view(anat, T)


def test_start_conditions(anat):
    rng = np.random.default_rng(0)
    good = [start_pose(anat, "good", rng) for _ in range(10)]
    poor = [start_pose(anat, "poor", rng) for _ in range(10)]

    def cca_lateral_mm(T):
        c = anat.vessels["CCA"]
        local = (c.centerline - T[:3, 3]) @ T[:3, :3]
        i = np.argmin(np.abs(local[:, 0]))
        return abs(local[i, 1]) * 1e3

    assert np.median([cca_lateral_mm(T) for T in good]) < 4.0
    assert np.median([cca_lateral_mm(T) for T in poor]) > 8.0
    for T in good + poor:
        assert abs(anat.skin_signed_distance(T[:3, 3])[0]) < 1e-4
        assert T[0, 3] < anat.bifurcation[0] - 0.02
    with pytest.raises(ValueError, match="good.*poor"):
        start_pose(anat, "medium", rng)


def test_motion_schedule_round_trip_and_one_shift_per_stage():
    m = MotionSchedule.moderate(np.random.default_rng(3))
    assert sorted(e.stage for e in m.events) == [1, 2]
    for e in m.events:
        assert 4.0 <= np.linalg.norm(e.shift_mm) <= 8.0 + 1e-6
        D = e.transform(1.0)
        assert np.allclose(D[:3, :3] @ D[:3, :3].T, np.eye(3))
    assert MotionSchedule.from_json(m.to_json()).to_json() == m.to_json()
    with pytest.raises(ValueError):
        MotionSchedule.from_json("[{\"stage\": 1}]")


# ------------------------------------------------- one definition of "the view is reached"
def test_reached_has_one_definition_per_stage():
    from ultrahit.env.scoring import stage_reached

    cfg = ViewScoring()
    assert cfg.bifurcation_reached(cfg.stage1_threshold) and not cfg.bifurcation_reached(cfg.stage1_threshold - 1e-6)
    # A good score over too short a visible ICA is not the ICA view: the ground-truth stop and
    # the success test must agree here.
    assert not cfg.ica_view_reached(0.9, cfg.ica_reached_length_mm - 0.1)
    assert not cfg.ica_view_reached(cfg.stage2_threshold - 1e-6, 30.0)
    assert cfg.ica_view_reached(cfg.stage2_threshold, cfg.ica_reached_length_mm)
    from ultrahit.env.scoring import ViewScores

    v = ViewScores(stage1=0.7, stage2=0.65, bifurcation_visible=True, ica_longitudinal=False,
                   mistargeted=None, lost=False, ica_visible_length_mm=10.0)
    assert stage_reached({"view": v}, 1) and not stage_reached({"view": v}, 2)
    with pytest.raises(ValueError, match="stage"):
        stage_reached({"view": v}, 3)
    with pytest.raises(ValueError, match="view"):
        stage_reached({"scores": {"stage2": 0.9}}, 2)


def test_score_view_verdicts_are_the_scoring_definitions(anat, views):
    """Around the ICA target and along a +Yaw sweep, ``ica_longitudinal`` and
    ``bifurcation_visible`` are exactly ViewScoring's predicates of the reported numbers."""
    cfg = ViewScoring()
    rng = np.random.default_rng(1)
    poses = [perturb_in_probe_frame(views["ica_longitudinal"], rng.normal(0, 0.002, 3) * [1, 3, 0.3],
                                    np.radians(rng.normal(0, 6, 3))) for _ in range(40)]
    poses += [perturb_in_probe_frame(views["bifurcation_transverse"], np.zeros(3), np.radians([0, 0, a]))
              for a in range(0, 100, 5)]
    reached = 0
    for T in poses:
        s = score_view(anat, T, cfg)
        assert s.ica_longitudinal == cfg.ica_view_reached(s.stage2, s.ica_visible_length_mm)
        assert s.bifurcation_visible == cfg.bifurcation_reached(s.stage1)
        reached += s.ica_longitudinal
    assert 0 < reached < len(poses)
    # A stricter length makes fewer views count, through the same single definition.
    longest = max(score_view(anat, T, cfg).ica_visible_length_mm for T in poses)
    strict = ViewScoring(ica_reached_length_mm=longest + 0.5)
    assert not any(score_view(anat, T, strict).ica_longitudinal for T in poses)
