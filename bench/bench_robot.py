"""Benchmark of the simulated robot: microseconds per 1 kHz tick and real-time factor.

Run:  .venv/bin/python bench/bench_robot.py [--ticks 3000] [--repeats 3] [--actions 30]

The probe presses ~2 N on the straight test neck (radius 60 mm) so contacts are active, as
during a scan. Each figure is the best of ``--repeats`` runs (the machine may be shared).
"alone" rows time one stage in a tight loop; "in loop" rows time the same stages interleaved
as in ``SimRobot.step`` (each is slower there: the two libraries evict each other's caches).
The force reflex's check (the constraint force on the probe, read every 10 ticks) is timed per
call; ``SimRobot.step`` includes it.
Rows are given for the default 1 ms period and for ``SceneConfig(timestep_s=0.002)``.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ultrahit.robot import SceneConfig, SimConfig, SimRobot, default_T_world_patient  # noqa: E402

NECK = [((-0.02, 0.0, 0.0), (0.14, 0.0, 0.0), 0.06)]


def skin_pose(x_p: float = 0.06, angle_deg: float = 45.0, lift_m: float = 0.0) -> np.ndarray:
    """Transverse probe pose on the right anterolateral skin of the test neck (world)."""
    a = np.radians(angle_deg)
    n = np.array([0.0, np.cos(a), np.sin(a)])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([[1.0, 0.0, 0.0], np.cross(-n, [1.0, 0.0, 0.0]), -n])
    T[:3, 3] = np.array([x_p, 0.0, 0.0]) + n * (0.06 + lift_m)
    return default_T_world_patient() @ T


def best_of(fn, repeats: int) -> float:
    """Best wall time (s) of ``repeats`` calls of ``fn``."""
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def measure(timestep_s: float, ticks: int, repeats: int, n_actions: int) -> list[tuple[str, float, float]]:
    """Rows (stage, us per tick, real-time factor) for one physics/control period."""
    robot = SimRobot(NECK, config=SimConfig(scene=SceneConfig(timestep_s=timestep_s)))
    T = skin_pose()
    robot.reset(T)
    press = T.copy()
    press[:3, 3] += T[:3, 2] * 0.004  # 4 mm equilibrium offset into the skin: ~2 N
    robot.set_equilibrium(press)
    robot.step(int(1.5 / timestep_s))
    n = ticks
    ctrl, q, dq, u = robot.controller, robot.data.qpos[:7], robot.data.qvel[:7], robot.data.ctrl
    m = robot.model
    dt_ms = timestep_s * 1e3

    def physics() -> None:
        d = copy.copy(robot.data)  # physics alone, torques frozen at the last command
        for _ in range(n):
            mujoco.mj_step(m, d)

    def control() -> None:
        for _ in range(n):
            ctrl.compute(q, dq, u)

    split = [float("inf"), float("inf")]

    def in_loop() -> None:  # the same loop as SimRobot.step, timed part by part
        d, pc = robot.data, time.perf_counter
        a = b = 0.0
        for _ in range(n):
            t0 = pc()
            ctrl.compute(q, dq, u)
            t1 = pc()
            mujoco.mj_step(m, d)
            t2 = pc()
            a, b = a + t1 - t0, b + t2 - t1
        split[:] = [min(split[0], a), min(split[1], b)]

    t_phys = best_of(physics, repeats) / n * 1e6
    t_ctrl = best_of(control, repeats) / n * 1e6
    best_of(in_loop, repeats)
    t_tot = best_of(lambda: robot.step(n), repeats) / n * 1e6
    names = ["forward", "yaw+", "down", "up", "back", "yaw-"]

    def actions() -> None:
        for k in range(n_actions):
            robot.execute_action(names[k % len(names)])

    def force_check() -> None:  # what the 100 Hz force reflex reads every 10 ticks
        for _ in range(n // 10):
            robot._force_reflex()  # pressing ~2 N: reads the force, acts on nothing

    t_force = best_of(force_check, repeats) / (n // 10) * 1e6
    t_act = best_of(actions, repeats)
    sim_s = n_actions * 0.667
    act_ticks = sim_s / timestep_s
    tag = f"[{dt_ms:g} ms]"
    return [
        (f"{tag} physics alone (mj_step)", t_phys, dt_ms * 1e3 / t_phys),
        (f"{tag} control alone (impedance + Pinocchio)", t_ctrl, dt_ms * 1e3 / t_ctrl),
        (f"{tag} in loop: control", split[0] / n * 1e6, float("nan")),
        (f"{tag} in loop: physics", split[1] / n * 1e6, float("nan")),
        (f"{tag} force reflex's check (per check, 100 Hz)", t_force, float("nan")),
        (f"{tag} total SimRobot.step", t_tot, dt_ms * 1e3 / t_tot),
        (f"{tag} execute_action x{n_actions}", t_act / act_ticks * 1e6, sim_s / t_act),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--actions", type=int, default=30)
    args = ap.parse_args()
    rows = measure(0.001, args.ticks, args.repeats, args.actions)
    rows += measure(0.002, args.ticks // 2, args.repeats, args.actions)
    print(f"{'stage':48s} {'us/tick':>9s} {'x real time':>12s}")
    for name, us, rtf in rows:
        print(f"{name:48s} {us:9.1f} {'' if rtf != rtf else f'{rtf:12.1f}':>12s}")
    t_scan = rows[6][1] * 80_000 * 1e-6
    print(f"full scan at 1 kHz (~120 decisions, 80k ticks): {t_scan:.1f} s wall for 80 s simulated")


if __name__ == "__main__":
    main()
