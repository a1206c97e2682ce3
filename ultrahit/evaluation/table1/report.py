"""The Table-I report: ``table1.md`` (ours beside the paper's), ``summary.json``, the
failure-class stacked bars, the robustness figure (start x motion), success by the subjects'
ICA variant and one example scan per method, from the per-scan records of :mod:`.table1`.

Scan time and corrections leave out manually aborted scans ("complete deviation"), as the
paper's Table I does; success rates count every scan.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ...anatomy.params import ICA_VARIANTS  # noqa: E402
from ...core.atomic import atomic_write_bytes, atomic_write_json  # noqa: E402
from ...core.paths import recorded_path  # noqa: E402
from ...rollout.scan import FAILURE_CLASSES  # noqa: E402
from ..plots import key_steps, scan_report  # noqa: E402
from ..stats import HIGH_FORCE_N, mean_min_max, pooled_force_figures, wilson_interval  # noqa: E402
from .run import ScanJob, ScanWorker, Table1Config, make_jobs  # noqa: E402

NO_ENCODER = "n/a (no encoder)"

#: The paper's Table I (5 unseen volunteers): Final-ICA and Pass-ICA as
#: (successes, trials), cosine similarity, scan time and corrections as printed.
PAPER_TABLE1: dict[str, dict[str, Any]] = {
    "rule-based": {"row": "Rule-based", "final": (2, 10), "pass": (2, 10), "cos": 0.4895,
                   "time": "73.3 (59.6-82.2)", "corr": "0 (0-0)"},
    "rule-based-explore": {"row": "Rule-based + Explore", "final": (2, 10), "pass": (4, 10), "cos": 0.6124,
                           "time": "74.5 (54.0-90.9)", "corr": "5 (0-10)"},
    "e2e-single": {"row": "E2E, single-frame (UltraBot)", "final": (7, 20), "pass": (10, 20), "cos": 0.6201,
                   "time": "84.8 (51.9-180)", "corr": "5.4 (0-38)"},
    "ultrahit-single": {"row": "Hier, single-frame", "final": (10, 20), "pass": (14, 20), "cos": 0.6186,
                        "time": "95.0 (53.8-180)", "corr": "9.3 (0-37)"},
    "ultrahit": {"row": "Hier, sequential (UltraHiT)", "final": (16, 20), "pass": (19, 20), "cos": 0.7470,
                 "time": "77.6 (57.4-109.9)", "corr": "4.5 (0-16)"},
}
#: The paper's robustness study (two volunteers, five trials per condition): Final-ICA with the
#: patient moved. Start good vs poor had "negligible impact" on UltraHiT (no number given).
PAPER_MOVED_FINAL = {"ultrahit": 0.60, "e2e-single": 0.10}
CONDITION_COLORS = {("good", "still"): "tab:green", ("poor", "still"): "tab:olive",
                    ("good", "moderate"): "tab:blue", ("poor", "moderate"): "tab:purple"}
VARIANT_COLORS = {"none": "tab:green", "kink": "tab:orange", "coil": "tab:red", "medial take-off": "tab:purple"}
FAILURE_COLORS = {"success": "tab:green", "complete deviation": "tab:red", "mis-targeted vessel": "tab:orange",
                  "ICA not fully aligned": "gold", "timeout": "tab:gray", "motion loop": "tab:purple",
                  "other": "k"}


def summarize_method(recs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Table-I figures of one method's scans."""
    if not recs:
        raise ValueError("no scans to summarise")
    n = len(recs)
    kept = [r for r in recs if r["failure"] != "complete deviation"]  # the paper excludes aborts
    cos = [r["cosine"] for r in recs if r.get("cosine") is not None]
    force = pooled_force_figures([r["force_samples"] for r in recs], recs[0]["decision_period_s"])
    fails = {c: sum(r["failure"] == c for r in recs) for c in FAILURE_CLASSES}
    other = n - sum(r["final_ica"] for r in recs) - sum(fails.values())
    return {
        "method": recs[0]["method"], "scans": n,
        "final_ica": wilson_interval(sum(bool(r["final_ica"]) for r in recs), n),
        "pass_ica": wilson_interval(sum(bool(r["pass_ica"]) for r in recs), n),
        "cosine": float(np.mean(cos)) if len(cos) == n else None,
        "scan_time": mean_min_max([r["scan_time_s"] for r in kept]),
        "corrections": mean_min_max([float(r["corrections"]) for r in kept]),
        "aborted": n - len(kept),
        "force": force,
        "force_source": sorted({r["force_source"] for r in recs if r.get("force_source")}),
        "failures": {**fails, **({"other": other} if other else {})},
    }


