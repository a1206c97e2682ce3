"""PNG reports of scans: probe path over the vessel tree, force trace, scores, key frames."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..anatomy import TISSUE_PROPS, Anatomy, Tissue  # noqa: E402

VESSEL_COLORS = {"CCA": TISSUE_PROPS[Tissue.CCA].color, "ICA": TISSUE_PROPS[Tissue.ICA].color,
                 "ECA": TISSUE_PROPS[Tissue.ECA].color, "IJV": TISSUE_PROPS[Tissue.IJV].color}


def draw_vessel_tree(ax, anat: Anatomy) -> None:
    """Top view (patient x cranial to the right, y lateral up) of the vessels with their widths."""
    for name, v in anat.vessels.items():
        col = np.array(VESSEL_COLORS[name]) / 255.0
        x, y = v.centerline[:, 0] * 1e3, v.centerline[:, 1] * 1e3
        ax.fill_between(x, y - v.radius * 1e3, y + v.radius * 1e3, color=col, alpha=0.35, lw=0)
        ax.plot(x, y, color=col, lw=1.2, label=name)
    b = anat.bifurcation * 1e3
    ax.plot(b[0], b[1], "k+", ms=10, label="bifurcation")
    ax.set_xlabel("x cranial (mm)")
    ax.set_ylabel("y lateral (mm)")
    ax.set_aspect("equal")


def draw_footprint(ax, T: np.ndarray, color, lw: float = 1.5, footprint_m: float = 0.040) -> None:
    """The transducer array (probe y axis, +-footprint/2) projected on the x-y plane."""
    c, y = T[:3, 3], T[:3, 1]
    a, b = (c - y * footprint_m / 2) * 1e3, (c + y * footprint_m / 2) * 1e3
    ax.plot([a[0], b[0]], [a[1], b[1]], color=color, lw=lw)
    ax.plot(b[0], b[1], "o", color=color, ms=2.5)  # marks the image's right edge (+y)


def scan_report(anat: Anatomy, trace: list[dict[str, Any]], frames: dict[int, np.ndarray], title: str,
                out: str | Path, safe_force_n: float = 10.0) -> Path:
    """Write a PNG summarising one scan from ``ScanEnv.trace`` and selected frames."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(15, 9), dpi=100)
    gs = fig.add_gridspec(3, max(len(frames), 4), height_ratios=[1.5, 1.0, 1.2])
    ax = fig.add_subplot(gs[0, : max(len(frames), 4) // 2 + 1])
    draw_vessel_tree(ax, anat)
    pts = np.array([r["T_patient_probe"][:3, 3] for r in trace]) * 1e3
    stages = np.array([r["stage"] for r in trace])
    for st, col in ((1, "tab:green"), (2, "tab:blue")):
        m = stages == st
        ax.plot(pts[m, 0], pts[m, 1], ".", color=col, ms=3, label=f"probe path, stage {st}")
    for i in sorted(frames):
        draw_footprint(ax, trace[i]["T_patient_probe"], "k" if i in (0, len(trace) - 1) else "0.4")
    ax.legend(fontsize=7, loc="upper left", ncol=2)
    ax.set_title(title, fontsize=10)
    # Force trace: the 100 Hz samples of every decision period, on the scan clock.
    axf = fig.add_subplot(gs[0, max(len(frames), 4) // 2 + 1:])
    t_all, f_all = [], []
    for r in trace:
        ft = r.get("force_trace")
        if ft is not None and len(ft):
            n = len(ft)
            t_all.append(r["t"] - 0.667 + np.arange(1, n + 1) * 0.667 / n)
            f_all.append(ft)
    if t_all:
        axf.plot(np.concatenate(t_all), np.concatenate(f_all), lw=0.8, color="tab:red", label="contact force")
    axf.axhline(safe_force_n, color="k", ls="--", lw=1, label=f"safe force {safe_force_n:g} N")
    axf.set_xlabel("scan time (s)")
    axf.set_ylabel("force (N)")
    axf.set_ylim(0, safe_force_n * 1.3)
    axf.legend(fontsize=7)
    # Scores.
    axs = fig.add_subplot(gs[1, :])
    t = np.array([r["t"] for r in trace])
    axs.plot(t, [r["stage1"] for r in trace], label="stage-1 score (bifurcation)")
    axs.plot(t, [r["stage2"] for r in trace], label="stage-2 score (ICA longitudinal)")
    if (stages == 2).any():
        axs.axvline(t[np.argmax(stages == 2)], color="0.5", ls=":", label="stage 2 starts")
    axs.set_xlabel("scan time (s)")
    axs.set_ylim(-0.05, 1.05)
    axs.legend(fontsize=7, loc="upper left")
    for k, i in enumerate(sorted(frames)):
        a = fig.add_subplot(gs[2, k])
        a.imshow(frames[i], cmap="gray", vmin=0, vmax=255)
        r = trace[i]
        a.set_title(f"t={r['t']:.0f}s st{r['stage']} {r['action'] or 'start'}", fontsize=8)
        a.axis("off")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def key_steps(trace: list[dict[str, Any]], n: int = 6) -> list[int]:
    """Start, middle and end of each stage (at most ``n`` indices)."""
    stages = np.array([r["stage"] for r in trace])
    idx = [0]
    for st in (1, 2):
        w = np.flatnonzero(stages == st)
        if len(w):
            idx += [int(w[len(w) // 2]), int(w[-1])]
    idx.append(len(trace) - 1)
    return sorted(set(idx))[:n]
