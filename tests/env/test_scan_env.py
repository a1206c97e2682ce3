"""ScanEnv behaviour that policies, the expert and the console rely on."""
import hashlib
import weakref

import numpy as np
import pytest

from ultrahit.anatomy import ANATOMY_CACHE, AnatomyCacheConfig, Subject
from ultrahit.env import EnvConfig, MotionEvent, MotionSchedule, ScanEnv
from ultrahit.rollout.scan import _motion_loop, classify_failure


@pytest.fixture(scope="module")
def env():
    return ScanEnv()


@pytest.fixture(scope="module")
def subject():
    return Subject.standard()


def test_reset_presses_the_probe_on_the_neck_and_sees_the_cca(env, subject):
    obs, info = env.reset(subject, "good", seed=1)
    assert obs["image"].shape == (256, 256) and obs["image"].dtype == np.uint8
    assert obs["stage"] == 1 and obs["time"] == 0.0
    assert 1.5 < info["contact_force_n"] < 8.0
    assert "CCA" in info["vessels_in_view"] and not info["lost"]
    # Observations hold only what a real robot has.
    assert set(obs) == {"image", "force_torque", "pose", "time", "stage", "total_force_n"}
    assert obs["pose"].shape == (7,) and obs["force_torque"].shape == (6,)


def test_forward_moves_cranially_and_stop_switches_stage(env, subject):
    obs, info = env.reset(subject, "good", seed=1)
    x0 = info["T_patient_probe"][0, 3]
    for _ in range(3):
        obs, info = env.step("forward")
    assert 0.0015 < info["T_patient_probe"][0, 3] - x0 < 0.0045
    assert obs["time"] == pytest.approx(3 * 0.667)
    assert len(info["force_trace"]) > 10
    obs, info = env.step("stop")
    assert obs["stage"] == 2 and not info["done"] and obs["time"] == pytest.approx(3 * 0.667)
    obs, info = env.step("stop")
    assert info["done"] and info["reason"] == "stopped"
    with pytest.raises(RuntimeError, match="reset"):
        env.step("forward")


def test_unknown_action_lists_valid_ones_and_moves_nothing(env, subject):
    obs, info = env.reset(subject, "good", seed=1)
    T0 = info["T_patient_probe"]
    with pytest.raises(ValueError, match="forward.*yaw-"):
        env.step("sideways")
    with pytest.raises(ValueError):
        env.step(12)
    assert env.steps == 0
    assert np.allclose(env.probe_pose_patient(), T0, atol=1e-4)


def test_hold_between_decisions_keeps_the_probe_and_the_scan_clock(env, subject):
    obs, info = env.reset(subject, "good", seed=1)
    env.step("forward")
    T0, t0 = env.probe_pose_patient(), env.t
    env.hold(1500)  # 1.5 s of an operator thinking
    assert env.t == t0
    assert np.linalg.norm(env.probe_pose_patient()[:3, 3] - T0[:3, 3]) < 5e-4  # settles the last step
    assert env.begin_step("forward") is None
    with pytest.raises(RuntimeError, match="executing"):
        env.hold(10)
    env.advance(10_000)
    env.finish_step()


def test_same_seed_same_scan(subject):
    a, b = ScanEnv(), ScanEnv()
    oa, ia = a.reset(subject, "poor", seed=7)
    ob, ib = b.reset(subject, "poor", seed=7)
    for act in ("right", "yaw+"):
        oa, ia = a.step(act)
        ob, ib = b.step(act)
    assert np.array_equal(oa["image"], ob["image"])
    assert np.allclose(ia["T_patient_probe"], ib["T_patient_probe"])


def test_a_scan_does_not_depend_on_the_episodes_the_env_ran_before(subject):
    """A worker process reuses its environment (Table I, generation, DAgger): a scan must give
    the same frames as in a fresh one, or results depend on which worker ran what."""
    def scan(env: ScanEnv, render_seed: int | None = None) -> list[np.ndarray]:
        obs, _ = env.reset(subject, "poor", motion="moderate", seed=7, render_seed=render_seed)
        frames = [obs["image"]]
        for act in ("right", "yaw+", "forward"):
            frames.append(env.step(act)[0]["image"])
        return frames

    def used(first_seed: int) -> ScanEnv:
        env = ScanEnv()
        env.reset(subject, "good", seed=first_seed)  # builds the renderer with first_seed
        for act in ("forward", "left", "forward", "back", "yaw-"):
            env.step(act)
        return env

    fresh = scan(ScanEnv())
    same = used(7)  # a kept renderer (same seed) restarts its noise cycle at every reset
    assert all(np.array_equal(a, b) for a, b in zip(scan(same), fresh))
    assert all(np.array_equal(a, b) for a, b in zip(scan(same), fresh))
    other = used(5)  # render_seed rebuilds a renderer of another seed; None keeps it
    assert all(np.array_equal(a, b) for a, b in zip(scan(other, render_seed=7), fresh))
    assert other.renderer.seed == 7 and not np.array_equal(scan(used(5))[0], fresh[0])


