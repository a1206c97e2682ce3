"""How each model of the hierarchy is trained: Stop Model (+ shared encoder), gate and corrector
per stage and window length, and the E2E baseline. :func:`train_run` runs them in order.

Labels: gate = ``label.gate`` on every frame of the stage; corrector = the 12 actions
on corrective frames only; stop = ``label.stop``; E2E = the action, or class 12 on stop frames.
Only the ``train`` split trains; ``val`` selects the checkpoint; ``test`` is never loaded.
"""
from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..core.atomic import atomic_write_json
from ..models import (
    E2E_STOP_CLASS,
    CausalTransformerPolicy,
    E2EConfig,
    E2EModel,
    EncoderConfig,
    MultiTaskConfig,
    MultiTaskEncoder,
    PolicyConfig,
    StopConfig,
    StopModel,
    load_pretrained,
    save_pretrained,
)
from ..models.encoders import ESTIMATE_KIND, ESTIMATE_NAMES
from ..models.families import STAGES, families
from ..models.io import CONFIG_NAME, CheckpointError, read_config
from .data import FrameTable, WindowSet, unique_frames, windows
from .loop import FitSpec, fit
from .metrics import binary_metrics, macro_metrics
from .presets import STOP_IMBALANCE, TrainPreset

AUX_DIMS = 14  # view scores 2, distances 6, stage logits 2, gate logits 2 per stage
DENSE_RAMP = 0.1  # view-score width over which the dense stop target rises from 0 to 1


def model_dirs(preset: TrainPreset) -> dict[str, list[str]]:
    """Folder names of every model a run of ``preset`` trains, by family (the ``--model`` choices)."""
    return {name: f.folder_names(preset.lengths) for name, f in families().items()}


# ----------------------------------------------------------------------------- helpers

def augment(x: torch.Tensor, gen: torch.Generator | None = None) -> torch.Tensor:
    """Random shifts (up to 1/16 of the side, edge-padded) and gain x U(0.8, 1.2) per frame.

    Draws from torch's global generator by default, which :func:`~.loop.fit` re-seeds every
    epoch, so a resumed run augments exactly as the uninterrupted one."""
    B, _, S, _ = x.shape
    m = max(1, S // 16)
    pad = F.pad(x, (m, m, m, m), mode="replicate")
    dx = torch.randint(0, 2 * m + 1, (B,), generator=gen)
    dy = torch.randint(0, 2 * m + 1, (B,), generator=gen)
    out = torch.stack([pad[i, :, dy[i]:dy[i] + S, dx[i]:dx[i] + S] for i in range(B)])
    gain = 0.8 + 0.4 * torch.rand(B, 1, 1, 1, generator=gen)
    return (out * gain).clamp_(0, 1)


def stop_thresholds(table: FrameTable) -> dict[int, float]:
    """Per stage, the lowest view score at which the expert stopped on train (data-driven)."""
    out = {}
    for s in STAGES:
        m = (table.split == "train") & (table.stage == s) & (table.stop == 1)
        out[s] = float(table.view_scores[m, s - 1].min()) if m.any() else 0.5
    return out


def dense_stop_target(table: FrameTable, idx: np.ndarray, thr: dict[int, float]) -> np.ndarray:
    """Soft stop target: 1 at or above the stage's stop score, ramping down over DENSE_RAMP, and
    1 on every labelled stop frame. It marks "the target view is on screen" on every frame."""
    st = table.stage[idx]
    score = table.view_scores[idx, st - 1]
    t = np.array([thr[int(s)] for s in st])
    y = np.clip((score - (t - DENSE_RAMP)) / DENSE_RAMP, 0.0, 1.0)
    return np.maximum(y, table.stop[idx]).astype(np.float32)


@torch.no_grad()
def encode_all(encoder: nn.Module, table: FrameTable, device: torch.device, batch: int = 512) -> torch.Tensor:
    """Features of every frame of the table (encoder in eval mode), ``[N, F]`` on ``device``."""
    encoder.eval().to(device)
    feats = [encoder(table.tensor(np.arange(lo, min(lo + batch, len(table.frames))), device))
             for lo in range(0, len(table.frames), batch)]
    return torch.cat(feats).float()


def _t(a: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a)).to(device)


