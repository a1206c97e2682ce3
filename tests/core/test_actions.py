"""The 12 discrete probe-frame actions: identities, lookup, and what they do to a pose."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ultrahit.core.actions import (
    ACTIONS,
    NUM_ACTIONS,
    ActionConfig,
    action_by_key,
    apply_action,
    get_action,
)

#: UltraBot's keyboard (Jiang et al. 2025), with this project's sign choice for 8/5 and 6/4.
ULTRABOT_KEYS = {"u": "up", "i": "forward", "o": "down", "j": "left", "k": "back", "l": "right",
                 "9": "yaw+", "7": "yaw-", "8": "pitch+", "5": "pitch-", "6": "roll+", "4": "roll-"}


def _pose() -> np.ndarray:
    """An arbitrary non-trivial pose, so probe-frame and world-frame motions differ."""
    c, s = math.cos(0.7), math.sin(0.7)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    T[:3, 3] = [0.4, -0.1, 0.25]
    return T


def test_twelve_actions_with_stable_unique_ids() -> None:
    assert NUM_ACTIONS == 12
    assert [a.index for a in ACTIONS] == list(range(12))
    assert len({a.name for a in ACTIONS}) == 12
    assert len({a.key for a in ACTIONS}) == 12
    assert [a.name for a in ACTIONS[:6]] == ["forward", "back", "right", "left", "down", "up"]


def test_keys_follow_ultrabot_keyboard() -> None:
    for key, name in ULTRABOT_KEYS.items():
        assert action_by_key(key).name == name
        assert get_action(key).name == name


def test_lookup_by_name_index_key_and_action() -> None:
    yaw = get_action("yaw+")
    assert get_action(10) is yaw
    assert get_action(np.int64(10)) is yaw
    assert get_action("9") is yaw
    assert get_action(" YAW+ ") is yaw
    assert get_action(yaw) is yaw


@pytest.mark.parametrize("bad", ["sideways", 12, -1, "x", 3.0, None, True])
def test_unknown_action_raises_and_lists_valid_ones(bad: object) -> None:
    with pytest.raises(ValueError) as err:
        get_action(bad)  # type: ignore[arg-type]
    msg = str(err.value)
    assert "forward" in msg and "yaw-" in msg


def test_unknown_key_raises() -> None:
    with pytest.raises(ValueError, match="valid keys"):
        action_by_key("x")  # UltraBot's stop key is not a motion


def test_opposites_undo_each_other() -> None:
    for a in ACTIONS:
        assert a.opposite.opposite is a
        assert a.opposite.axis == a.axis and a.opposite.kind == a.kind and a.opposite.sign == -a.sign
        np.testing.assert_allclose(a.delta() @ a.opposite.delta(), np.eye(4), atol=1e-15)


def test_translations_move_along_probe_axes() -> None:
    T = _pose()
    for name, axis, sign in [("forward", 0, 1), ("back", 0, -1), ("right", 1, 1), ("left", 1, -1),
                             ("down", 2, 1), ("up", 2, -1)]:
        T2 = apply_action(T, name)
        np.testing.assert_allclose(T2[:3, 3] - T[:3, 3], sign * 0.001 * T[:3, axis], atol=1e-15)
        np.testing.assert_allclose(T2[:3, :3], T[:3, :3], atol=1e-15)


def test_rotations_turn_about_probe_axes_through_the_face_centre() -> None:
    T = _pose()
    T2 = apply_action(T, "yaw+")
    np.testing.assert_allclose(T2[:3, 3], T[:3, 3], atol=1e-15)  # the face centre stays put
    R_rel = T[:3, :3].T @ T2[:3, :3]
    a = math.radians(2.0)
    # +yaw is a positive (right-handed) rotation about probe z
    np.testing.assert_allclose(R_rel, [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]],
                               atol=1e-15)
    for name, axis in [("roll+", 0), ("pitch+", 1), ("yaw+", 2)]:
        R_rel = T[:3, :3].T @ apply_action(T, name)[:3, :3]
        np.testing.assert_allclose(R_rel[:, axis], np.eye(3)[axis], atol=1e-15)  # axis is fixed
        angle = math.acos((np.trace(R_rel) - 1) / 2)
        assert angle == pytest.approx(a, abs=1e-12)


def test_custom_step_sizes() -> None:
    cfg = ActionConfig(translation_step_m=0.0025, rotation_step_deg=5.0)
    T = _pose()
    assert np.linalg.norm(apply_action(T, "down", cfg)[:3, 3] - T[:3, 3]) == pytest.approx(0.0025)
    R_rel = T[:3, :3].T @ apply_action(T, "pitch-", cfg)[:3, :3]
    assert math.degrees(math.acos((np.trace(R_rel) - 1) / 2)) == pytest.approx(5.0)
    assert R_rel[0, 2] < 0  # pitch- is a negative rotation about probe y


@pytest.mark.parametrize("kw", [{"translation_step_m": 0.0}, {"translation_step_m": float("nan")},
                                {"rotation_step_deg": -2.0}, {"rotation_step_deg": float("inf")}])
def test_invalid_step_sizes_raise(kw: dict) -> None:
    with pytest.raises(ValueError):
        ActionConfig(**kw)


def test_apply_action_rejects_bad_pose() -> None:
    T = _pose()
    T[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        apply_action(T, "forward")
    with pytest.raises(ValueError):
        apply_action(np.eye(3), "forward")
