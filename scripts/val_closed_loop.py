"""Closed loop of the ``ultrahit`` policy on val subjects under runtime options: the check that
chose the loop escape and the stage-2 stop threshold (never test subjects). ``--policy
ultrahit-state`` runs the same scans with the privileged decision-ceiling policy (a run of
``--preset state``; ``--state-noise '{"s1_lateral_mm": 1.5}'`` adds estimation noise; on a
composed run, ``--perceived own-stage`` takes those features from its perception's estimate
and the rest exact: what each estimate's error costs closed loop).

Same scans as a DAgger round's val check (seed 7919, every start x motion condition), on val
subjects ``--offset`` .. ``--offset + --subjects - 1``; prints one JSON line (Final-ICA,
Pass-ICA, failure classes, scan time, corrections) and writes the per-scan records.

    python scripts/val_closed_loop.py RUN --out val.json [--option loop_escape_steps=6 ...]
        [--subjects 8] [--offset 0] [--workers 2] [--policy ultrahit-state [--perceived all,-s2_dx]]
"""
from __future__ import annotations

import argparse
import collections
import json

import numpy as np

from ultrahit.anatomy import Population
from ultrahit.closed_loop.dagger.evaluate import val_scans
from ultrahit.closed_loop.dagger.rollout import CONDITIONS
from ultrahit.evaluation.table1.run import parse_options


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="run folder (`ultrahit train` or a DAgger round-KK)")
    ap.add_argument("--out", required=True, help="per-scan JSON")
    ap.add_argument("--option", action="append", default=[], metavar="NAME=JSON",
                    help="a LearnedPolicyConfig field, e.g. stop_threshold_s2=0.5 or loop_escape_steps=null")
    ap.add_argument("--subjects", type=int, default=8)
    ap.add_argument("--offset", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--policy", default="ultrahit", choices=("ultrahit", "ultrahit-single", "ultrahit-state"),
                    help="the learned policy the run folder serves (default ultrahit)")
    ap.add_argument("--state-noise", default=None, metavar="JSON",
                    help="ultrahit-state only: {state variable: noise standard deviation} at each decision, "
                         "or @PROBE_JSON (the errors `ultrahit probe` measured)")
    ap.add_argument("--perceived", default=None, metavar="LIST",
                    help="ultrahit-state on a composed run only: comma-separated features or groups (all, stage1, "
                         "stage2, own-stage, other-stage; '-NAME' removes one) taken from the perception's "
                         "estimate, the rest from the simulator")
    a = ap.parse_args()
    try:
        kw = parse_options(a.option)  # the same NAME=JSON options as `ultrahit table1 --option`
    except ValueError as e:
        ap.error(str(e))
    if a.state_noise is not None:
        if a.policy != "ultrahit-state":
            ap.error("--state-noise is for --policy ultrahit-state")
        try:
            if a.state_noise.startswith("@"):  # a probe.json of `ultrahit probe`: its measured errors
                kw["state_noise"] = json.loads(open(a.state_noise[1:]).read())["noise_std"]
            else:
                kw["state_noise"] = json.loads(a.state_noise)
        except (OSError, KeyError, json.JSONDecodeError) as e:
            ap.error(f"--state-noise must be a JSON object or @probe.json: {e}")
    if a.perceived is not None:
        if a.policy != "ultrahit-state":
            ap.error("--perceived is for --policy ultrahit-state")
        from ultrahit.policies.learned.state import perceived_masks
        kw["perceived"] = [t for t in a.perceived.split(",") if t.strip()]
        try:
            perceived_masks(kw["perceived"])
        except ValueError as e:
            ap.error(str(e))
    pop = Population()
    subjects = [pop.subject(s) for s in pop.split("val")[a.offset:a.offset + a.subjects]]
    res = val_scans(a.run, subjects, kw, workers=a.workers, progress=False, policy=a.policy)
    summary = {"policy": a.policy, "options": kw, "n": len(res), "final": sum(r.final_ica for r in res),
               "pass": sum(r.pass_ica for r in res),
               "by": {f"{s}/{m}": sum(r.final_ica for r in res if r.start == s and r.motion == m)
                      for s, m in CONDITIONS},
               "failures": dict(collections.Counter(r.failure for r in res if r.failure)),
               "scan_time_s": float(np.mean([r.scan_time_s for r in res])),
               "corrections": float(np.mean([r.corrections for r in res]))}
    print(json.dumps(summary))
    with open(a.out, "w") as f:
        json.dump({"summary": summary, "scans": [r.to_dict() for r in res]}, f)


if __name__ == "__main__":
    main()
