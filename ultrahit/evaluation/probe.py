"""``ultrahit probe RUN --data DATASET``: how well a run's image encoder sees what the expert acts on.

The expert decides on a few state variables (``label.expert_state``, see
:mod:`ultrahit.policies.expert_rule`). A learned policy can only decide as well as its encoder's
features carry them. For each variable this fits a probe from the run's shared encoder features
(the Stop Model's, which the gates and correctors use) on the train subjects and scores it on
the val subjects:

* ``r2``: the fraction of the variable's val variance the probe explains;
* ``rmse``: the probe's error on val, in the variable's units. It is the noise a policy fed
  that variable through this encoder would face, and the ``state_noise`` of the privileged
  ``ultrahit-state`` policy takes it (``noise_std`` in ``probe.json``);
* ``sign_accuracy`` (the signed errors the rule corrects): on val frames where the error is
  beyond the rule's tolerance, how often the probe gets its sign (the direction to correct).

Each variable is probed on the frames of the stage it belongs to (``s1_*`` on stage 1, ``s2_*``
on stage 2, the force and step count on both). ``ridge`` is a linear probe (closed form);
``mlp`` a small two-layer network, which measures what the features hold rather than what a
linear read-out finds. Writes ``OUT/probe.json``, ``probe.md`` and ``probe.png`` (prediction
against truth on val).
"""
from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..core.atomic import atomic_write_bytes, atomic_write_json
from ..data.schema import EXPERT_STATE_KEY, EXPERT_STATE_NAMES
from ..models import load_pretrained
from ..policies.expert_rule import RuleConfig
from ..training.data import FrameTable, TrainingDataError
from ..training.loop import pick_device
from ..training.recipes import encode_all
from ..training.run import recorded_preset

PROBES = ("ridge", "mlp")
_C = RuleConfig()
#: The signed errors the rule corrects, with the tolerance beyond which it does.
SIGNED = {"s1_lateral_mm": _C.s1_lateral_tol_mm, "s1_yaw_deg": _C.s1_yaw_tol_deg, "s1_roll_deg": _C.s1_tilt_tol_deg,
          "s1_pitch_deg": _C.s1_tilt_tol_deg, "s2_dx_mm": _C.s2_offplane_tol_mm, "s2_dy_mm": _C.s2_inplane_tol_mm,
          "s2_roll_deg": _C.s2_tilt_tol_deg, "s2_pitch_deg": _C.s2_tilt_tol_deg, "s2_yaw_deg": _C.s2_yaw_tol_deg}
SKIPPED = ("s2_stop_score",)  # a per-subject constant of the expert, not something an image shows


def variable_stages(name: str) -> tuple[int, ...]:
    """The stages whose frames probe ``name``."""
    return (1,) if name.startswith("s1_") else (2,) if name.startswith("s2_") else (1, 2)


def ridge_probe(x_tr: np.ndarray, y_tr: np.ndarray, x_va: np.ndarray, alpha: float = 1.0) -> np.ndarray:
    """Ridge regression on standardised features, fit on train, predicted on val."""
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    a, b = (x_tr - mu) / sd, (x_va - mu) / sd
    a1 = np.hstack([a, np.ones((len(a), 1))])
    reg = alpha * np.eye(a1.shape[1])
    reg[-1, -1] = 0.0
    w = np.linalg.solve(a1.T @ a1 + reg, a1.T @ y_tr)
    return np.hstack([b, np.ones((len(b), 1))]) @ w


