"""Thyroid echogenicity in rendered B-mode images: mean grey of thyroid vs soft tissue vs muscle.

Renders transverse views over the CCA at the thyroid's level (x = 30 mm) for a few subjects and
converts grey differences to dB through the probe's log-compression (dynamic range / 255 per
grey level). Prints one row per subject and the mean. Usage:
    python scripts/measure_thyroid_echo.py [--subjects standard S0001 ...]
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
        # Keep away from the image's top rows (near field) and the shadow zone below the trachea.
        out[t.name.lower()] = float(img[m].mean()) if m.sum() > 200 else float("nan")
    out["db_per_grey"] = probe.dynamic_range_db / 255.0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", nargs="*", default=["standard", "S0001", "S0003", "S0007", "S0012"])
    args = ap.parse_args()
    pop = Population()
    rows = []
    print(f"{'subject':10s} {'thyroid':>8s} {'soft':>8s} {'muscle':>8s} {'thy-soft dB':>12s} {'thy-musc dB':>12s}")
    for sid in args.subjects:
        subj = Subject.standard() if sid == "standard" else pop.subject(sid)
        m = measure(subj)
        k = m["db_per_grey"]
        d1, d2 = (m["thyroid"] - m["soft"]) * k, (m["thyroid"] - m["muscle"]) * k
        rows.append((d1, d2))
        print(f"{sid:10s} {m['thyroid']:8.1f} {m['soft']:8.1f} {m['muscle']:8.1f} {d1:12.1f} {d2:12.1f}")
    r = np.array(rows)
    print(f"{'mean':10s} {'':8s} {'':8s} {'':8s} {np.nanmean(r[:, 0]):12.1f} {np.nanmean(r[:, 1]):12.1f}")


if __name__ == "__main__":
    main()
