"""Full closed-loop scan speed: real-time factor and the split physics / control / rendering.

A scan of ~120 decisions (1 kHz impedance control, a B-mode frame per decision) on one core.
Prints a table; the figure of merit is simulated seconds per wall second (target >= 10).
``control`` is the controller's tick (Pinocchio terms + the compiled law), ``physics`` the rest
of the 1 kHz loop (``mj_step``, the Python tick loop, the 100 Hz force trace), ``render`` the
B-mode frames, ``scoring`` the ground-truth view scores, ``other`` everything else in ``step``.

    .venv/bin/python bench/bench_env.py [--decisions 120] [--repeats 2]
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from ultrahit.anatomy import Subject  # noqa: E402
from ultrahit.env import ScanEnv  # noqa: E402


def one_scan(env: ScanEnv, decisions: int) -> dict[str, float]:
    env.reset(Subject.standard(), "good", seed=0)
    for k in env.timing:
        env.timing[k] = 0.0
    # A scan-like action mix: mostly routine, some corrections, a stage switch half way.
    rng = np.random.default_rng(0)
    ctrl_s = phys_s = 0.0
    robot = env.robot
    # Measure the control share by timing the controller inside the robot's loop.
    compute = robot.controller.compute

    def timed_compute(*args, _c=compute):
        nonlocal ctrl_s
        t = time.perf_counter()
        out = _c(*args)
        ctrl_s += time.perf_counter() - t
        return out

    robot.controller.compute = timed_compute
    t0 = time.perf_counter()
    try:
        for i in range(decisions):
            if i == decisions // 2:
                env.step("stop")
            routine = "forward" if i < decisions // 2 else "yaw+"
            act = routine if rng.random() < 0.8 else str(rng.choice(["left", "right", "roll+", "roll-"]))
            env.step(act)
    finally:
        robot.controller.compute = compute
    wall = time.perf_counter() - t0
    loop = env.timing["physics_control_s"]
    phys_s = loop - ctrl_s
    return {"wall_s": wall, "sim_s": env.t, "rtf": env.t / wall, "physics_s": phys_s, "control_s": ctrl_s,
            "render_s": env.timing["render_s"], "scoring_s": env.timing["scoring_s"],
            "other_s": wall - loop - env.timing["render_s"] - env.timing["scoring_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--decisions", type=int, default=120)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    env = ScanEnv()
    runs = [one_scan(env, args.decisions) for _ in range(args.repeats)]
    best = max(runs, key=lambda r: r["rtf"])
    print(f"full scan: {args.decisions} decisions, {best['sim_s']:.1f} s simulated, best of {args.repeats}")
    print(f"{'part':12s} {'wall s':>8s} {'share':>7s} {'us/tick':>8s}")
    ticks = best["sim_s"] * 1000.0
    for k in ("physics_s", "control_s", "render_s", "scoring_s", "other_s"):
        print(f"{k[:-2]:12s} {best[k]:8.2f} {best[k] / best['wall_s']:7.1%} {best[k] / ticks * 1e6:8.1f}")
    print(f"{'total':12s} {best['wall_s']:8.2f} {1:7.0%} {best['wall_s'] / ticks * 1e6:8.1f}")
    print(f"real-time factor: {best['rtf']:.1f}x (target >= 10x); all runs: "
          + ", ".join(f"{r['rtf']:.1f}x" for r in runs))


if __name__ == "__main__":
    main()