def _logits_in_batches(fn: Callable[[np.ndarray], torch.Tensor], n: int, batch: int = 512) -> np.ndarray:
    if n == 0:
        return np.zeros((0, 2), np.float32)
    return torch.cat([fn(np.arange(lo, min(lo + batch, n))).float() for lo in range(0, n, batch)]).cpu().numpy()


# ----------------------------------------------------------------------------- stop model

def encoder_source(folder: Path, want: EncoderConfig) -> Path:
    """The ``pretrained_model`` folder ``folder`` names (an ``ultrahit pretrain`` folder, a run
    folder, whose Stop Model it takes, or a model folder itself), checked to hold an encoder of
    configuration ``want``; reads only its config. An ``estimated_state`` encoder is taken from
    a pre-training of a ``resnet_cifar`` at the same size (its encoder and its head) or from a
    run's ``estimated_state`` Stop Model."""
    folder = Path(folder)
    for sub in ("pretrained_model", "stop/pretrained_model"):
        if (folder / sub / CONFIG_NAME).is_file():
            folder = folder / sub
            break
    try:
        kind, cfg = read_config(folder)
    except CheckpointError as e:
        raise ValueError(f"stop.init_encoder: {e}") from None
    have = getattr(cfg, "encoder", None)
    if not isinstance(have, EncoderConfig):
        raise ValueError(f"stop.init_encoder: {folder} holds a {kind}, which has no image encoder")
    if want.kind == ESTIMATE_KIND and isinstance(cfg, MultiTaskConfig):
        if have != EncoderConfig("resnet_cifar", want.img_size) or cfg.hidden or cfg.target_names != ESTIMATE_NAMES:
            raise ValueError(f"stop.init_encoder: an estimated_state encoder reads a resnet_cifar pre-trained at "
                             f"{want.img_size} px with a linear head over the current targets; {folder} holds a "
                             f"{have.kind} at {have.img_size} px (head hidden={cfg.hidden}, "
                             f"{len(cfg.target_names)} targets)")
        return folder
    if have != want:
        raise ValueError(f"stop.init_encoder: {folder} holds a {have.kind} encoder at {have.img_size} px; this Stop "
                         f"Model needs {want.kind} at {want.img_size} px (stop.encoder, img_size)")
    return folder


def load_encoder_weights(encoder: nn.Module, folder: Path) -> Path:
    """Copy the encoder of the model in ``folder`` (see :func:`encoder_source`) into ``encoder``;
    returns the folder read."""
    src = encoder_source(folder, encoder.config)
    model = load_pretrained(src)
    if encoder.config.kind == ESTIMATE_KIND and isinstance(model, MultiTaskEncoder):
        encoder.net.load_state_dict(model.encoder.net.state_dict())
        encoder.head.load_state_dict(model.head.state_dict())
    else:
        encoder.load_state_dict(model.encoder.state_dict())
    return src


