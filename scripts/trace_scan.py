"""Replay closed-loop scans of a composed run and log, at every decision, what its perception
estimated beside the simulator's truth at that pose (a diagnostic: it reads the simulator).

The ``ultrahit`` image policy of a composed run (heads fed the state its ``perception/``
estimates from the frame) is replayed as the privileged ``ultrahit-state`` with every feature
perceived, which decides as the image policy does, decision by decision; at each decision the
trace also reads the expert's exact state features at the same pose and the view's truth (the
stage-1 / stage-2 scores, the vessels in the image, lost, mis-targeted). So a failed scan can be
read where it goes wrong: which estimate departed from the truth, and what the heads did then.

Scans are named ``SUBJECT:START:MOTION:SEED`` (``S0006:good:still:7921``) or taken from a
per-scan JSON of ``scripts/val_closed_loop.py`` or ``ultrahit trials --save`` (``--scans FILE``,
``--failed`` for the failed ones only); the seeds there are the scans' own, so the replay is the
same scan. Writes one JSON (every decision) and one PNG (the chosen features, estimate against
truth, over the scan) per scan into ``--out``, and prints one line per scan; then, over every
traced scan, the stage-2 estimates' R² and wrong-sign share at the poses the policy reached, by
outcome (``on_policy_errors.json``; ``--errors-only`` recomputes it from the traces in ``--out``).

    python scripts/trace_scan.py RUN --out traces/ --scan S0006:good:still:7921
    python scripts/trace_scan.py RUN --out traces/ --scans val.json --failed [--features s2_score,s2_dy]
    python scripts/trace_scan.py RUN --out traces/ --errors-only
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ultrahit.core.atomic import atomic_write_json  # noqa: E402
from ultrahit.data.schema import EXPERT_STATE_FEATURES  # noqa: E402

#: Plotted by default: the errors the stage-1 and stage-2 heads correct and stop on.
DEFAULT_FEATURES = ("s1_lateral", "s1_past_bif", "s2_score", "s2_dy", "s2_dx", "s2_yaw")
MOTIONS = ("still", "moderate")
STARTS = ("good", "poor")
#: A stage-2 decision where the estimated score reads a view the simulator does not show.
FALSE_VIEW = (0.3, 0.1)  # estimate at least, truth at most
ERRORS = "on_policy_errors.json"


def parse_scan(text: str) -> tuple[str, str, str, int]:
    """``SUBJECT:START:MOTION:SEED`` -> its parts; a clear error otherwise."""
    parts = text.split(":")
    if len(parts) != 4:
        raise ValueError(f"--scan {text!r}: give SUBJECT:START:MOTION:SEED, e.g. S0006:good:still:7921")
    subject, start, motion, seed = parts
    if start not in STARTS or motion not in MOTIONS:
        raise ValueError(f"--scan {text!r}: start must be one of {', '.join(STARTS)} and motion one of "
                         f"{', '.join(MOTIONS)}")
    try:
        return subject, start, motion, int(seed)
    except ValueError:
        raise ValueError(f"--scan {text!r}: the seed must be an integer") from None


def scans_from_file(path: Path, failed: bool) -> list[tuple[str, str, str, int]]:
    """The scans of a per-scan JSON (a list of scan records, or ``{"scans": [...]}``)."""
    data = json.loads(path.read_text())
    rows = data.get("scans") if isinstance(data, dict) else data
    if not isinstance(rows, list) or not all(isinstance(r, dict) and {"subject_id", "start", "seed"} <= set(r)
                                             for r in rows):
        raise ValueError(f"--scans {path}: not a per-scan JSON (records with subject_id, start, motion, seed)")
    return [(r["subject_id"], r["start"], r.get("motion") or "still", int(r["seed"])) for r in rows
            if not (failed and r.get("final_ica"))]


def _tracing_policy(run: str) -> Any:
    """``ultrahit-state`` with every feature perceived, recording both feature vectors."""
    from ultrahit.policies.expert_rule import state_features, state_vector
    from ultrahit.policies.learned.policy import axial_force
    from ultrahit.policies.learned.state import UltraHiTStatePolicy

    class TracingPolicy(UltraHiTStatePolicy):
        def reset(self, context: dict[str, Any] | None = None) -> None:
            super().reset(context)
            self.rows: list[dict[str, Any]] = []

        def _push(self, obs: dict[str, Any]) -> None:
            # Both vectors are computed again beside the parent's own: it keeps only the mix it
            # feeds the heads (masked by stage), and the trace wants the raw estimate. A replay
            # tool can afford the second perception pass; the policy's path stays untouched.
            steps = self._stage_steps + 1  # as the parent counts this decision
            exact = state_features(state_vector(self.reader.read(self._info, self.stage, steps))[None])[0]
            est = self.models.perception.features(obs["image"], axial_force(obs), self.stage, steps)
            info = self._info
            self.rows.append({"stage": int(self.stage), "exact": exact.tolist(), "estimate": est.tolist(),
                              "score_stage1": float(info["scores"]["stage1"]),
                              "score_stage2": float(info["scores"]["stage2"]),
                              "vessels_in_view": sorted(info.get("vessels_in_view") or []),
                              "lost": bool(info.get("lost")), "mistargeted": bool(info.get("mistargeted"))})
            super()._push(obs)

    return TracingPolicy(run=run, perceived=["all"], device="cpu")


def trace(run: str, scan: tuple[str, str, str, int], env: Any = None) -> dict[str, Any]:
    """Replay one scan; returns its result and one record per decision."""
    from ultrahit.anatomy import Population
    from ultrahit.env import ScanEnv
    from ultrahit.rollout.scan import run_scan
    subject_id, start, motion, seed = scan
    pol = _tracing_policy(run)
    env = env or ScanEnv()
    actions: list[str] = []
    res = run_scan(env, pol, Population().subject(subject_id), start, None if motion == "still" else motion,
                   seed=seed, render_seed=seed, on_step=lambda o, i, d: actions.append(d.action))
    rows = pol.rows
    for row, action in zip(rows, actions):
        row["action"] = action
    return {"run": run, "scan": {"subject_id": subject_id, "start": start, "motion": motion, "seed": seed},
            "result": res.to_dict(), "features": list(EXPERT_STATE_FEATURES), "decisions": rows}


def summary(t: dict[str, Any]) -> dict[str, Any]:
    """Per stage, the estimates' mean absolute error per feature and the false-view decisions."""
    idx = {f: i for i, f in enumerate(t["features"])}
    out: dict[str, Any] = {}
    for stage in (1, 2):
        rows = [r for r in t["decisions"] if r["stage"] == stage]
        if not rows:
            continue
        err = np.abs(np.array([r["estimate"] for r in rows]) - np.array([r["exact"] for r in rows])).mean(0)
        out[f"stage{stage}"] = {"decisions": len(rows),
                                "mae": {f: round(float(err[i]), 4) for f, i in idx.items()}}
    est_hi, true_lo = FALSE_VIEW
    out["false_view_decisions"] = sum(r["stage"] == 2 and r["estimate"][idx["s2_score"]] >= est_hi
                                      and r["score_stage2"] <= true_lo for r in t["decisions"])
    out["lost_decisions"] = sum(r["lost"] for r in t["decisions"])
    return out