def by_method(records: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        out.setdefault(r["method"], []).append(r)
    return out


def by_condition(recs: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in recs:
        out.setdefault((r["start"], r["motion"]), []).append(r)
    return out


def by_variant(recs: Sequence[dict[str, Any]], variant_of: dict[str, str]) -> dict[str, list[dict[str, Any]]]:
    """Scans grouped by their subject's ICA variant (``SubjectParams.ica_variant``)."""
    out: dict[str, list[dict[str, Any]]] = {}
    for r in recs:
        out.setdefault(variant_of[r["subject_id"]], []).append(r)
    return {v: out[v] for v in ICA_VARIANTS if v in out}


def _force_cells(s: dict[str, Any]) -> tuple[str, str, str]:
    f = s["force"]
    if f is None:
        return "-", "-", "-"
    return f"{f.mean_n:.2f}", f"{f.p95_n:.2f}", f"{f.seconds_above_mean:.1f} (max {f.seconds_above_max:.1f})"


def encoder_text(name: str | None) -> str:
    """The feature encoder as a report names it: a run folder's path relative to the repository
    (``stop-model:models/ultrahit-cpu/stop/pretrained_model``), never the absolute path of the
    machine the report was made on (reports are copied into ``models/`` and committed)."""
    if not name:
        return NO_ENCODER
    kind, sep, path = name.partition(":")
    return f"{kind}:{recorded_path(path)}" if sep and Path(path).is_absolute() else name


def table1_markdown(summaries: list[dict[str, Any]], settings: dict[str, Any],
                    conditions: dict[str, dict[tuple[str, str], dict[str, Any]]],
                    variants: dict[str, dict[str, dict[str, Any]]] | None = None,
                    variant_subjects: dict[str, int] | None = None) -> str:
    """``table1.md``: our Table I with the paper's row under each method, then robustness and,
    given ``variants`` (method -> ICA variant -> summary), success by the subjects' ICA variant."""
    n_subj = len(settings["subjects"])
    lines = ["# Table I: closed-loop results", "",
             f"{n_subj} {settings['cohort']} subjects x start {'/'.join(settings['starts'])} x patient "
             f"{'/'.join(settings['motions'])} x {settings['repeats']} repeat(s), seed {settings['seed']}. "
             "Success: Wilson 95 % interval in brackets. Scan time and corrections leave out manually aborted "
             "scans (complete deviation), as the paper does. Paper rows: 5 unseen volunteers, good start, "
             "patient still (its Table I). Force: what the subject feels, per decision "
             f"({', '.join(sorted({x for s in summaries for x in s['force_source']})) or '-'}); "
             f"mean and 95th percentile over all decisions, seconds above {HIGH_FORCE_N:g} N per scan.",
             f"Feature encoder: {encoder_text(settings['encoder'])}.", "",
             "| method | source | scans | Final-ICA | Pass-ICA | feature cos. sim. | scan time s, mean (min-max) "
             f"| corrections, mean (min-max) | force mean N | force p95 N | s above {HIGH_FORCE_N:g} N |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        fm, fp, fa = _force_cells(s)
        cos = f"{s['cosine']:.4f}" if s["cosine"] is not None else NO_ENCODER
        lines.append(f"| {s['method']} | ours | {s['scans']} | {s['final_ica'].format()} | {s['pass_ica'].format()} "
                     f"| {cos} | {s['scan_time']} | {s['corrections']} | {fm} | {fp} | {fa} |")
        p = PAPER_TABLE1.get(s["method"].split("[")[0])
        if p is not None:
            fi, pa = wilson_interval(*p["final"]), wilson_interval(*p["pass"])
            lines.append(f"| {p['row']} | paper | {p['final'][1]} | {fi.format()} | {pa.format()} | {p['cos']:.4f} "
                         f"| {p['time']} | {p['corr']} | - | - | - |")
    lines += ["", "## Failure classes (scans)", "",
              "| method | " + " | ".join(FAILURE_CLASSES) + " | other |", "|---|" + "---|" * (len(FAILURE_CLASSES) + 1)]
    for s in summaries:
        lines.append(f"| {s['method']} | " + " | ".join(str(s["failures"].get(c, 0)) for c in FAILURE_CLASSES)
                     + f" | {s['failures'].get('other', 0)} |")
    conds = [(st, mo) for st in settings["starts"] for mo in settings["motions"]]
    lines += ["", "## Robustness: Final-ICA by start x patient motion", "",
              "| method | " + " | ".join(f"{st} start, {mo}" for st, mo in conds) + " | paper, patient moved |",
              "|---|" + "---|" * (len(conds) + 1)]
    for s in summaries:
        c = conditions[s["method"]]
        paper = PAPER_MOVED_FINAL.get(s["method"].split("[")[0])
        lines.append(f"| {s['method']} | " + " | ".join(c[k]["final_ica"].format() if k in c else "-" for k in conds)
                     + f" | {f'{paper:.0%} (2 volunteers x 5)' if paper is not None else '-'} |")
    if variants:
        keys = [v for v in ICA_VARIANTS if any(v in g for g in variants.values())]
        counts = variant_subjects or {}
        lines += ["", "## Final-ICA by the subject's ICA variant", "",
                  "A medial take-off counts as such whatever the ICA's course; subjects per variant in "
                  "the header.", "",
                  "| method | " + " | ".join(f"{v} ({counts.get(v, '?')})" for v in keys) + " |",
                  "|---|" + "---|" * len(keys)]
        for s in summaries:
            g = variants[s["method"]]
            lines.append(f"| {s['method']} | " + " | ".join(g[v]["final_ica"].format() if v in g else "-"
                                                          for v in keys) + " |")
    lines += ["", "Figures: `failures.png` (failure classes), `robustness.png` (start x motion), "
              + ("`variants.png` (ICA variant), " if variants else "")
              + "`examples/<method>.png` (one scan each); per-scan records in `scans/`.", ""]
    return "\n".join(lines)


def failures_png(summaries: list[dict[str, Any]], out: Path) -> Path:
    """Stacked bars per method: successes and each failure class, as shares of its scans."""
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(summaries) + 3), 4.5), dpi=110)
    names = [s["method"] for s in summaries]
    bottom = np.zeros(len(summaries))
    for cls in ("success", *FAILURE_CLASSES, "other"):
        vals = np.array([(s["final_ica"].k if cls == "success" else s["failures"].get(cls, 0)) / s["scans"]
                         for s in summaries])
        if cls == "other" and not vals.any():
            continue
        ax.bar(names, vals * 100, bottom=bottom * 100, color=FAILURE_COLORS[cls], label=cls, edgecolor="white", lw=0.5)
        for i, v in enumerate(vals):
            if v >= 0.06:
                ax.text(i, (bottom[i] + v / 2) * 100, f"{v:.0%}", ha="center", va="center", fontsize=7)
        bottom += vals
    for i, s in enumerate(summaries):
        ax.text(i, 101, f"n={s['scans']}", ha="center", va="bottom", fontsize=7)
    ax.set_ylabel("share of scans (%)")
    ax.set_ylim(0, 108)
    ax.set_title("Outcome and failure class per method")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.tick_params(axis="x", labelsize=8, rotation=15)
    fig.tight_layout()
    return _save(fig, out)


