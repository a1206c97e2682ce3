"""How well a generic learner imitates the expert from its exact decision variables alone.

Trains a small MLP on ``label.expert_state`` (plus the stage) to predict the expert's label
(``label.action``, stop included) on the frames of some subjects of a dataset written by
``ultrahit generate --labels consistent``, and scores it on the frames of the other subjects
(a subject-grouped split: no held-out subject's frame is ever trained on). The expert's rule is
a deterministic function of these variables (``ultrahit.policies.expert_rule.decide``), so what
the MLP misses on held-out subjects is what the data's coverage does not teach, not what the
state hides: the decision side of the imitation gap, before any image is involved.

    .venv/bin/python scripts/expert_state_probe.py DATASET [--held-out 0.2] [--epochs 60]

Prints action accuracy, gate F1 and corrector macro F1 per stage, for the training subjects and
the held-out ones.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ultrahit.core.actions import ROUTINE, get_action  # noqa: E402
from ultrahit.data import DatasetReader  # noqa: E402
from ultrahit.data.schema import EXPERT_STATE_KEY  # noqa: E402

STOP_CLASS = 12


def scores(pred: np.ndarray, true: np.ndarray, stage: int) -> tuple[float, float, float]:
    """Action accuracy, gate F1 (corrective = neither routine nor stop) and corrector macro F1
    over the expert's corrective frames."""
    routine = get_action(ROUTINE[stage]).index
    gp, gt = (pred != routine) & (pred != STOP_CLASS), (true != routine) & (true != STOP_CLASS)
    gate = 2 * (gp & gt).sum() / max(gp.sum() + gt.sum(), 1)
    f1 = [2 * ((pred == c) & (true == c)).sum() / max(((pred == c) & gt).sum() + (true == c).sum(), 1)
          for c in np.unique(true[gt])]
    return float((pred == true).mean()), float(gate), float(np.mean(f1)) if f1 else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--held-out", type=float, default=0.2, help="share of the subjects held out")
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    r = DatasetReader(a.dataset)
    if EXPERT_STATE_KEY not in r.schema.features or "label.action" not in r.schema.features:
        raise SystemExit(f"{a.dataset}: needs label.expert_state and label.action "
                         "(ultrahit generate --labels consistent, recent enough to record the expert's state)")
    stage = r.column("label.stage").ravel()
    y = r.column("label.action").ravel()
    y = np.where(y < 0, STOP_CLASS, y)
    x = np.concatenate([np.nan_to_num(r.column(EXPERT_STATE_KEY).astype(np.float64)), (stage == 2)[:, None]], 1)
    subject = np.array([r.episodes[int(e)]["subject_id"] for e in r.column("episode_index").ravel()])
    labelled = r.column("label.stop").ravel() == 0  # a demonstration's own stop keeps the demo's label
    ids = sorted(set(subject))
    rng = np.random.default_rng(a.seed)
    rng.shuffle(ids)
    held = np.isin(subject, ids[: max(1, int(round(a.held_out * len(ids))))])
    train, test = labelled & ~held, labelled & held
    mu, sd = x[train].mean(0), x[train].std(0) + 1e-6
    xt, yt = torch.tensor((x - mu) / sd, dtype=torch.float32), torch.tensor(y)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                              torch.nn.ReLU(), torch.nn.Linear(256, STOP_CLASS + 1))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    rows = np.flatnonzero(train)
    for _ in range(a.epochs):
        rng.shuffle(rows)
        for i in range(0, len(rows), 256):
            b = rows[i:i + 256]
            loss = torch.nn.functional.cross_entropy(net(xt[b]), yt[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        pred = net(xt).argmax(1).numpy()
    print(f"{a.dataset}: {len(ids)} subjects ({int(np.isin(ids, subject[held]).sum())} held out), "
          f"{int(labelled.sum())} labelled frames, {a.epochs} epochs")
    print("| subjects | stage | frames | action accuracy | gate F1 | corrector macro F1 |")
    print("|---|---|---|---|---|---|")
    for name, mask in (("train", train), ("held out", test)):
        for s in (1, 2):
            m = mask & (stage == s)
            acc, gate, corr = scores(pred[m], y[m], s)
            print(f"| {name} | {s} | {int(m.sum())} | {acc:.3f} | {gate:.3f} | {corr:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