def on_policy_errors(traces: list[dict[str, Any]], stage: int = 2, sign_above: float = 1.0) -> dict[str, Any]:
    """How well the perception estimated each of ``stage``'s features at the poses the policy
    itself reached, over ``traces``, by scan outcome (``Final-ICA`` / ``failed``) and over all:
    the decisions, R² against the truth's spread there, and the share of decisions whose
    estimate has the wrong sign where the true error is larger than ``sign_above`` (in the
    feature's own units, so small errors whose sign does not matter are left out). The
    perception's own val R² is measured on the expert's frames; this is the same question asked
    where the closed loop goes."""
    names = [f for f in EXPERT_STATE_FEATURES if f.startswith(f"s{stage}_")]
    groups: dict[str, list[dict[str, Any]]] = {"Final-ICA": [], "failed": []}
    for t in traces:
        groups["Final-ICA" if t["result"]["final_ica"] else "failed"].append(t)
    groups["all"] = list(traces)
    out: dict[str, Any] = {"stage": stage, "sign_above": sign_above}
    for g, ts in groups.items():
        rows = [(r, t["features"]) for t in ts for r in t["decisions"] if r["stage"] == stage]
        per: dict[str, Any] = {}
        for f in names:
            pairs = np.array([(r["exact"][fs.index(f)], r["estimate"][fs.index(f)]) for r, fs in rows
                              if r["exact"][fs.index(f)] is not None and r["estimate"][fs.index(f)] is not None],
                             dtype=float).reshape(-1, 2)
            pairs = pairs[np.isfinite(pairs).all(1)]
            if not len(pairs):
                continue
            true, est = pairs[:, 0], pairs[:, 1]
            var = float(np.var(true))
            big = np.abs(true) > sign_above
            per[f] = {"decisions": int(len(true)),
                      # (None where the truth barely varies: the focus gains are near constant)
                      "r2": round(1.0 - float(np.mean((true - est) ** 2)) / var, 4) if var > 1e-4 else None,
                      "sign_decisions": int(big.sum()),
                      "wrong_sign": round(float(np.mean(np.sign(est[big]) != np.sign(true[big]))), 4)
                      if big.any() else None}
        out[g] = {"scans": len(ts), "decisions": len(rows), "features": per}
    return out