def _grouped_bars(ax, groups: dict[str, dict[Any, dict[str, Any]]], keys: list[Any], colors: list[str],
                  labels: list[str]) -> list[str]:
    """Final-ICA bars (Wilson 95 % error bars) and Pass-ICA dots of each method (x) per key."""
    methods = list(groups)
    w = 0.8 / max(len(keys), 1)
    for j, (k, color, label) in enumerate(zip(keys, colors, labels)):
        xs, ys, lo, hi, ps = [], [], [], [], []
        for i, m in enumerate(methods):
            if k not in groups[m]:
                continue
            f, p = groups[m][k]["final_ica"], groups[m][k]["pass_ica"]
            xs.append(i - 0.4 + w * (j + 0.5))
            ys.append(f.rate * 100)
            lo.append((f.rate - f.lo) * 100)
            hi.append((f.hi - f.rate) * 100)
            ps.append(p.rate * 100)
        ax.bar(xs, ys, w * 0.9, yerr=[lo, hi], capsize=2, color=color, label=label, error_kw={"lw": 0.8})
        ax.plot(xs, ps, "k_", ms=8, mew=1.5)
        for x, y in zip(xs, ys):  # a 0 % bar is invisible without its number
            ax.text(x, 1.5, f"{y:.0f}%", ha="center", va="bottom", fontsize=6, rotation=90)
    ax.plot([], [], "k_", ms=8, mew=1.5, label="Pass-ICA")
    ax.set_xticks(range(len(methods)), methods, fontsize=8, rotation=15)
    ax.set_ylabel("Final-ICA success (%)")
    ax.set_ylim(0, 105)
    return methods


