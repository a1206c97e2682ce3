"""Thyroid echogenicity in rendered B-mode images: mean grey of thyroid vs soft tissue vs muscle.

Renders transverse views over the CCA at the thyroid's level (x = 30 mm) for a few subjects and
converts grey differences to dB through the probe's log-compression (dynamic range / 255 per
grey level). Prints one row per subject and the mean. Usage:
    python scripts/measure_thyroid_echo.py [--subjects standard S0001 ...]
(run from the repository root with PYTHONPATH=. so that this checkout's package is used).
"same-row" columns compare tissues within the same image rows (depth-matched).
"""
from __future__ import annotations

import argparse

import numpy as np

from ultrahit.anatomy import Population, Subject, Tissue, transverse_view
from ultrahit.ultrasound.probe import ProbeSpec
from ultrahit.ultrasound.renderer import UltrasoundRenderer


def measure(subject: Subject, x: float = 0.030, seed: int = 0) -> dict[str, float]:
    """Mean grey (0..255) per tissue in a transverse view over the CCA at height ``x`` (m)."""
    anat = subject.anatomy()
    cca = anat.vessels["CCA"]
    s = float(np.interp(x, cca.centerline[:, 0], cca.s))
    probe = ProbeSpec()
    frame = UltrasoundRenderer(anat, probe, seed=seed).render(transverse_view(anat, cca.point_at(s)), force_n=2.0)
    img, lab = frame.image.astype(np.float64), frame.labels
    out = {}
    for t in (Tissue.THYROID, Tissue.SOFT, Tissue.MUSCLE):
        m = lab == t
        out[t.name.lower()] = float(img[m].mean()) if m.sum() > 200 else float("nan")
    # Depth-matched: compare tissues only within the same image rows, so TGC/attenuation
    # differences between depths do not enter the echogenicity difference.
    thy = lab == Tissue.THYROID
    for t in (Tissue.SOFT, Tissue.MUSCLE):
        other = lab == t
        rows = np.where((thy.sum(1) > 10) & (other.sum(1) > 10))[0]
        d = [img[r][thy[r]].mean() - img[r][other[r]].mean() for r in rows]
        out[f"matched_{t.name.lower()}"] = float(np.mean(d)) if len(d) > 5 else float("nan")
    out["db_per_grey"] = probe.dynamic_range_db / 255.0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", nargs="*", default=["standard", "S0001", "S0003", "S0007", "S0012"])
    args = ap.parse_args()
    pop = Population()
    rows = []
    print(f"{'subject':10s} {'thyroid':>8s} {'soft':>8s} {'muscle':>8s} {'thy-soft dB':>12s} {'thy-musc dB':>12s}"
          f" {'same-row soft':>14s} {'same-row musc':>14s}")
    for sid in args.subjects:
        subj = Subject.standard() if sid == "standard" else pop.subject(sid)
        m = measure(subj)
        k = m["db_per_grey"]
        d1, d2 = (m["thyroid"] - m["soft"]) * k, (m["thyroid"] - m["muscle"]) * k
        d3, d4 = m["matched_soft"] * k, m["matched_muscle"] * k
        rows.append((d1, d2, d3, d4))
        print(f"{sid:10s} {m['thyroid']:8.1f} {m['soft']:8.1f} {m['muscle']:8.1f} {d1:12.1f} {d2:12.1f}"
              f" {d3:14.1f} {d4:14.1f}")
    r = np.array(rows)
    print(f"{'mean':10s} {'':8s} {'':8s} {'':8s} " + " ".join(
        f"{np.nanmean(r[:, j]):{w}.1f}" for j, w in enumerate((12, 12, 14, 14))))


if __name__ == "__main__":
    main()
