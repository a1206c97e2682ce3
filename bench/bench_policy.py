"""One decision of the learned UltraHiT policy on one core: cached features vs re-encoding.

A decision runs every model of the hierarchy (the Stop Model, the stage's Corrective Gate and
Adaptive Corrector: ``evaluate_all``), from a new 256x256 frame to the chosen action. The
cached path (what ``ultrahit`` does) preprocesses and encodes the new frame once per encoder
and runs the heads over the cached window; the reference path encodes all ``T`` frames of the
window again for the gate and for the corrector (and the new frame for the Stop Model). Both
run in one process on the same frames, and the table prints their ratio and the largest
logit difference between them. Target: <= 15 ms per decision on one core.

``--run DIR`` times a trained run folder; ``--preset NAME`` builds the preset's architecture
with untrained weights in a temporary folder (timing only: the cost of a forward pass does not
depend on the weights). Default: the shipped model if present, and the ``cpu`` and ``paper``
presets. A composed run (state heads on a perception's estimates) has no re-encoding path: its
row times the decision alone (the perception once per frame, the heads on the cached estimates).
Where the run has a current ONNX export (``ultrahit export-onnx``), the same decisions also run
on ONNX Runtime (``backend="onnx"``, what the console uses): its column and the torch / ONNX
ratio, and the decisions must be the same.

    .venv/bin/python bench/bench_policy.py [--run runs/cpu] [--preset cpu --preset paper] [--decisions 30]
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ultrahit.core.actions import ACTIONS, ROUTINE, STOP  # noqa: E402
from ultrahit.core.atomic import atomic_write_json  # noqa: E402
from ultrahit.models import (  # noqa: E402
    CausalTransformerPolicy,
    E2EConfig,
    E2EModel,
    EncoderConfig,
    StopConfig,
    StopModel,
    save_pretrained,
)
from ultrahit.policies.learned.onnx_runtime import export_problem  # noqa: E402
from ultrahit.policies.learned.policy import UltraHiTPolicy, softmax  # noqa: E402
from ultrahit.policies.learned.run import default_run_dir  # noqa: E402
from ultrahit.training.presets import get_preset  # noqa: E402
from ultrahit.training.recipes import AUX_DIMS, policy_config  # noqa: E402


def untrained_run(preset_name: str, root: Path) -> Path:
    """A run folder with the preset's architecture and untrained weights (timing only)."""
    p = get_preset(preset_name)
    tc = {"preset": p.name, "source_size": [256, 256], "img_size": p.img_size, "note": "untrained: timing only"}
    torch.manual_seed(0)
    stop = StopModel(StopConfig(EncoderConfig(p.stop.encoder, p.img_size),
                                aux_dims=AUX_DIMS if p.stop.aux_weight else 0))
    save_pretrained(stop, root / "stop" / "pretrained_model", tc)
    for task in ("gate", "corrector"):
        for s in (1, 2):
            for T in sorted({1, p.seq_len}):
                m = CausalTransformerPolicy(policy_config(p, task, s, T))
                save_pretrained(m, root / f"{task}_s{s}_T{T}" / "pretrained_model", tc)
    e2e = E2EModel(E2EConfig(EncoderConfig(p.e2e.encoder, p.img_size)))
    save_pretrained(e2e, root / "e2e" / "pretrained_model", tc)
    atomic_write_json(root / "run.json", {"preset": p.to_dict(), "source_size": [256, 256]})
    return root


def reencoded_decision(pol: UltraHiTPolicy, image: np.ndarray) -> tuple[str, np.ndarray]:
    """The same decision, encoding every window frame again for each model (reference path)."""
    h, m = pol.history, pol.models
    h.push(image)
    with torch.inference_mode():
        frames = torch.from_numpy(h.frames(m.encoder_keys["stop"])[:, -1])
        p_stop = float(torch.softmax(m.stop(frames, torch.tensor([pol.stage])), -1)[0, 1])
    gate = pol.head_logits("gate", reencode=True)
    corr = pol.head_logits("corrector", reencode=True)
    out = np.concatenate([[p_stop], gate[0], corr[0]])
    if p_stop >= pol.config.stop_threshold:
        h.set_action(None)
        pol._stage_done()
        return STOP, out
    corrective = bool(softmax(gate)[0, 1] >= pol.config.gate_threshold)
    action = ACTIONS[int(corr.argmax())] if corrective else next(a for a in ACTIONS if a.name == ROUTINE[pol.stage])
    h.set_action(action.index)
    return action.name, out


