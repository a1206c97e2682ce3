"""``ultrahit pretrain``: the shared image encoder pre-trained on privileged targets.

Every simulated frame comes with what the privileged expert decides on (``label.expert_state``)
and, in view datasets (``ultrahit views``), the success test at that pose: never read by a
runtime policy, but dense, exact training targets for the encoder all of UltraHiT's heads read.
This trains an encoder and a multi-task head (:class:`~ultrahit.models.pretrain.MultiTaskEncoder`)
on one or more such datasets; a Stop Model then starts from the encoder (``stop.init_encoder``).
Targets (the head's ``target_names``):

* ``state:*``: the state features (``state_features``), less ``s2_focus_known`` (the stage in
  disguise); ``s1_*`` count on stage-1 frames, ``s2_*`` on stage 2, force and step count on
  both, and a feature whose raw variables are NaN is left out, never taught as the 0 it is
  stored as. Smooth-L1, BCE for the 0/1 features (:data:`BINARY_STATE`).
* ``view_score:*``: both view scores (smooth-L1); ``stage:2``: the stage (BCE);
* ``success:*``: the success test at the pose (``label.success`` where the dataset has it), one
  logit per stage, the frame's stage picks its own (BCE).

Training frames are augmented as a real scanner varies them, in dB on the echo envelope, which
the log-compressed display turns into grey-level offsets (gain, a time-gain-compensation ramp
over depth, speckle-like multiplicative noise), and shifted a little. ``train`` episodes train,
``val`` picks the saved epoch, ``test`` frames are dropped as soon as they are decoded.
``OUT/``: ``pretrained_model/``, ``training_state/`` (``--resume``), ``metrics.jsonl``,
``pretrain.json`` (settings, datasets, results), ``curves.png``, the card ``README.md``.
"""
from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..core.atomic import atomic_write_json
from ..core.paths import recorded_path
from ..core.settings import override, setting_changes
from ..data import DatasetReader
from ..data.schema import EXPERT_STATE_FEATURES, EXPERT_STATE_KEY
from ..models import CheckpointError, EncoderConfig, MultiTaskConfig, MultiTaskEncoder, load_pretrained
from ..models.encoders import BINARY_ESTIMATES, ESTIMATE_NAMES, STATE_TARGET_NAMES
from ..policies.expert_rule import state_features
from .data import FrameTable, TrainingDataError, pick_train_subjects
from .loop import FitSpec, fit, pick_device
from .metrics import binary_metrics
from .report import write_pretrain_card, write_pretrain_curves
from .run import git_commit

STATE_TARGETS = STATE_TARGET_NAMES
BINARY_STATE = tuple(n.split(":", 1)[1] for n in BINARY_ESTIMATES if n.startswith("state:"))
#: The signed errors the rule corrects; their sign accuracy counts frames beyond the tolerance,
#: which is asinh(1) in feature units.
SIGNED = ("s1_lateral", "s1_yaw", "s1_roll", "s1_pitch", "s2_dx", "s2_dy", "s2_roll", "s2_pitch", "s2_yaw")
SIGN_BEYOND = float(np.arcsinh(1.0))
SUCCESS_KEY = "label.success"
RECORD = "pretrain.json"
NS = len(STATE_TARGETS)
TARGET_NAMES = ESTIMATE_NAMES  # the head's columns; an ``estimated_state`` encoder reads the same


