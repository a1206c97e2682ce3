"""Can the labelling expert recover from states far off its own path? (DAgger needs it.)

From each subject's good start pose, the probe is displaced the way a drifting policy leaves it
(far off the CCA, tilted, rotated, pressed too hard, or all at once) and the deterministic
labelling expert (``ExpertConfig.labelling()``) scans from there. Prints a markdown table (success,
Final-ICA per perturbation, decisions) and writes ``expert_recovery.png`` with the image-plane
offset and contact force over the first decisions of each recovery.

    .venv/bin/python scripts/expert_recovery.py --split train --subjects 10 --out reports/expert_recovery
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ultrahit.anatomy import Population
from ultrahit.env import EnvConfig, ScanEnv
from ultrahit.env.conditions import perturb_in_probe_frame, start_pose
from ultrahit.policies.expert import Expert, ExpertConfig
from ultrahit.rollout.scan import run_scan

# name -> (shift in the probe frame, mm; roll/pitch/yaw, degrees; press force, N)
PERTURBATIONS = {
    "15 mm off the vessel": ((0, 15, 0), (0, 0, 0), 4.0),
    "tilted 15 deg": ((0, 0, 0), (15, 0, 0), 4.0),
    "rotated 25 deg": ((0, 0, 0), (0, 0, 25), 4.0),
    "pressed to 9.5 N": ((0, 0, 0), (0, 0, 0), 9.5),
    "all at once": ((0, -12, 0), (8, 8, 15), 9.0),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--split", default="train", choices=["train", "val", "test"])
    ap.add_argument("--subjects", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path("reports/expert_recovery"))
    a = ap.parse_args(argv)
    pop = Population()
    ids = pop.split(a.split)[: a.subjects]
    rows, traces = [], {}
    for name, (shift, rpy, press) in PERTURBATIONS.items():
        env = ScanEnv(EnvConfig(press_force_n=press))
        ok = steps = 0
        for i, sid in enumerate(ids):
            subj = pop.subject(sid)
            env.reset(subj, seed=i)
            T = perturb_in_probe_frame(start_pose(env.anatomy, "good", np.random.default_rng(i)),
                                       np.array(shift, float) * 1e-3, np.radians(rpy))
            trace: list[tuple[float, float]] = []

            def on_step(obs, info, dec, trace=trace):
                trace.append((float(info["pose_error"][1][1]), float(info["contact_force_n"])))
            res = run_scan(env, Expert(ExpertConfig.labelling()), subj, T, None, seed=i, on_step=on_step)
            ok += res.final_ica
            steps += res.steps
            if i == 0:
                traces[name] = trace
        rows.append({"perturbation": name, "scans": len(ids), "final_ica": ok, "mean_decisions": steps / len(ids)})
        print(f"{name}: {ok}/{len(ids)} Final-ICA", file=sys.stderr)
    a.out.mkdir(parents=True, exist_ok=True)
    md = ["| perturbation from the good start | scans | Final-ICA | decisions, mean |", "|---|---|---|---|"]
    md += [f"| {r['perturbation']} | {r['scans']} | {r['final_ica']}/{r['scans']} | {r['mean_decisions']:.0f} |"
           for r in rows]
    (a.out / "expert_recovery.md").write_text("\n".join(md) + "\n")
    (a.out / "expert_recovery.json").write_text(json.dumps(rows, indent=2))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name, tr in traces.items():
        tr = np.array(tr[:60])
        axes[0].plot(np.abs(tr[:, 0]), label=name)
        axes[1].plot(tr[:, 1], label=name)
    axes[0].set(title=f"{ids[0]}: lateral error to the stage-1 target (d2)", xlabel="decision", ylabel="|d2|")
    axes[1].set(title="contact force", xlabel="decision", ylabel="N")
    axes[1].axhspan(2.0, 6.5, color="g", alpha=0.1, label="expert's band")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(a.out / "expert_recovery.png", dpi=110)
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