def cached_outputs(pol: UltraHiTPolicy) -> np.ndarray:
    """Stop probability and the gate / corrector logits of the newest window from the cache."""
    return np.concatenate([[pol.stop_prob()], pol.head_logits("gate")[0], pol.head_logits("corrector")[0]])


def onnx_times(run: Path, frames: np.ndarray, actions: list[str], obs_extra: dict) -> tuple[float, float]:
    """Median wall / thread-CPU ms of the same decisions on ONNX Runtime (NaN without a current
    export); its decisions must be the torch policy's ``actions``."""
    if export_problem(run) is not None:
        return float("nan"), float("nan")
    pol = UltraHiTPolicy(run=run, threads=1, backend="onnx", evaluate_all=True, stop_threshold=1.0)
    pol.reset()
    t, c = [], []
    for k, img in enumerate(frames):
        t0, c0 = time.perf_counter(), time.thread_time()
        d = pol.act({"image": img, **obs_extra, **({"time": 0.7 * k} if obs_extra else {})})
        t.append(time.perf_counter() - t0)
        c.append(time.thread_time() - c0)
        assert d.action == actions[k], \
            f"torch and ONNX Runtime decisions differ at step {k}: {actions[k]} vs {d.action}"
    return 1e3 * statistics.median(t[2:]), 1e3 * statistics.median(c[2:])


def bench_composed(label: str, pol: UltraHiTPolicy, frames: np.ndarray) -> dict:
    """A composed run's decision: the perception estimates the state from the new frame once,
    the state heads read the cached window of estimates. There is no re-encoding path to compare
    with (its heads read no image), so only the decision itself is timed."""
    t_dec, c_dec, actions = [], [], []
    ft = np.array([0.0, 0.0, -4.0, 0.0, 0.0, 0.0])  # 4 N of contact (the sensor z points out of the patient)
    for k, img in enumerate(frames):
        t0, c0 = time.perf_counter(), time.thread_time()
        d = pol.act({"image": img, "force_torque": ft, "time": 0.7 * k})
        t_dec.append(time.perf_counter() - t0)
        c_dec.append(time.thread_time() - c0)
        actions.append(d.action)
        assert d.note != "force guard", "the force guard answered: the heads were not timed"
    warm = slice(2, None)
    onnx_ms, onnx_cpu = onnx_times(pol.models.root, frames, actions, {"force_torque": ft})
    m = pol.models
    n_params = m.n_parameters + sum(p.numel() for p in m.perception.model.parameters())
    return {"label": label + " (composed)", "T": m.seq_len, "encoders": 1, "params_M": n_params / 1e6,
            "cached_ms": 1e3 * statistics.median(t_dec[warm]),
            "cached_p95": 1e3 * float(np.percentile(t_dec[warm], 95)),
            "cached_cpu": 1e3 * statistics.median(c_dec[warm]), "reencode_ms": float("nan"),
            "reencode_cpu": float("nan"), "ratio": float("nan"), "max_diff": float("nan"),
            "onnx_ms": onnx_ms, "onnx_cpu": onnx_cpu, "encoded": {"perception": len(frames)}, "decisions": len(frames)}