def robustness_png(conditions: dict[str, dict[tuple[str, str], dict[str, Any]]], out: Path) -> Path:
    """Final-ICA (bars, Wilson 95 % error bars) and Pass-ICA (dots) by start x motion per method."""
    conds = [k for k in CONDITION_COLORS if any(k in c for c in conditions.values())]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.8 * len(conditions) + 3), 4.5), dpi=110)
    methods = _grouped_bars(ax, conditions, conds, [CONDITION_COLORS[k] for k in conds],
                            [f"{k[0]} start, {k[1]}" for k in conds])
    for m, v in PAPER_MOVED_FINAL.items():
        if m in methods:
            ax.plot(methods.index(m) + 0.3, v * 100, "r*", ms=9)
    if any(m in methods for m in PAPER_MOVED_FINAL):
        ax.plot([], [], "r*", ms=9, label="paper, patient moved")
    ax.set_title("Robustness: success by start condition and patient motion")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    return _save(fig, out)


def variants_png(variants: dict[str, dict[str, dict[str, Any]]], subjects: dict[str, int], out: Path) -> Path:
    """Final-ICA (bars, Wilson 95 % error bars) and Pass-ICA (dots) by the subjects' ICA variant."""
    keys = [v for v in ICA_VARIANTS if v in subjects]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.8 * len(variants) + 3), 4.5), dpi=110)
    _grouped_bars(ax, variants, keys, [VARIANT_COLORS[k] for k in keys],
                  [f"{k} ({subjects[k]} subject{'s' * (subjects[k] != 1)})" for k in keys])
    ax.set_title("Success by the subject's ICA variant")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    return _save(fig, out)


def _save(fig, out: Path) -> Path:
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(out, buf.getvalue())
    return out


def example_job(cfg: Table1Config, method: str) -> ScanJob:
    """The example scan of a method: its first good-start, patient-still scan (else its first)."""
    jobs = [j for j in make_jobs(cfg) if j.method.name == method]
    return next((j for j in jobs if j.start == "good" and j.motion == "still"), jobs[0])


