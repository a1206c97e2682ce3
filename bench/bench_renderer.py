#!/usr/bin/env python
"""B-mode renderer throughput on ONE core along a moving scan path.

    .venv/bin/python bench/bench_renderer.py                  # 9L preset, 256x256
    .venv/bin/python bench/bench_renderer.py --preset fast --passes 5

The path is what stage 1 and stage 2 of a scan do: a transverse sweep up the CCA to just past
the bifurcation (probe on the skin, beam along the skin normal, 0.25 mm steps), then a +Yaw
rotation of 90 degrees at the bifurcation (1 degree steps), with the force wandering around
3 N so the jugular vein's compression changes. Poses are computed before timing. The first
pass is "cold" (it fills the renderer's jugular-vein cache for the levels and slabs it
visits); later passes are the steady state a closed-loop scan sees. Prints a table: frames/s
and ms/frame, split by pipeline stage, and an uncontended estimate (each frame's fastest time
over the warm passes) for machines shared with other work.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from ultrahit.anatomy import Subject, transverse_view  # noqa: E402
from ultrahit.ultrasound import ProbeSpec, UltrasoundRenderer  # noqa: E402


def scan_path(anat, sweep_step_m: float = 2.5e-4, yaw_step_deg: float = 1.0) -> list[tuple[np.ndarray, float]]:
    """Poses and forces of a transverse sweep up the CCA followed by a yaw rotation."""
    cca = anat.vessels["CCA"]
    s_end = cca.length + 0.004  # a little past the bifurcation, onto the ICA/ECA
    s_values = np.arange(max(cca.length - 0.035, 0.0), s_end, sweep_step_m)
    ica = anat.vessels["ICA"]
    poses: list[tuple[np.ndarray, float]] = []
    for i, s in enumerate(s_values):
        target = cca.point_at(s) if s <= cca.length else ica.point_at(s - cca.length)
        poses.append((transverse_view(anat, target), 3.0 + 0.6 * np.sin(i / 9.0)))
    T_end = poses[-1][0]
    for k, deg in enumerate(np.arange(yaw_step_deg, 90.0 + 1e-9, yaw_step_deg)):
        a = np.radians(deg)
        Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        T = T_end.copy()
        T[:3, :3] = T_end[:3, :3] @ Rz
        poses.append((T, 3.0 + 0.6 * np.sin(k / 7.0)))
    return poses


def run_pass(renderer: UltrasoundRenderer,
             path: list[tuple[np.ndarray, float]]) -> tuple[float, np.ndarray, dict[str, float]]:
    """Render the path once; returns (seconds, per-frame ms, mean stage ms)."""
    stage_sum: dict[str, float] = {}
    per_frame = np.empty(len(path))
    t_start = time.perf_counter()
    for i, (T, force) in enumerate(path):
        t0 = time.perf_counter()
        renderer.render(T, force_n=force)
        per_frame[i] = (time.perf_counter() - t0) * 1e3
        for k, v in renderer.stage_ms.items():
            stage_sum[k] = stage_sum.get(k, 0.0) + v
    total = time.perf_counter() - t_start
    return total, per_frame, {k: v / len(path) for k, v in stage_sum.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="ge_9l", help="probe preset: ge_9l (default), fast, high_res")
    ap.add_argument("--passes", type=int, default=3, help="timed passes over the path (first is cold)")
    ap.add_argument("--subject-seed", type=int, default=None, help="population subject seed (default: standard)")
    args = ap.parse_args()
    if args.passes < 1:
        raise SystemExit("--passes must be >= 1")
    cv2.setNumThreads(1)

    subject = Subject.standard() if args.subject_seed is None else Subject.sample(args.subject_seed)
    t0 = time.perf_counter()
    anat = subject.anatomy()
    t1 = time.perf_counter()
    probe = ProbeSpec.preset(args.preset)
    renderer = UltrasoundRenderer(anat, probe, seed=0)
    t2 = time.perf_counter()
    path = scan_path(anat)

    print(f"subject {subject.subject_id}; probe {probe.name}: {probe.n_lines} lines x {probe.axial_samples} "
          f"samples x {probe.n_elevation_planes} planes -> {probe.image_size[0]}x{probe.image_size[1]} image")
    print(f"anatomy build {t1 - t0:.2f} s, renderer init {t2 - t1:.2f} s, path {len(path)} frames "
          f"(sweep + 90 deg yaw); cv2 threads {cv2.getNumThreads()}, OMP threads {os.environ['OMP_NUM_THREADS']}")
    results = [run_pass(renderer, path) for _ in range(args.passes)]
    stages = list(results[0][2])
    header = f"{'pass':<6}{'frames/s':>10}{'ms/frame':>10}{'p50':>8}{'p95':>8}{'max':>8}  " + "".join(
        f"{s:>12}" for s in stages
    )
    print()
    print(header)
    print("-" * len(header))
    for i, (total, per, st) in enumerate(results):
        name = "cold" if i == 0 else f"warm{i}"
        print(
            f"{name:<6}{len(path) / total:>10.1f}{per.mean():>10.2f}{np.percentile(per, 50):>8.2f}"
            f"{np.percentile(per, 95):>8.2f}{per.max():>8.2f}  " + "".join(f"{st[s]:>12.3f}" for s in stages)
        )
    warm = results[1:] or results
    best = max(warm, key=lambda r: len(path) / r[0])
    # On a shared machine other processes steal time from single frames; each frame's fastest
    # time over the warm passes estimates what one uncontended core does.
    floor_ms = np.min(np.stack([r[1] for r in warm]), axis=0)
    print()
    print(f"steady state (best warm pass): {len(path) / best[0]:.1f} frames/s, {best[1].mean():.2f} ms/frame "
          f"(target >= 300 frames/s at 256x256 on one core)")
    print(f"uncontended estimate (each frame's fastest warm time): {1e3 / floor_ms.mean():.1f} frames/s, "
          f"{floor_ms.mean():.2f} ms/frame")


if __name__ == "__main__":
    main()