def bench_one(label: str, run: Path, decisions: int, seed: int = 0) -> dict:
    """Median / p95 ms per decision, cached and re-encoded, on the same frames."""
    frames = np.random.default_rng(seed).integers(0, 255, (decisions, 256, 256), dtype=np.uint8)
    cached = UltraHiTPolicy(run=run, threads=1, device="cpu", evaluate_all=True, stop_threshold=1.0)
    if cached.models.perception is not None:
        cached.reset()
        return bench_composed(label, cached, frames)
    ref = UltraHiTPolicy(run=run, threads=1, device="cpu", evaluate_all=True, stop_threshold=1.0)
    cached.reset(), ref.reset()
    t_cache, t_ref, c_cache, c_ref, diff, actions = [], [], [], [], 0.0, []
    for k, img in enumerate(frames):
        t0, c0 = time.perf_counter(), time.thread_time()
        d = cached.act({"image": img})
        t_cache.append(time.perf_counter() - t0)
        c_cache.append(time.thread_time() - c0)
        actions.append(d.action)
        t0, c0 = time.perf_counter(), time.thread_time()
        a_ref, out_ref = reencoded_decision(ref, img)
        t_ref.append(time.perf_counter() - t0)
        c_ref.append(time.thread_time() - c0)
        if k >= 1 and d.action != STOP:  # the first window is the same on both paths
            diff = max(diff, float(np.abs(cached_outputs(cached) - out_ref).max()))
        assert d.action == a_ref, f"cached and re-encoded decisions differ at step {k}: {d.action} vs {a_ref}"
    warm = slice(2, None)  # the first decisions pay for lazy initialisation
    ms = lambda v: 1e3 * statistics.median(v[warm])  # noqa: E731
    p95 = lambda v: 1e3 * float(np.percentile(v[warm], 95))  # noqa: E731
    m = cached.models
    onnx_ms, onnx_cpu = onnx_times(run, frames, actions, {})
    return {"label": label, "T": m.seq_len, "encoders": len(m.encoders), "params_M": m.n_parameters / 1e6,
            "cached_ms": ms(t_cache), "cached_p95": p95(t_cache), "reencode_ms": ms(t_ref),
            "ratio": ms(t_ref) / ms(t_cache), "max_diff": diff, "cached_cpu": ms(c_cache), "reencode_cpu": ms(c_ref),
            "onnx_ms": onnx_ms, "onnx_cpu": onnx_cpu, "encoded": cached.history.encoded_frames,
            "decisions": decisions}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", action="append", default=None, help="trained run folder(s)")
    ap.add_argument("--preset", action="append", default=None, help="preset architecture(s), untrained weights")
    ap.add_argument("--decisions", type=int, default=30)
    args = ap.parse_args()
    torch.set_num_threads(1)
    runs = [(f"run {Path(r).name}", Path(r)) for r in (args.run or [])]
    presets = args.preset
    if not runs and presets is None:
        if default_run_dir().is_dir():
            runs.append((f"shipped {default_run_dir().name}", default_run_dir()))
        presets = ["cpu", "paper"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for p in presets or []:
            runs.append((f"preset {p} (untrained)", untrained_run(p, Path(tmp) / p)))
        for label, run in runs:
            rows.append(bench_one(label, run, args.decisions))
    print(f"\nOne UltraHiT decision (Stop Model + gate + corrector), 256x256 frame, 1 CPU thread, "
          f"{args.decisions} decisions (median after 2 warm-up)")
    head = (f"{'model':30s} {'T':>2s} {'enc':>3s} {'params M':>8s} {'cached ms':>9s} {'p95':>6s} {'cpu ms':>7s} "
            f"{'re-encode ms':>12s} {'cpu ms':>7s} {'ratio':>6s} {'max |diff|':>10s} {'onnx ms':>7s} {'cpu ms':>7s} "
            f"{'torch/onnx':>10s}")
    print(head + "\n" + "-" * len(head))
    for r in rows:
        print(f"{r['label']:30s} {r['T']:2d} {r['encoders']:3d} {r['params_M']:8.2f} {r['cached_ms']:9.2f} "
              f"{r['cached_p95']:6.2f} {r['cached_cpu']:7.2f} {r['reencode_ms']:12.2f} {r['reencode_cpu']:7.2f} "
              f"{r['ratio']:5.1f}x {r['max_diff']:10.2e} {r['onnx_ms']:7.2f} {r['onnx_cpu']:7.2f} "
              f"{r['cached_ms'] / r['onnx_ms']:9.1f}x")
    for r in rows:
        print(f"{r['label']}: frames encoded per encoder over {r['decisions']} decisions: {r['encoded']}")
    print("ms: wall clock (median, p95); cpu ms: this thread's CPU time (what a busy shared machine inflates less); "
          "ratio: re-encode / cached wall; onnx: the cached decision on ONNX Runtime (the run's export), "
          "torch/onnx: cached wall / onnx wall\ntarget: <= 15 ms per decision (cached) on one core")


if __name__ == "__main__":
    main()