def errors_table(e: dict[str, Any]) -> str:
    """Markdown table of :func:`on_policy_errors`: R² and wrong-sign share per feature and outcome."""
    groups = [g for g in ("Final-ICA", "failed", "all") if e.get(g, {}).get("decisions")]
    feats = sorted({f for g in groups for f in e[g]["features"]}, key=EXPERT_STATE_FEATURES.index)
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    head = "| feature | " + " | ".join(f"{g} ({e[g]['scans']} scans) R² | wrong sign" for g in groups) + " |"
    lines = [head, "|---" * (1 + 2 * len(groups)) + "|"]
    for f in feats:
        cells = []
        for g in groups:
            v = e[g]["features"].get(f, {})
            cells += [fmt(v.get("r2")), fmt(v.get("wrong_sign"))]
        lines.append(f"| {f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(t: dict[str, Any], features: list[str], path: Path) -> Path:
    """Estimate against truth of ``features`` over the scan's decisions, stage 2 shaded, with
    the decisions where no carotid vessel is in view marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    idx = {f: i for i, f in enumerate(t["features"])}
    rows = t["decisions"]
    x = np.arange(len(rows))
    fig, axes = plt.subplots(len(features), 1, figsize=(9, 1.7 * len(features) + 0.8), sharex=True, squeeze=False)
    s2 = [i for i, r in enumerate(rows) if r["stage"] == 2]
    lost = [i for i, r in enumerate(rows) if r["lost"]]
    for ax, f in zip(axes[:, 0], features):
        ax.plot(x, [r["exact"][idx[f]] for r in rows], color="black", lw=1.2, label="simulator (truth)")
        ax.plot(x, [r["estimate"][idx[f]] for r in rows], color="tab:orange", lw=1.0, label="perception estimate")
        if s2:
            ax.axvspan(s2[0] - 0.5, s2[-1] + 0.5, color="tab:blue", alpha=0.07, lw=0)
        for i in lost:
            ax.axvspan(i - 0.5, i + 0.5, color="tab:red", alpha=0.15, lw=0)
        ax.set_ylabel(f, fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0, 0].legend(fontsize=7, loc="upper left")
    axes[-1, 0].set_xlabel("decision (stage 2 shaded blue; no carotid vessel in view: red)", fontsize=8)
    s, r = t["scan"], t["result"]
    verdict = "Final-ICA" if r["final_ica"] else (r["failure"] or "failed")
    fig.suptitle(f"{s['subject_id']} {s['start']}/{s['motion']} seed {s['seed']}: {verdict}, "
                 f"{r['steps']} decisions", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a composed run or shipped model folder (one with perception/)")
    ap.add_argument("--out", type=Path, required=True, help="folder of the traces (created)")
    ap.add_argument("--scan", action="append", default=[], metavar="SUBJECT:START:MOTION:SEED")
    ap.add_argument("--scans", type=Path, default=None, help="a per-scan JSON to take the scans from")
    ap.add_argument("--failed", action="store_true", help="with --scans: the failed scans only")
    ap.add_argument("--features", default=",".join(DEFAULT_FEATURES),
                    help=f"features to plot, comma-separated (default {','.join(DEFAULT_FEATURES)})")
    ap.add_argument("--errors-only", action="store_true",
                    help="trace nothing: read the traces already in --out and write their on-policy errors")
    a = ap.parse_args(argv)
    if a.errors_only:
        traces = [json.loads(f.read_text()) for f in sorted(a.out.glob("*.json")) if f.name != ERRORS]
        traces = [t for t in traces if isinstance(t, dict) and "decisions" in t]
        if not traces:
            ap.error(f"--errors-only: no traces in {a.out}")
        _write_errors(traces, a.out)
        return 0
    features = [f.strip() for f in a.features.split(",") if f.strip()]
    bad = [f for f in features if f not in EXPERT_STATE_FEATURES]
    if bad or not features:
        ap.error(f"--features: unknown {', '.join(bad) or '(none given)'}; allowed: {', '.join(EXPERT_STATE_FEATURES)}")
    if a.failed and a.scans is None:
        ap.error("--failed needs --scans FILE")
    try:
        scans = [parse_scan(s) for s in a.scan] + (scans_from_file(a.scans, a.failed) if a.scans else [])
    except (OSError, ValueError) as e:
        ap.error(str(e))
    if not scans:
        ap.error("no scans to trace: give --scan SUBJECT:START:MOTION:SEED or --scans FILE")
    if not (Path(a.run) / "perception" / "pretrained_model").is_dir():
        ap.error(f"{a.run} has no perception/ (a composed run or shipped folder is needed)")
    from ultrahit.env import ScanEnv
    env = ScanEnv()
    a.out.mkdir(parents=True, exist_ok=True)
    traces = []
    for scan in scans:
        t = trace(a.run, scan, env)
        t["summary"] = summary(t)
        name = "-".join(map(str, scan))
        atomic_write_json(a.out / f"{name}.json", t)
        plot(t, features, a.out / f"{name}.png")
        r, s = t["result"], t["summary"]
        print(f"{name}: {'Final-ICA' if r['final_ica'] else r['failure'] or 'failed'}, {r['steps']} decisions, "
              f"{s['false_view_decisions']} stage-2 decisions with an estimated score >= {FALSE_VIEW[0]} where the "
              f"true one is <= {FALSE_VIEW[1]}, {s['lost_decisions']} with no carotid vessel in view", flush=True)
        traces.append(t)
    _write_errors(traces, a.out)
    return 0


def _write_errors(traces: list[dict[str, Any]], out: Path) -> None:
    """The stage-2 on-policy errors of ``traces``: ``out/on_policy_errors.json`` and a printed table."""
    e = on_policy_errors(traces)
    atomic_write_json(out / ERRORS, e)
    print(f"\nstage-2 estimates at the poses the policy reached (wrong sign: where the true value exceeds "
          f"{e['sign_above']} in magnitude); {out / ERRORS}\n" + errors_table(e))


if __name__ == "__main__":
    sys.exit(main())