def mlp_probe(x_tr: np.ndarray, y_tr: np.ndarray, x_va: np.ndarray, epochs: int = 40, seed: int = 0) -> np.ndarray:
    """A 2 x 256 MLP regression (targets standardised), fit on train, predicted on val."""
    torch.manual_seed(seed)
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    ym, ys = y_tr.mean(), y_tr.std() + 1e-9
    xt = torch.from_numpy(((x_tr - mu) / sd).astype(np.float32))
    yt = torch.from_numpy(((y_tr - ym) / ys).astype(np.float32))
    net = torch.nn.Sequential(torch.nn.Linear(xt.shape[1], 256), torch.nn.GELU(), torch.nn.Linear(256, 256),
                              torch.nn.GELU(), torch.nn.Linear(256, 1))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        for b in torch.randperm(len(xt), generator=gen).split(256):
            loss = torch.nn.functional.smooth_l1_loss(net(xt[b])[:, 0], yt[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        out = net(torch.from_numpy(((x_va - mu) / sd).astype(np.float32)))[:, 0].numpy()
    return out * ys + ym


def _scores(name: str, y: np.ndarray, pred: np.ndarray) -> dict[str, Any]:
    resid = pred - y
    var = float(np.var(y))
    out: dict[str, Any] = {"n_val": int(len(y)), "r2": float(1 - np.mean(resid ** 2) / var) if var > 0 else None,
                           "rmse": float(np.sqrt(np.mean(resid ** 2))), "val_std": float(np.sqrt(var))}
    if name in SIGNED:
        far = np.abs(y) > SIGNED[name]
        out["beyond_tolerance"] = int(far.sum())
        out["sign_accuracy"] = float(np.mean(np.sign(pred[far]) == np.sign(y[far]))) if far.any() else None
    return out


def probe_run(run: Path, data: Path, out: Path | None = None, probe: str = "ridge",
              log: Any = print) -> dict[str, Any]:
    """Probe ``run``'s shared encoder on ``data`` (which must hold ``label.expert_state``);
    write the results under ``out`` (default ``RUN/probe``) and return them."""
    if probe not in PROBES:
        raise ValueError(f"probe must be one of {', '.join(PROBES)}, got {probe!r}")
    run, data = Path(run), Path(data)
    if not (run / "run.json").is_file():
        raise ValueError(f"{run} is not a training run (run.json is missing); train one with `ultrahit train`")
    stop_dir = run / "stop" / "pretrained_model"
    if not (stop_dir / "config.json").is_file():
        raise ValueError(f"{run} has no Stop Model, whose encoder the probe reads ({stop_dir} is missing)")
    info = json.loads((run / "run.json").read_text())
    preset = recorded_preset(info, run)
    if preset.inputs != "image":
        raise ValueError(f"{run} was trained on the expert's state ({preset.name} preset): there is no image "
                         f"encoder to probe")
    torch.set_num_threads(preset.threads)
    device = pick_device(preset.device)
    table = FrameTable.load(data, preset.img_size, tuple(info["source_size"]))
    if EXPERT_STATE_KEY not in table.reader.schema.features:
        raise TrainingDataError(f"{data} has no {EXPERT_STATE_KEY} to probe against; record a dataset with "
                                f"`ultrahit generate` (it stores the expert's state)")
    log(f"probe: encoding {len(table.frames)} frames with {run}'s encoder ...")
    enc = load_pretrained(stop_dir).encoder
    with torch.no_grad():
        feats = encode_all(enc, table, device).cpu().numpy()
    state = table.reader.column(EXPERT_STATE_KEY).astype(np.float64)
    results: dict[str, Any] = {"run": str(run), "dataset": str(data), "probe": probe,
                               "encoder": {"kind": enc.config.kind, "img_size": enc.config.img_size,
                                           "features": int(feats.shape[1])},
                               "subjects": {s: len(v) for s, v in table.subjects_by_split().items()},
                               "variables": {}}
    preds: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for i, name in enumerate(EXPERT_STATE_NAMES):
        if name in SKIPPED:
            continue
        m_tr = np.isin(table.stage, variable_stages(name)) & (table.split == "train") & np.isfinite(state[:, i])
        m_va = np.isin(table.stage, variable_stages(name)) & (table.split == "val") & np.isfinite(state[:, i])
        if m_tr.sum() < 10 or m_va.sum() < 2:
            continue
        y_tr, y_va = state[m_tr, i], state[m_va, i]
        fit = ridge_probe if probe == "ridge" else mlp_probe
        p = fit(feats[m_tr], y_tr, feats[m_va])
        results["variables"][name] = {"stages": list(variable_stages(name)), "n_train": int(m_tr.sum()),
                                      **_scores(name, y_va, p)}
        preds[name] = (y_va, p)
        r = results["variables"][name]
        log(f"probe {name}: R2 {'-' if r['r2'] is None else format(r['r2'], '.3f')}, RMSE {r['rmse']:.3g}"
            + (f", sign {r['sign_accuracy']:.3f}" if r.get("sign_accuracy") is not None else ""))
    results["noise_std"] = {n: round(v["rmse"], 4) for n, v in results["variables"].items()}
    out = Path(out) if out is not None else run / "probe"
    out.mkdir(parents=True, exist_ok=True)
    results["markdown"] = markdown(results)
    atomic_write_json(out / "probe.json", {k: v for k, v in results.items() if k != "markdown"})
    atomic_write_bytes(out / "probe.md", results["markdown"].encode())
    _scatter_png(preds, out / "probe.png", f"{run.name}: {probe} probe on val subjects")
    return results


def markdown(res: dict[str, Any]) -> str:
    """The probe's table: one row per variable."""
    e = res["encoder"]
    lines = [f"Probe ({res['probe']}) of the {e['kind']} encoder at {e['img_size']} px ({e['features']} features), "
             f"fit on {res['subjects'].get('train', 0)} train subjects, scored on {res['subjects'].get('val', 0)} "
             "val subjects.", "",
             "| variable | stages | val frames | R² | RMSE | val std | sign acc. (beyond tol.) |",
             "|---|---|---|---|---|---|---|"]
    for n, v in res["variables"].items():
        r2 = "—" if v["r2"] is None else f"{v['r2']:.3f}"
        sign = ("—" if v.get("sign_accuracy") is None else
                f"{v['sign_accuracy']:.3f} ({v['beyond_tolerance']})") if n in SIGNED else ""
        lines.append(f"| {n} | {','.join(map(str, v['stages']))} | {v['n_val']} | {r2} | {v['rmse']:.3g} | "
                     f"{v['val_std']:.3g} | {sign} |")
    return "\n".join(lines) + "\n"


def _scatter_png(preds: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(preds)
    cols = 4
    rows = max(1, -(-len(names) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.7 * rows), squeeze=False)
    for ax, n in zip(axes.flat, names):
        y, p = preds[n]
        ax.scatter(y, p, s=3, alpha=0.4)
        lo, hi = float(min(y.min(), p.min())), float(max(y.max(), p.max()))
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set_title(n, fontsize=8)
        ax.tick_params(labelsize=6)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.supxlabel("truth (simulator)", fontsize=8)
    fig.supylabel("probe from the image features", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