def test_a_subject_let_go_gives_the_same_scan_when_chosen_again(subject):
    """A day on dozens of subjects keeps only a few anatomies in memory: one let go is
    voxelised again when its subject comes back, and must scan exactly as it did."""
    before = ANATOMY_CACHE.configure(AnatomyCacheConfig(max_subjects=1))
    try:
        env, other = ScanEnv(), Subject.sample(20250, subject_id="let-go")  # a subject no other test holds

        def scan() -> list[tuple[dict, dict]]:
            out = [env.reset(other, "poor", seed=3)]
            out += [env.step(act) for act in ("right", "yaw+", "forward")]
            return out

        first = scan()
        grid = hashlib.sha1(env.anatomy.grid.labels.tobytes()).hexdigest()
        built = weakref.ref(env.anatomy)
        env.reset(subject, "good", seed=0)  # another subject: the first one's anatomy is let go
        assert built() is None and other.fingerprint() not in ANATOMY_CACHE.alive()
        again = scan()
        assert hashlib.sha1(env.anatomy.grid.labels.tobytes()).hexdigest() == grid
        for (oa, ia), (ob, ib) in zip(first, again):
            assert np.array_equal(oa["image"], ob["image"])
            for key in ("force_torque", "pose"):
                assert np.array_equal(oa[key], ob[key]), key
            assert np.array_equal(ia["T_patient_probe"], ib["T_patient_probe"])
            assert ia["scores"] == ib["scores"] and ia["contact_force_n"] == ib["contact_force_n"]
    finally:
        ANATOMY_CACHE.configure(before)


def test_patient_motion_moves_the_neck_under_the_probe(env, subject):
    ev = MotionEvent(stage=1, after_steps=0, shift_mm=(0.0, 6.0, 0.0), rotate_deg=(0.0, 0.0, 0.0), duration_s=0.5)
    obs, info = env.reset(subject, "good", motion=MotionSchedule([ev]), seed=1)
    y0 = info["T_patient_probe"][1, 3]
    obs, info = env.step("forward")
    assert np.allclose(info["T_world_patient"][:3, 3] - env._T_wp0[:3, 3],
                       env._T_wp0[:3, :3] @ np.array([0, 0.006, 0]), atol=1e-6)
    # In the patient frame the probe has slid medially relative to the neck (it is compliant).
    assert info["T_patient_probe"][1, 3] < y0 - 0.002


def test_timeout_ends_the_episode(subject):
    env = ScanEnv(EnvConfig(max_scan_time_s=2.0))
    env.reset(subject, "good", seed=0)
    info = None
    for _ in range(4):
        _, info = env.step("forward")
        if info["done"]:
            break
    assert info["done"] and info["truncated"] and info["reason"] == "timeout"


def test_bad_reset_arguments_are_rejected(env, subject):
    with pytest.raises(ValueError, match="good.*poor"):
        env.reset(subject, "sideways")
    with pytest.raises(ValueError, match="motion"):
        env.reset(subject, "good", motion="earthquake")
    with pytest.raises(ValueError, match="Subject"):
        env.reset("S0001")


def test_failure_classes():
    assert _motion_loop(["left", "right", "left", "right", "left", "right"])
    assert not _motion_loop(["forward"] * 10)
    assert classify_failure({"reason": "timeout", "view": None}, ["forward"] * 3, False, False) == "timeout"
    assert classify_failure({}, [], True, False) == "complete deviation"
    assert classify_failure({}, [], False, True) is None



def test_the_bed_moves_with_the_patient(env, subject):
    # Patient motion moves the neck by up to ~15 mm at its ends; a bed fixed in the world let
    # large necks sink 22 mm into it. It rides on the patient frame, so the gap stays.
    import mujoco

    from ultrahit.robot.scene import bed_centre

    ev = MotionEvent(stage=1, after_steps=0, shift_mm=(2.0, -3.0, -6.0), rotate_deg=(6.0, 2.0, -4.0), duration_s=0.5)
    env.reset(subject, "good", motion=MotionSchedule([ev]), seed=1)
    _, info = env.step("forward")
    r = env.robot
    bed = mujoco.mj_name2id(r.model, mujoco.mjtObj.mjOBJ_GEOM, "bed")
    T = info["T_world_patient"]
    assert not np.allclose(T, env._T_wp0)
    np.testing.assert_allclose(r.data.geom_xpos[bed], T[:3, :3] @ bed_centre(r.scene.config) + T[:3, 3], atol=1e-9)
    np.testing.assert_allclose(r.data.geom_xmat[bed].reshape(3, 3), T[:3, :3], atol=1e-9)
    assert bed not in r.scene.patient_geoms  # the bed is not the patient: no force on it counts