@dataclass(frozen=True)
class PretrainConfig:
    """Encoder pre-training; the defaults are the ``cpu`` preset.

    Attributes:
        encoder / img_size: the encoder kind (``resnet_cifar`` keeps a 6x6 map at 48 px) and input
            side; a Stop Model started from it must use the same.
        hidden / dropout: the head (``MultiTaskConfig``); 0 hidden units: one linear layer.
        epochs / batch_size / lr / weight_decay / min_lr / seed: Adam, cosine schedule to ``min_lr``;
            the seed sets initial weights, batch order and augmentation.
        state_weight / view_score_weight / success_weight / stage_weight: loss weights.
        augment: augmentation of training frames (never val): gain uniform in +-``gain_db``; a TGC
            ramp, a gain change from the top to the bottom of the image in +-``tgc_db``; per-pixel
            multiplicative noise of std uniform in [0, ``speckle_db``]; shifts up to ``shift`` of
            the side; ``display_range_db``: the renderer's displayed dynamic range (dB to grey).
        device / threads: ``auto`` (CUDA when present), ``cpu`` or ``cuda``; torch CPU threads.
        init: an earlier pre-training (its folder or ``pretrained_model``) of the same encoder and
            head whose weights this one starts from, so the compute spent on it is kept when the
            data grows (``None``: fresh weights from ``seed``).
        variant_weight: how much more often a training frame of a subject with an ICA variant
            (``SubjectParams.ica_variant``: kink, coil, medial take-off) is drawn than one of a
            plain ICA (1: every frame once per epoch, shuffled; else drawn with replacement,
            an epoch the same number of frames). The variants are a quarter of the anatomies
            and where the learned policy fails most.
        train_subjects: train on the frames of this many training anatomies only (``None``:
            all), drawn from the union of every dataset's training anatomies by a seeded
            permutation of their sorted ids, so a smaller set is inside a larger one; val frames
            are kept whole. A perception learning curve and resolution studies use it.
        dataset_shares: the share of each epoch drawn from each ``--data`` dataset's train
            frames, in their order (with replacement; empty: every frame as likely as any
            other). A small DAgger aggregate beside a large view dataset keeps its weight.
        epoch_frames: frames per epoch (``None``: the train frames), so an epoch over a large
            view dataset stays short enough to checkpoint.
    """

    name: str = "cpu"
    encoder: str = "resnet_cifar"
    img_size: int = 48
    hidden: int = 0
    dropout: float = 0.0
    epochs: int = 12
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    min_lr: float = 1e-5
    seed: int = 0
    state_weight: float = 1.0
    view_score_weight: float = 1.0
    success_weight: float = 0.5
    stage_weight: float = 0.1
    augment: bool = True
    gain_db: float = 6.0
    tgc_db: float = 6.0
    speckle_db: float = 3.0
    shift: float = 0.0625
    display_range_db: float = 55.0
    device: str = "auto"
    threads: int = 1
    init: str | None = None
    variant_weight: float = 1.0
    train_subjects: int | None = None
    dataset_shares: tuple[float, ...] = ()
    epoch_frames: int | None = None

    def __post_init__(self) -> None:
        for k in ("epochs", "batch_size", "threads"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{k} must be a positive integer, got {v!r}")
        weights = [self.state_weight, self.view_score_weight, self.success_weight, self.stage_weight]
        if min(weights) < 0 or sum(weights) <= 0:
            raise ValueError(f"the loss weights must be >= 0 with a positive sum, got {weights}")
        if min(self.gain_db, self.tgc_db, self.speckle_db) < 0 or self.display_range_db <= 0:
            raise ValueError("gain_db, tgc_db and speckle_db must be >= 0 and display_range_db > 0")
        if not 0.0 < self.variant_weight <= 20.0:
            raise ValueError(f"variant_weight must be in (0, 20], got {self.variant_weight!r}")
        n = self.train_subjects
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ValueError(f"train_subjects must be a positive integer (or None: all), got {n!r}")
        object.__setattr__(self, "dataset_shares", tuple(float(x) for x in self.dataset_shares))
        if self.dataset_shares and (min(self.dataset_shares) < 0 or sum(self.dataset_shares) <= 0):
            raise ValueError(f"dataset_shares must be >= 0 with a positive sum, got {list(self.dataset_shares)}")
        e = self.epoch_frames
        if e is not None and (isinstance(e, bool) or not isinstance(e, int) or e < 1):
            raise ValueError(f"epoch_frames must be a positive integer (or None: the train frames), got {e!r}")
        if not 0.0 <= self.shift < 0.25:
            raise ValueError(f"shift must be a fraction of the side in [0, 0.25), got {self.shift!r}")
        self.model_config()  # the encoder kind, size and head, checked by the model's config

    def model_config(self) -> MultiTaskConfig:
        """The configuration of the model this trains."""
        return MultiTaskConfig(EncoderConfig(self.encoder, self.img_size), TARGET_NAMES, self.hidden, self.dropout)

    def recipe(self) -> dict[str, Any]:
        """What changes the result (not ``device`` / ``threads``), as a resume compares it."""
        out = {k: v for k, v in asdict(self).items() if k not in ("device", "threads")}
        if self.variant_weight == 1.0:  # as folders written before it existed record it
            del out["variant_weight"]
        for k, unset in (("train_subjects", None), ("dataset_shares", ()), ("epoch_frames", None)):
            if out[k] == unset:
                del out[k]
        return out


PRESETS: dict[str, PretrainConfig] = {
    "cpu": PretrainConfig(),
    "tiny": PretrainConfig("tiny", img_size=32, epochs=2, batch_size=16),  # tests: seconds
}


def get_pretrain_preset(name: str, overrides: Mapping[str, Any] | None = None) -> PretrainConfig:
    """A preset by name with ``{field: value}`` overrides (``--set``), each checked against its type."""
    if name not in PRESETS:
        raise ValueError(f"unknown pretrain preset {name!r}; choose one of {', '.join(PRESETS)}")
    return override(PRESETS[name], overrides or {}, flag="--set", fixed=("name",))


@dataclass
class PretrainData:
    """The train and val frames of every dataset, with their targets (concatenated)."""

    frames: np.ndarray  # uint8 [N, S, S]
    split: np.ndarray  # "train" / "val" per frame
    stage: np.ndarray  # int64 [N]
    state: np.ndarray  # float32 [N, NS], STATE_TARGETS
    state_mask: np.ndarray  # bool [N, NS]: where each state target counts
    view_scores: np.ndarray  # float32 [N, 2]
    success: np.ndarray  # float32 [N], NaN where the dataset has no success test
    datasets: list[dict[str, Any]]
    variant: np.ndarray | None = None  # the subject's ICA variant per frame ("unknown" without its parameters)
    subject: np.ndarray | None = None  # the subject id per frame
    dataset: np.ndarray | None = None  # the index of the frame's dataset in the list loaded

    def keep_train_subjects(self, n: int, seed: int = 0) -> list[str]:
        """Drop the training frames of all but ``n`` training anatomies (val frames stay); the
        ``n`` are a seeded permutation's first of the sorted ids, nested across ``n``. Returns them."""
        if self.subject is None:
            raise TrainingDataError("train_subjects needs the subject of every frame; these data carry none")
        kept = pick_train_subjects(self.subject[self.split == "train"].tolist(), n, seed, "the datasets together")
        keep = (self.split != "train") | np.isin(self.subject, kept)
        for f in ("frames", "split", "stage", "state", "state_mask", "view_scores", "success", "variant", "subject",
                  "dataset"):
            if getattr(self, f) is not None:
                setattr(self, f, getattr(self, f)[keep])
        return kept


def state_targets(raw: np.ndarray, stage: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(:data:`STATE_TARGETS` features, where each counts) of ``label.expert_state`` rows."""
    cols = [EXPERT_STATE_FEATURES.index(n) for n in STATE_TARGETS]
    raw = np.asarray(raw, dtype=np.float64)
    # Which features depend on an unknown raw variable: fill the NaNs with huge values of either
    # sign; a feature that comes out different reads one (state_features stores NaN as 0).
    hi, lo = (state_features(np.where(np.isnan(raw), v, raw))[:, cols] for v in (1e6, -1e6))
    mask = hi == lo
    for j, n in enumerate(STATE_TARGETS):
        if n.startswith(("s1_", "s2_")):
            mask[:, j] &= stage == int(n[1])
    return state_features(raw)[:, cols], mask


def _variants(episodes: list[dict[str, Any]]) -> dict[str, str]:
    """Subject id -> its ICA variant, from the parameters each episode records."""
    from ..anatomy import Subject

    out: dict[str, str] = {}
    for e in episodes:
        sid = e.get("subject_id")
        if sid in out:
            continue
        try:
            out[sid] = Subject.from_json(e.get("subject_json") or "").params.ica_variant
        except ValueError:
            out[sid] = "unknown"  # an episode recorded without the subject's parameters
    return out


def load_data(paths: Sequence[Path], img_size: int, train_subjects: int | None = None,
              seed: int = 0) -> PretrainData:
    """Decode every dataset at ``img_size`` and build the targets; test episodes are dropped.
    ``train_subjects=n`` keeps the training frames of ``n`` anatomies of all the datasets
    together (:meth:`PretrainData.keep_train_subjects`, the same draw), and decodes no others."""
    decode = None
    if train_subjects is not None:
        # The draw needs only the episode tables; decoding every frame first would cost the
        # whole view dataset's decoding for a curve point that uses a tenth of it.
        ids = [r["subject_id"] for root in paths for r in DatasetReader(root).all_episode_rows
               if r["split"] == "train"]
        chosen = set(pick_train_subjects(ids, train_subjects, seed, "the datasets together"))
        decode = lambda r: r["split"] == "val" or (r["split"] == "train" and r["subject_id"] in chosen)  # noqa: E731
    parts: list[dict[str, np.ndarray]] = []
    records = []
    for k, root in enumerate(paths):
        table = FrameTable.load(root, img_size, decode_episode=decode)
        feats = table.reader.schema.features
        if EXPERT_STATE_KEY not in feats:
            raise TrainingDataError(f"dataset {root} has no {EXPERT_STATE_KEY}, the targets encoder pre-training "
                                    f"learns; record one with `ultrahit views` or `ultrahit generate` (both store it)")
        keep = np.isin(table.split, ("train", "val"))
        stage = table.stage[keep]
        state, mask = state_targets(table.reader.column(EXPERT_STATE_KEY)[keep], stage)
        has_success = SUCCESS_KEY in feats
        success = (table.reader.column(SUCCESS_KEY)[keep].astype(np.float32) if has_success
                   else np.full(len(stage), np.nan, np.float32))
        variant_of = _variants(table.reader.episodes)
        variant = np.array([variant_of.get(s, "unknown") for s in table.subject[keep].tolist()], dtype=object)
        parts.append({"frames": table.frames[keep], "split": table.split[keep], "stage": stage, "state": state,
                      "state_mask": mask, "view_scores": table.view_scores[keep], "success": success,
                      "variant": variant, "subject": table.subject[keep], "dataset": np.full(len(stage), k)})
        records.append({"path": recorded_path(root), "fingerprint": table.fingerprint, "success_test": has_success,
                        **{f"{s}_frames": int((table.split == s).sum()) for s in ("train", "val")}})
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return PretrainData(**cat, datasets=records)


def augment(x: torch.Tensor, cfg: PretrainConfig) -> torch.Tensor:
    """Shift, gain, TGC ramp and speckle-like noise on frames ``[B, 1, S, S]`` in [0, 1].

    Draws from torch's global generator, which :func:`~.loop.fit` re-seeds every epoch, so a
    resumed run augments exactly as the uninterrupted one."""
    B, _, S, _ = x.shape
    m = int(round(cfg.shift * S))
    if m:
        pad = F.pad(x, (m, m, m, m), mode="replicate")
        dx, dy = torch.randint(0, 2 * m + 1, (B,)), torch.randint(0, 2 * m + 1, (B,))
        x = torch.stack([pad[i, :, dy[i]:dy[i] + S, dx[i]:dx[i] + S] for i in range(B)])
    sym = lambda: torch.rand(B, 1, 1, 1) * 2 - 1  # noqa: E731
    depth = torch.linspace(-0.5, 0.5, S).view(1, 1, S, 1)  # rows are depth, the skin at the top
    db = cfg.gain_db * sym() + cfg.tgc_db * sym() * depth
    db = db + cfg.speckle_db * torch.rand(B, 1, 1, 1) * torch.randn_like(x)
    return (x + db / cfg.display_range_db).clamp_(0.0, 1.0)


def _targets(d: PretrainData, idx: np.ndarray, device: torch.device) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(getattr(d, k)[idx]).to(device) for k in ("state", "state_mask", "view_scores",
                                                                          "success", "stage")}


def _masked_mean(loss: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over the columns that have entries of each column's mean over its entries."""
    n = mask.sum(0)
    per = (loss * mask).sum(0) / n.clamp_min(1)
    return per[n > 0].mean() if bool((n > 0).any()) else loss.sum() * 0


def losses(pred: torch.Tensor, y: dict[str, torch.Tensor], cfg: PretrainConfig) -> tuple[torch.Tensor, int, int]:
    """(weighted loss, correct, count of the binary predictions) of predictions ``[B, targets]``."""
    pred = pred.float()
    binary = torch.tensor([n in BINARY_STATE for n in STATE_TARGETS], device=pred.device)
    ps, ys = pred[:, :NS], y["state"]
    per = torch.where(binary, F.binary_cross_entropy_with_logits(ps, ys.clamp(0, 1), reduction="none"),
                      F.smooth_l1_loss(ps, ys, reduction="none"))
    state = _masked_mean(per, y["state_mask"])
    view = F.smooth_l1_loss(pred[:, NS:NS + 2], y["view_scores"])
    s_logit = pred[:, NS + 2:NS + 4].gather(1, (y["stage"].long() - 1).clamp(0, 1)[:, None])[:, 0]
    have = torch.isfinite(y["success"])
    success = (F.binary_cross_entropy_with_logits(s_logit[have], y["success"][have]) if bool(have.any())
               else pred.sum() * 0)
    is2 = (y["stage"] == 2).float()
    stage = F.binary_cross_entropy_with_logits(pred[:, NS + 4], is2)
    loss = (cfg.state_weight * state + cfg.view_score_weight * view + cfg.success_weight * success
            + cfg.stage_weight * stage)
    bm = y["state_mask"] & binary
    right = int((((ps > 0) == (ys > 0.5)) & bm).sum()) + int(((s_logit > 0) == (y["success"] > 0.5))[have].sum())
    right += int(((pred[:, NS + 4] > 0).float() == is2).sum())
    return loss, right, int(bm.sum()) + int(have.sum()) + len(pred)


@torch.no_grad()
def predict(model: MultiTaskEncoder, d: PretrainData, idx: np.ndarray, device: torch.device) -> np.ndarray:
    """Head outputs ``[len(idx), targets]`` (eval mode, no augmentation)."""
    model.eval().to(device)
    out = [model(torch.from_numpy(d.frames[idx[lo:lo + 256]]).to(device).float().div_(255.0)[:, None]).float().cpu()
           for lo in range(0, len(idx), 256)]
    return torch.cat(out).numpy() if out else np.zeros((0, len(TARGET_NAMES)), np.float32)


def _r2(y: np.ndarray, p: np.ndarray) -> float:
    sst = float(((y - y.mean()) ** 2).sum()) if len(y) > 1 else 0.0
    return 1.0 - float(((y - p) ** 2).sum()) / sst if sst > 1e-12 else float("nan")


def _rate(hit: np.ndarray) -> float:
    return float(np.mean(hit)) if len(hit) else float("nan")


def evaluate(pred: np.ndarray, d: PretrainData, idx: np.ndarray) -> dict[str, float | None]:
    """Per target on the frames ``idx``: ``r2.*``, ``sign.*`` (signed errors beyond tolerance),
    ``acc.*`` (binary), ``n.*`` (frames it counts on); ``state_r2``: mean R² of the state features
    (each clipped at -1)."""
    out: dict[str, float] = {}
    y, m, stage = d.state[idx], d.state_mask[idx], d.stage[idx]
    for j, n in enumerate(STATE_TARGETS):
        yt, yp = y[m[:, j], j], pred[m[:, j], j]
        out[f"n.{n}"] = float(len(yt))
        if n in BINARY_STATE:
            out[f"acc.{n}"] = _rate((yp > 0) == (yt > 0.5))
            continue
        out[f"r2.{n}"] = _r2(yt, yp)
        if n in SIGNED:
            far = np.abs(yt) > SIGN_BEYOND
            out[f"sign.{n}"] = _rate(np.sign(yp[far]) == np.sign(yt[far]))
    for k in (0, 1):
        out[f"r2.view_score_stage{k + 1}"] = _r2(d.view_scores[idx, k], pred[:, NS + k])
    succ, have = d.success[idx], np.isfinite(d.success[idx])
    logit = pred[np.arange(len(idx)), NS + 2 + np.clip(stage - 1, 0, 1)]
    out["n.success"] = float(have.sum())
    r = binary_metrics(succ[have] > 0.5, logit[have] > 0)
    out["acc.success"], out["f1.success"] = (r["accuracy"], r["f1"]) if have.any() else (float("nan"),) * 2
    out["acc.stage"] = _rate((pred[:, NS + 4] > 0) == (stage == 2))
    # Each R² clipped at -1 in the mean: a nearly constant target on val (tiny variance, huge
    # negative R²) must not decide which epoch is kept.
    r2s = [max(out[f"r2.{n}"], -1.0) for n in STATE_TARGETS if np.isfinite(out.get(f"r2.{n}", np.nan))]
    out["state_r2"] = float(np.mean(r2s)) if r2s else 0.0
    if d.variant is not None:  # the same mean on the frames of each ICA variant (not what selects)
        for v in sorted(set(d.variant[idx].tolist())):
            sub = np.flatnonzero(d.variant[idx] == v)
            r2v = [max(_r2(y[sub][m[sub, j], j], pred[sub][m[sub, j], j]), -1.0)
                   for j, n in enumerate(STATE_TARGETS) if n not in BINARY_STATE and m[sub, j].sum() > 1]
            r2v = [r for r in r2v if np.isfinite(r)]
            out[f"state_r2.{v}"] = float(np.mean(r2v)) if r2v else float("nan")
            out[f"n.{v}"] = float(len(sub))
    return {k: (v if np.isfinite(v) else None) for k, v in out.items()}


def _share_weights(dataset: np.ndarray, shares: Sequence[float], weights: np.ndarray | None,
                   log: Callable[[str], None]) -> np.ndarray:
    """Per-frame draw weights that give dataset ``k`` the share ``shares[k]`` of an epoch, keeping
    the relative weights (the variant weighting) within each dataset."""
    n_sets = int(dataset.max()) + 1 if len(dataset) else 0
    if len(shares) != n_sets:
        raise ValueError(f"dataset_shares has {len(shares)} entries for {n_sets} datasets (--data): give one each")
    w = np.ones(len(dataset)) if weights is None else weights.astype(np.float64)
    out = np.zeros(len(dataset))
    for k, share in enumerate(shares):
        sel = dataset == k
        if share > 0 and not sel.any():
            raise TrainingDataError(f"dataset_shares: dataset {k + 1} has no train frames to draw its share from")
        if sel.any():
            out[sel] = share * w[sel] / w[sel].sum()
    log("pretrain: each epoch draws " + ", ".join(f"{s / sum(shares):.0%} from dataset {k + 1}"
                                                 for k, s in enumerate(shares)))
    return out


def _start_from(model: MultiTaskEncoder, folder: Path, cfg: PretrainConfig) -> None:
    """Copy the weights of the earlier pre-training ``folder`` into ``model`` (same configuration)."""
    if (folder / "pretrained_model" / "config.json").is_file():
        folder = folder / "pretrained_model"
    if not (folder / "config.json").is_file():
        raise ValueError(f"init: {folder} holds no pre-trained model (pretrained_model/config.json); give a folder "
                         f"written by `ultrahit pretrain --out`")
    try:
        src = load_pretrained(folder, expected_type=MultiTaskEncoder.model_type, expected_config=cfg.model_config())
    except CheckpointError as e:
        raise ValueError(f"init: {e} (it must match encoder, img_size, hidden, dropout and the targets)") from None
    model.load_state_dict(src.state_dict())


def pretrain(data: Sequence[str | Path], cfg: PretrainConfig, out: str | Path, resume: bool = False,
             command: str | None = None, log: Callable[[str], None] = print,
             on_step: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Pre-train ``cfg``'s encoder on ``data`` into ``out``; returns the summary ``pretrain.json`` holds.
    A folder that exists continues only with the settings and datasets it records."""
    out, paths = Path(out), [Path(p) for p in data]
    if not paths:
        raise ValueError("give at least one dataset (--data) with label.expert_state")
    prev = json.loads((out / RECORD).read_text()) if (out / RECORD).is_file() else None
    diff = setting_changes(prev["recipe"], cfg.recipe()) if prev else []
    if diff:
        raise ValueError(f"{out} was pre-trained with other settings: {', '.join(diff)}; give the same ones or "
                         f"use another --out")
    torch.set_num_threads(cfg.threads)
    device, t0 = pick_device(cfg.device), time.time()
    torch.manual_seed(cfg.seed)
    model = MultiTaskEncoder(cfg.model_config())
    if cfg.init:
        _start_from(model, Path(cfg.init), cfg)
        log(f"pretrain: weights start from {cfg.init}")
    d = load_data(paths, cfg.img_size, cfg.train_subjects, cfg.seed)
    if cfg.train_subjects is not None:
        kept = d.keep_train_subjects(cfg.train_subjects, cfg.seed)
        log(f"pretrain: train_subjects {cfg.train_subjects}: the train frames of {len(kept)} anatomies")
    fps = [r["fingerprint"] for r in d.datasets]
    if prev and [r["fingerprint"] for r in prev["datasets"]] != fps:
        raise ValueError(f"{out} was pre-trained on {[r['path'] for r in prev['datasets']]}; these datasets differ "
                         f"(fingerprints {fps}): use another --out")
    tr, va = np.flatnonzero(d.split == "train"), np.flatnonzero(d.split == "val")
    if not len(tr) or not len(va):
        raise TrainingDataError(f"pre-training needs train and val episodes; the datasets hold {len(tr)} train "
                                f"and {len(va)} val frames")
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"config": asdict(cfg), "recipe": cfg.recipe(), "datasets": d.datasets,
                               "command": command or "", "commit": git_commit(), "target_names": list(TARGET_NAMES)}
    atomic_write_json(out / RECORD, summary)
    log(f"pretrain: {len(tr)} train / {len(va)} val frames from {len(paths)} dataset(s) | {cfg.encoder} at "
        f"{cfg.img_size} px | device {device}")

    def step(net: torch.nn.Module, b: np.ndarray) -> tuple[torch.Tensor, int, int]:
        x = torch.from_numpy(d.frames[tr[b]]).float().div_(255.0)[:, None]
        x = augment(x, cfg) if cfg.augment else x
        return losses(net(x.to(device)), _targets(d, tr[b], device), cfg)

    def validate(m: torch.nn.Module) -> dict[str, float | None]:
        pred = predict(m, d, va, device)
        loss = losses(torch.from_numpy(pred), _targets(d, va, torch.device("cpu")), cfg)[0]
        return {"loss": float(loss), **evaluate(pred, d, va)}

    weights = None
    if cfg.variant_weight != 1.0:
        varied = np.isin(d.variant[tr], ("kink", "coil", "medial take-off"))
        weights = np.where(varied, cfg.variant_weight, 1.0)
        log(f"pretrain: {varied.mean():.0%} of the train frames show an ICA variant, drawn {cfg.variant_weight:g}x "
            f"as often: {float(weights[varied].sum() / weights.sum()):.0%} of each epoch")
    if cfg.dataset_shares:
        weights = _share_weights(d.dataset[tr], cfg.dataset_shares, weights, log)
    spec = FitSpec("pretrain", out, len(tr), cfg.epochs, cfg.batch_size, cfg.lr, cfg.weight_decay, cfg.min_lr,
                   seed=cfg.seed, select="state_r2", sample_weights=weights, epoch_size=cfg.epoch_frames,
                   train_config={"preset": cfg.name, "img_size": cfg.img_size, "datasets": d.datasets,
                                 "targets": "ultrahit.training.pretrain (state features masked by stage)"})
    res = fit(model, spec, step, validate, device, resume, on_step, log)
    best = load_pretrained(out / "pretrained_model", expected_type=MultiTaskEncoder.model_type)
    summary.update({"best_epoch": res["best"].get("epoch"), "val": evaluate(predict(best, d, va, device), d, va),
                    "wall_s_last_call": round(time.time() - t0, 1),
                    "params": sum(p.numel() for p in best.encoder.parameters())})
    atomic_write_json(out / RECORD, summary)
    write_pretrain_curves(out)
    write_pretrain_card(out, summary)
    log(f"pretrain {out}: val mean R² of the state features {summary['val']['state_r2']:.3f} "
        f"(epoch {summary['best_epoch']})")
    return summary
