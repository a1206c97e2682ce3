"""How the simulated skin presses, and how closely the physics skin follows the imaged one.

    .venv/bin/python scripts/check_skin_contact.py stiffness [--curvature 0 3] [--capsules 8 16]
    .venv/bin/python scripts/check_skin_contact.py offset [--split test]

``stiffness``: a transverse probe at 45 deg on the right neck (radius 60 mm), equilibrium 3 mm
under the skin, at nine heights along the neck; prints the indentation (from the anatomy's
skin), the contact force and their ratio for necks of the given curvatures and capsule counts,
after the reference: one straight capsule. A chain of capsules should press like it on a
straight neck.

``offset``: the physics neck is a chain of capsules around the bent axis; the anatomy (and so
the renderer and the scoring) uses circles in x-slices. Prints, over a split's subjects, how far
the capsule union's surface lies from the anatomy's skin under the probe face at the stage-2
target view (positive: the physics skin stands proud).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ultrahit.anatomy import Population  # noqa: E402
from ultrahit.anatomy.geometry import NeckShape  # noqa: E402
from ultrahit.robot import SimRobot, default_T_world_patient  # noqa: E402


def _union_depth(p: np.ndarray, capsules: list) -> float:
    """Depth of point ``p`` inside the union of capsules (m, > 0 inside)."""
    best = -math.inf
    for a, b, r in capsules:
        ab = b - a
        u = float(np.clip((p - a) @ ab / max(ab @ ab, 1e-18), 0.0, 1.0))
        best = max(best, r - float(np.linalg.norm(p - (a + u * ab))))
    return best


def stiffness(curvatures: list[float], capsule_counts: list[int]) -> None:
    T_wp = default_T_world_patient()
    print(f"{'curvature 1/m':>13s} {'capsules':>8s}  N/mm at x = 20..120 mm (9 heights)        min   max")
    for curv, n in [(0.0, 1)] + [(c, k) for c in curvatures for k in capsule_counts]:
        neck = NeckShape(radius=0.06, curvature=curv)
        robot = SimRobot(neck.capsules(n))
        ratios = []
        for x in np.linspace(0.02, 0.12, 9):
            a = math.radians(45.0)
            sp = neck.surface_point(float(x), a)
            nrm = neck.normal(sp[None])[0]
            ex = np.array([1.0, 0.0, 0.0]) - nrm * nrm[0]
            ex /= np.linalg.norm(ex)
            T = np.eye(4)
            T[:3, :3] = np.column_stack([ex, np.cross(-nrm, ex), -nrm])
            T[:3, 3] = sp + nrm * 0.001
            T = T_wp @ T
            robot.reset(T)
            eq = T.copy()
            eq[:3, 3] += T[:3, 2] * 0.004  # 3 mm under the skin
            robot.set_equilibrium(eq)
            robot.step(1500)
            tip = np.linalg.inv(T_wp) @ robot.probe_pose()
            depth_mm = -float(neck.signed_distance(tip[:3, 3][None])[0]) * 1e3
            ratios.append(robot.contact_force() / max(depth_mm, 1e-6))
        r = np.array(ratios)
        label = "reference" if n == 1 else ""
        print(f"{curv:13.1f} {n:8d}  {' '.join(f'{v:4.2f}' for v in r)}  {r.min():4.2f}  {r.max():4.2f}  {label}")


def offset(split: str) -> None:
    from ultrahit.env.scoring import ica_target_view

    pop = Population()
    rows = []
    for sid in pop.split(split):
        anat = pop.subject(sid).anatomy()
        caps = anat.skin_capsules()
        T = ica_target_view(anat)
        worst = 0.0
        for y in np.linspace(-0.02, 0.02, 9):  # along the 40 mm array
            p = T[:3, 3] + T[:3, 1] * y
            _, ang = anat.neck.polar(p[None])
            skin = anat.neck.surface_point(float(p[0]), float(ang[0]))
            off = _union_depth(skin, caps)
            worst = off if abs(off) > abs(worst) else worst
        rows.append((sid, anat.neck.curvature, worst * 1e3))
    w = np.abs([r[2] for r in rows])
    print(f"{split} subjects ({len(rows)}): |physics skin - imaged skin| under the stage-2 target probe face: "
          f"median {np.median(w):.2f} mm, 90th percentile {np.percentile(w, 90):.2f} mm, max {w.max():.2f} mm")
    for sid, curv, off in sorted(rows, key=lambda r: -abs(r[2]))[:3]:
        print(f"  {sid}: neck curvature {curv:.2f} 1/m, {off:+.2f} mm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    s = sub.add_parser("stiffness", help="force per indentation along the neck")
    s.add_argument("--curvature", type=float, nargs="+", default=[0.0, 3.0])
    s.add_argument("--capsules", type=int, nargs="+", default=[8], help="capsules per neck (>= 2)")
    o = sub.add_parser("offset", help="physics skin vs imaged skin under the target views")
    o.add_argument("--split", choices=["train", "val", "test"], default="test")
    args = ap.parse_args()
    if args.what == "stiffness":
        stiffness(args.curvature, args.capsules)
    else:
        offset(args.split)


if __name__ == "__main__":
    main()