def example_png(cfg: Table1Config, job: ScanJob, recorded: dict[str, Any], out: Path) -> Path:
    """Re-run ``job`` (deterministic: same seeds, freshly built simulation) and draw its report."""
    worker = ScanWorker(None, out.parent.parent)
    rec, images = worker.scan(job, keep_frames=True)
    env = worker.env
    same = rec["final_ica"] == recorded["final_ica"] and rec["steps"] == recorded["steps"]
    title = (f"{job.method.name} on {job.subject.subject_id} ({job.start} start, {job.motion}): "
             f"{'SUCCESS' if rec['final_ica'] else 'failed: ' + str(rec['failure'])}, {rec['scan_time_s']:.0f} s, "
             f"{rec['corrections']} corrections" + ("" if same else "  [re-run differs from the recorded scan]"))
    frames = {i: images[i] for i in key_steps(env.trace)}
    return scan_report(env.anatomy, env.trace, frames, title, out, safe_force_n=env.config.sim.impedance.safe_force_n)


def write_report(cfg: Table1Config, records: list[dict[str, Any]], out: str | Path,
                 settings: dict[str, Any]) -> dict[str, Any]:
    """Write ``table1.md``, ``summary.json``, ``failures.png``, ``robustness.png`` and
    ``examples/<method>.png`` into ``out``; returns the paths and the markdown."""
    out = Path(out)
    groups = by_method(records)
    summaries = [summarize_method(groups[m.name]) for m in cfg.methods]
    conditions = {m: {k: summarize_method(v) for k, v in by_condition(recs).items()} for m, recs in groups.items()}
    conditions = {m.name: conditions[m.name] for m in cfg.methods}
    variant_of = {j.subject.subject_id: j.subject.params.ica_variant for j in make_jobs(cfg)}
    variant_subjects = {v: sum(x == v for x in variant_of.values()) for v in ICA_VARIANTS
                        if v in variant_of.values()}
    variants = {m.name: {v: summarize_method(rs) for v, rs in by_variant(groups[m.name], variant_of).items()}
                for m in cfg.methods}
    md = table1_markdown(summaries, settings, conditions, variants, variant_subjects)
    atomic_write_bytes(out / "table1.md", md.encode())

    def plain(s: dict[str, Any]) -> dict[str, Any]:
        d = dict(s)
        for k in ("final_ica", "pass_ica"):
            d[k] = {"k": s[k].k, "n": s[k].n, "rate": s[k].rate, "wilson95": [s[k].lo, s[k].hi]}
        d["force"] = None if s["force"] is None else vars(s["force"])
        return d
    atomic_write_json(out / "summary.json", {
        "settings": {**settings, "encoder": settings["encoder"] and encoder_text(settings["encoder"])},
        "methods": [plain(s) for s in summaries],
        "conditions": {m: {f"{k[0]}/{k[1]}": plain(v) for k, v in c.items()} for m, c in conditions.items()},
        "variant_subjects": variant_subjects,
        "variants": {m: {v: plain(x) for v, x in g.items()} for m, g in variants.items()}})
    paths = {"table1": out / "table1.md", "summary": out / "summary.json",
             "failures": failures_png(summaries, out / "failures.png"),
             "robustness": robustness_png(conditions, out / "robustness.png"),
             "variants": variants_png(variants, variant_subjects, out / "variants.png")}
    if cfg.examples:
        for m in cfg.methods:
            job = example_job(cfg, m.name)
            rec = next(r for r in groups[m.name] if r["subject_id"] == job.subject.subject_id
                       and r["start"] == job.start and r["motion"] == job.motion and r["repeat"] == job.repeat)
            p = out / "examples" / f"{''.join(c if c.isalnum() or c in '-_.' else '_' for c in m.name)}.png"
            paths[f"example:{m.name}"] = p if p.is_file() else example_png(cfg, job, rec, p)
    return {"paths": paths, "markdown": md, "summaries": summaries}