def train_stop(table: FrameTable, preset: TrainPreset, out: Path, device: torch.device, resume: bool,
               train_config: dict[str, Any], log: Callable[[str], None] = print,
               on_step: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Stop Model (and, with ``aux_weight``, the run's shared encoder) in ``out/stop``; then the
    imbalance study."""
    out = Path(out) / "stop"
    tr, va = table.indices("train"), table.indices("val")
    thr = stop_thresholds(table)
    rec = preset.stop
    cfg = StopConfig(EncoderConfig(rec.encoder, preset.img_size), aux_dims=AUX_DIMS if rec.aux_weight else 0,
                     dropout=preset.architecture.dropout)
    torch.manual_seed(preset.seed)  # same initial weights on every run of the preset and seed
    model = StopModel(cfg)
    if rec.init_encoder:
        src = load_encoder_weights(model.encoder, Path(rec.init_encoder))
        log(f"[stop] encoder initialised from {src}{' (frozen)' if rec.freeze_encoder else ''}")
    if rec.freeze_encoder:
        model.encoder.requires_grad_(False)
    dist_std = np.nanstd(table.distances[tr], axis=0) + 1e-6
    dist_mean = np.nanmean(table.distances[tr], axis=0)
    y_dense = dense_stop_target(table, np.arange(len(table.frames)), thr)
    pos_w = float((table.stop[tr] == 0).sum() / max((table.stop[tr] == 1).sum(), 1))

    def step(net: nn.Module, b: np.ndarray) -> tuple[torch.Tensor, int, int]:
        idx = tr[b]
        x = table.tensor(idx)
        if preset.augment:
            x = augment(x)
        x, stage = x.to(device), _t(table.stage[idx], device)
        if rec.freeze_encoder:
            model.encoder.eval()  # fit sets train mode each epoch; frozen batch-norm statistics must not move
        if cfg.aux_dims:
            logits, aux = net(x, stage, with_aux=True)
        else:
            logits, aux = net(x, stage), None
        y = _t(y_dense[idx], device)
        # Dense soft targets carry the view-score signal on every frame (the stop label marks one
        # frame per stage, too few to learn "the target view is on screen" from); the labelled
        # stop frames are up-weighted by the class ratio so the 2 % positives are not drowned.
        w = 1.0 + (pos_w - 1.0) * _t(table.stop[idx], device).float() * 0.1
        loss = (w * -(y * F.log_softmax(logits, -1)[:, 1] + (1 - y) * F.log_softmax(logits, -1)[:, 0])).mean()
        if aux is not None:
            aux = aux.float()
            vs = _t(table.view_scores[idx], device)
            dist = _t((table.distances[idx] - dist_mean) / dist_std, device)
            dm = torch.isfinite(dist)
            g_logits = aux[:, 10:14].reshape(-1, 2, 2)[torch.arange(len(idx)), stage - 1]
            loss = loss + rec.aux_weight * (
                F.mse_loss(aux[:, :2], vs) + 0.1 * F.mse_loss(aux[:, 2:8][dm], dist[dm])
                + 0.5 * F.cross_entropy(aux[:, 8:10], stage - 1)
                + F.cross_entropy(g_logits, _t(table.gate[idx], device)))
        pred = logits.argmax(-1)
        return loss, int((pred == _t(table.stop[idx], device)).sum()), len(idx)

    def validate(m: nn.Module) -> dict[str, float]:
        logits = _logits_in_batches(lambda b: m(table.tensor(va[b], device), _t(table.stage[va[b]], device)), len(va))
        r = binary_metrics(table.stop[va], logits.argmax(-1))
        return {"f1": r["f1"], "accuracy": r["accuracy"], "precision": r["precision"], "recall": r["recall"]}

    opt = preset.optimiser
    spec = FitSpec("stop", out, len(tr), rec.epochs, opt.batch_size, opt.cnn_lr, opt.weight_decay,
                   opt.min_lr, seed=preset.seed, select="f1", train_config={**train_config, "model": "stop",
                                                             "stop_thresholds": thr, "dense_ramp": DENSE_RAMP,
                                                             "init_encoder": rec.init_encoder,
                                                             "encoder_frozen": rec.freeze_encoder})
    res = fit(model, spec, step, validate, device, resume, on_step, log)
    res["imbalance"] = stop_imbalance_study(table, out, preset, device, thr, log)
    return res


def _fit_linear(feats: torch.Tensor, stage: torch.Tensor, y: np.ndarray, soft: np.ndarray, method: str,
                init: nn.Linear, steps: int = 300, seed: int = 0) -> nn.Linear:
    """Fit the Stop Model's final layer on frozen features with one imbalance method."""
    torch.manual_seed(seed)
    lin = nn.Linear(init.in_features, init.out_features).to(feats.device)
    lin.load_state_dict(init.state_dict())
    opt = torch.optim.Adam(lin.parameters(), lr=3e-3, weight_decay=1e-3)
    yt = torch.from_numpy(y).to(feats.device)
    st = torch.from_numpy(soft).to(feats.device)
    n_pos, n = max(int(y.sum()), 1), len(y)
    w = torch.tensor([n / (2 * (n - n_pos)), n / (2 * n_pos)], device=feats.device)
    p = np.where(y == 1, 0.5 / n_pos, 0.5 / max(n - n_pos, 1))
    rng = np.random.default_rng(seed)
    from ..models.stop import select_stage
    for _ in range(steps):
        if method == "sampling":
            b = torch.from_numpy(rng.choice(n, size=min(n, 512), p=p / p.sum()))
        else:
            b = torch.from_numpy(rng.choice(n, size=min(n, 512), replace=False))
        logits = select_stage(lin(feats[b]), stage[b], 2)
        if method == "weights":
            loss = F.cross_entropy(logits, yt[b], weight=w)
        elif method == "smoothing":
            loss = F.cross_entropy(logits, yt[b], label_smoothing=0.1)
        elif method == "dense":
            lp = F.log_softmax(logits, -1)
            loss = -(st[b] * lp[:, 1] + (1 - st[b]) * lp[:, 0]).mean()
        else:
            loss = F.cross_entropy(logits, yt[b])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return lin


def stop_imbalance_study(table: FrameTable, out: Path, preset: TrainPreset, device: torch.device,
                         thr: dict[int, float], log: Callable[[str], None] = print) -> dict[str, Any]:
    """Measure weights / sampling / label smoothing / dense view-score targets (and none) for
    the Stop Model's final layer on its frozen encoder; keep the best on val F1 (or the preset's)."""
    from ..models.stop import select_stage
    model = load_pretrained(out / "pretrained_model", expected_type=StopModel.model_type).to(device)
    feats = encode_all(model.encoder, table, device)
    tr, va = table.indices("train"), table.indices("val")
    st = torch.from_numpy(table.stage).to(device)
    soft = dense_stop_target(table, np.arange(len(table.frames)), thr)
    results: dict[str, Any] = {}
    heads = {}
    methods = STOP_IMBALANCE if preset.stop.imbalance == "auto" else (preset.stop.imbalance,)
    with torch.no_grad():
        base = binary_metrics(table.stop[va], select_stage(model.head(feats[va]), st[va], 2).argmax(-1).cpu().numpy())
    results["trained_head"] = base
    for m in methods:
        with torch.enable_grad():
            lin = _fit_linear(feats[tr], st[tr], table.stop[tr], soft[tr], m, model.head)
        with torch.no_grad():
            pred = select_stage(lin(feats[va]), st[va], 2).argmax(-1).cpu().numpy()
        results[m] = binary_metrics(table.stop[va], pred)
        heads[m] = lin
        log(f"[stop] imbalance '{m}': val F1 {results[m]['f1']:.3f} (P {results[m]['precision']:.2f} "
            f"R {results[m]['recall']:.2f})")
    best = max(methods, key=lambda k: results[k]["f1"])
    chosen = best if results[best]["f1"] > base["f1"] or preset.stop.imbalance != "auto" else "trained_head"
    if chosen != "trained_head":
        model.head.load_state_dict(heads[chosen].state_dict())
        tc = json.loads((out / "pretrained_model" / "train_config.json").read_text())
        save_pretrained(model, out / "pretrained_model", {**tc, "stop_head": chosen})
    summary = {"methods": results, "chosen": chosen,
               "note": "final linear layer refit on frozen encoder features, selected on val F1"}
    atomic_write_json(out / "imbalance.json", summary)
    log(f"[stop] final layer: {chosen}")
    return summary


# ----------------------------------------------------------------------------- gate / corrector

def policy_config(preset: TrainPreset, task: str, stage: int, T: int) -> PolicyConfig:
    """The gate / corrector configuration a preset trains (its transformer is the preset's
    :class:`~.presets.Architecture`, field for field)."""
    shared = preset.heads.shared_encoder
    enc = EncoderConfig(preset.stop.encoder if shared else preset.heads.encoder, preset.img_size)
    return PolicyConfig(task=task, stage=stage, seq_len=T, encoder=enc, **asdict(preset.architecture),
                        encoder_ref="../../stop/pretrained_model" if shared else None)


def policy_samples(table: FrameTable, task: str, split: str, stage: int, T: int,
                   keep: np.ndarray | None = None) -> tuple[WindowSet, np.ndarray]:
    """(windows, targets): gate on every frame of the stage; corrector on corrective frames;
    ``keep`` (bool per frame) leaves out the frames it is False on as targets."""
    ws = windows(table, split, stage, T)
    if keep is not None:
        ws = ws.subset(keep[ws.step])
        if len(ws) == 0:
            raise ValueError(f"no frames of split {split!r}, stage {stage} are left as targets")
    if task == "corrector":
        target = table.target_action
        ws = ws.subset((table.gate[ws.step] == 1) & (target[ws.step] >= 0))
        if len(ws) == 0:
            raise ValueError(f"no corrective frames in split {split!r}, stage {stage}: the corrector cannot train")
        return ws, target[ws.step]
    return ws, table.gate[ws.step]


def predict_policy(model: CausalTransformerPolicy, table: FrameTable, ws: WindowSet, device: torch.device,
                   feats: torch.Tensor | None = None) -> np.ndarray:
    """Logits ``[M, classes]`` of a policy on windows (cached features if given)."""
    model.eval().to(device)

    def fn(b: np.ndarray) -> torch.Tensor:
        hist = _t(ws.action_history[b], device)
        if feats is not None:
            return model(feats[_t(ws.window[b], device)], hist)
        u, inv = unique_frames(ws.window[b])
        return model(table.tensor(u, device), hist, inverse=_t(inv, device))

    with torch.no_grad():
        return _logits_in_batches(fn, len(ws), batch=256)


def train_policy(table: FrameTable, preset: TrainPreset, task: str, stage: int, T: int, out: Path,
                 device: torch.device, resume: bool, train_config: dict[str, Any],
                 feats: torch.Tensor | None, log: Callable[[str], None] = print,
                 on_step: Callable[[int, int], None] | None = None,
                 init_from: Path | None = None, keep: np.ndarray | None = None,
                 history_dropout: float = 0.0) -> dict[str, Any]:
    """One gate or corrector (``task``) for one stage and window length.

    ``init_from``: a ``pretrained_model`` folder of the same configuration to start from (a
    DAgger round fine-tunes the previous round's model) instead of fresh weights. ``keep``: the
    frames that may be targets (DAgger leaves out those the runtime's force guard answers).
    ``history_dropout``: chance that each past action of a training window is replaced by the
    pad token, so the model cannot lean on "repeat the last action" (the copycat problem of
    policies that see their own past actions, Wen et al. 2020)."""
    cfg = policy_config(preset, task, stage, T)
    torch.manual_seed(preset.seed)
    model = CausalTransformerPolicy(cfg)
    if init_from is not None:
        prev = load_pretrained(init_from, expected_type=CausalTransformerPolicy.model_type, expected_config=cfg)
        model.load_state_dict(prev.state_dict())
    if preset.heads.shared_encoder:
        shared = load_pretrained(out / "stop" / "pretrained_model", expected_type=StopModel.model_type)
        model.encoder.load_state_dict(shared.encoder.state_dict())
        model.encoder.requires_grad_(False)
        if feats is None:
            raise ValueError("heads.shared_encoder needs the cached features of the shared encoder")
    tr_ws, tr_y = policy_samples(table, task, "train", stage, T, keep)
    va_ws, va_y = policy_samples(table, task, "val", stage, T, keep)
    ncls = cfg.num_classes

    def step(net: nn.Module, b: np.ndarray) -> tuple[torch.Tensor, int, int]:
        hist, y = _t(tr_ws.action_history[b], device), _t(tr_y[b], device)
        if history_dropout > 0 and hist.numel():
            hist = torch.where(torch.rand(hist.shape, device=device) < history_dropout,
                               torch.full_like(hist, cfg.pad_action), hist)
        if feats is not None:
            logits = net(feats[_t(tr_ws.window[b], device)], hist)
        else:  # end to end: each distinct frame of the batch encoded once
            u, inv = unique_frames(tr_ws.window[b])
            logits = net(table.tensor(u, device), hist, inverse=_t(inv, device))
        loss = F.cross_entropy(logits.float(), y)
        return loss, int((logits.argmax(-1) == y).sum()), len(b)

    def validate(m: nn.Module) -> dict[str, float]:
        pred = predict_policy(m, table, va_ws, device, feats).argmax(-1)
        r = binary_metrics(va_y, pred) if task == "gate" else macro_metrics(va_y, pred, ncls)
        return {k: r[k] for k in ("accuracy", "precision", "recall", "f1")}

    name = f"{task}_s{stage}_T{T}"
    opt = preset.optimiser
    spec = FitSpec(name, out / name, len(tr_ws), preset.heads.epochs, opt.batch_size, opt.lr,
                   opt.weight_decay, opt.min_lr, seed=preset.seed, select="f1",
                   train_config={**train_config, "model": name, "labels": "label.gate" if task == "gate"
                                 else "action on corrective frames (label.gate == 1)",
                                 "restart_at_stage_change": True})
    return fit(model, spec, step, validate, device, resume, on_step, log)


# ----------------------------------------------------------------------------- e2e

def e2e_targets(table: FrameTable, idx: np.ndarray) -> np.ndarray:
    """The 13-way target: the action, or E2E_STOP_CLASS on stop frames."""
    a = table.target_action[idx]
    return np.where((table.stop[idx] == 1) | (a < 0), E2E_STOP_CLASS, a)


def train_e2e(table: FrameTable, preset: TrainPreset, out: Path, device: torch.device, resume: bool,
              train_config: dict[str, Any], log: Callable[[str], None] = print,
              on_step: Callable[[int, int], None] | None = None, feats: torch.Tensor | None = None) -> dict[str, Any]:
    """The UltraBot-style single-frame baseline: from scratch, or (``e2e.shared_encoder``) its
    classifier on the run's frozen Stop Model encoder, on that encoder's cached ``feats``."""
    tr, va = table.indices("train"), table.indices("val")
    torch.manual_seed(preset.seed)
    rec = preset.e2e
    shared = rec.shared_encoder
    enc = EncoderConfig(preset.stop.encoder if shared else rec.encoder, preset.img_size)
    model = E2EModel(E2EConfig(enc, dropout=preset.architecture.dropout,
                               encoder_ref="../../stop/pretrained_model" if shared else None))
    if shared:
        if feats is None:
            raise ValueError("e2e.shared_encoder needs the cached features of the shared encoder")
        stop = load_pretrained(out / "stop" / "pretrained_model", expected_type=StopModel.model_type)
        model.encoder.load_state_dict(stop.encoder.state_dict())
        model.encoder.requires_grad_(False)
    else:
        feats = None
    dist_std = np.nanstd(table.distances[tr], axis=0) + 1e-6
    dist_mean = np.nanmean(table.distances[tr], axis=0)

    def inputs(idx: np.ndarray, train: bool) -> torch.Tensor:
        if feats is not None:
            return feats[_t(idx, device)]
        x = table.tensor(idx)
        return (augment(x) if train and preset.augment else x).to(device)

    def step(net: nn.Module, b: np.ndarray) -> tuple[torch.Tensor, int, int]:
        idx = tr[b]
        logits, d = net(inputs(idx, True), _t(table.stage[idx], device))
        y = _t(e2e_targets(table, idx), device)
        loss = model.loss(logits.float(), d.float(), y, _t((table.distances[idx] - dist_mean) / dist_std, device),
                          stop_weight=rec.stop_weight)
        return loss, int((logits.argmax(-1) == y).sum()), len(idx)

    def validate(m: nn.Module) -> dict[str, float]:
        logits = _logits_in_batches(lambda b: m(inputs(va[b], False), _t(table.stage[va[b]], device))[0], len(va))
        r = macro_metrics(e2e_targets(table, va), logits.argmax(-1), 13)
        return {k: r[k] for k in ("accuracy", "precision", "recall", "f1")}

    opt = preset.optimiser
    spec = FitSpec("e2e", out / "e2e", len(tr), rec.epochs, opt.batch_size, opt.cnn_lr,
                   opt.weight_decay, opt.min_lr, seed=preset.seed, select="f1",
                   train_config={**train_config, "model": "e2e", "stop_weight": rec.stop_weight,
                                 "encoder": "run's Stop Model, frozen" if shared else "own, from scratch",
                                 "distance_mean": dist_mean.tolist(),
                                 "distance_std": dist_std.tolist()})
    return fit(model, spec, step, validate, device, resume, on_step, log)
