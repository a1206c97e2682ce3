"""``ultrahit evaluate-offline``: Table II beside the paper's, the T ablation and confusion PNGs."""
import json

import pytest
import torch

from ultrahit.cli.main import main
from ultrahit.training.metrics import binary_metrics, copycat_rate, macro_metrics

torch.set_num_threads(1)  # 1 thread: far faster on the shared, oversubscribed cores


def test_evaluate_offline_end_to_end(tiny_run, capsys):
    assert main(["evaluate-offline", str(tiny_run), "--split", "val"]) == 0
    md = capsys.readouterr().out
    assert "0.7860" in md and "0.8316" in md  # the paper's sequence gate F1, stages 1 and 2
    assert "Single-frame — ours" in md and "Ours (T=5) — ours" in md and "Copycat" in md
    off = tiny_run / "offline"
    for name in ("ablation_seq_len.png", "confusion_gate_s1_T5.png", "confusion_corrector_s2_T1.png",
                 "confusion_stop_s1.png"):
        assert (off / name).stat().st_size > 1000, name
    res = json.loads((off / "table2.json").read_text())
    assert set(res["ablation"]["gate_s1"]) == {"1", "5"}
    assert "Offline evaluation (Table II)" in (tiny_run / "README.md").read_text()
    with pytest.raises(SystemExit):  # test subjects are for closed-loop trials only
        main(["evaluate-offline", str(tiny_run), "--split", "test"])


def test_metrics_match_hand_counts():
    m = binary_metrics([1, 1, 0, 0, 0], [1, 0, 1, 0, 0])
    assert (m["precision"], m["recall"], m["f1"], m["accuracy"]) == (0.5, 0.5, 0.5, 0.6)
    mm = macro_metrics([0, 0, 1, 2], [0, 1, 1, 2], 12)  # classes 0, 1, 2 occur
    assert abs(mm["precision"] - (1 + 0.5 + 1) / 3) < 1e-9 and abs(mm["recall"] - (0.5 + 1 + 1) / 3) < 1e-9
    c = copycat_rate([3, 3, 3, -1], [3, 3, 3, 4], [3, 4, 5, 4])
    assert c["n"] == 3 and c["model_repeats"] == 1.0 and abs(c["expert_repeats"] - 1 / 3) < 1e-9
    assert c["acc_when_expert_changes"] == 0.0


def test_evaluate_offline_leaves_a_shipped_models_own_card_alone(tiny_run, tmp_path, capsys):
    """A shipped model or a DAgger round has its own README (no `ultrahit train` summary in its
    run.json): the offline figures go to offline/, the card is not replaced (it crashed before)."""
    import shutil
    run = tmp_path / "shipped"
    shutil.copytree(tiny_run, run)
    info = json.loads((run / "run.json").read_text())
    del info["command"]
    (run / "run.json").write_text(json.dumps(info))
    (run / "README.md").write_text("# hand-written model card\n")
    assert main(["evaluate-offline", str(run), "--split", "val"]) == 0
    capsys.readouterr()
    assert (run / "README.md").read_text() == "# hand-written model card\n"
    assert (run / "offline" / "table2.md").is_file()


def test_a_state_run_is_scored_on_the_exact_state_and_a_composed_run_on_its_perceptions_estimates(
        state_run, composed_run, state_data, tmp_path, capsys):
    """The decision ceiling's heads read the expert's state; the same heads composed with a
    perception read what it estimates from each frame, which is what the policy runs on."""
    import shutil

    import numpy as np

    from ultrahit.data.schema import EXPERT_STATE_FEATURES
    from ultrahit.evaluation.offline import _estimated_state
    from ultrahit.policies.learned.perception import MEASURED_FEATURES
    from ultrahit.training.data import FrameTable

    runs = {}
    for name, src in (("state", state_run), ("composed", composed_run)):
        runs[name] = shutil.copytree(src, tmp_path / name)
        assert main(["evaluate-offline", str(runs[name]), "--split", "val"]) == 0
    md = capsys.readouterr().out
    assert md.count("Ours (T=5) — ours") == 4  # stages 1 and 2 of each run
    assert json.loads((runs["state"] / "offline" / "table2.json").read_text())["inputs"] == "expert_state"
    res = json.loads((runs["composed"] / "offline" / "table2.json").read_text())
    assert res["inputs"] == "perception estimates"
    assert "estimates from each frame" in (runs["composed"] / "offline" / "table2.md").read_text()

    state = FrameTable.load(state_data, 48, inputs="expert_state")
    est = _estimated_state(runs["composed"], state, torch.device("cpu"))
    measured = [i for i, f in enumerate(EXPERT_STATE_FEATURES) if f in MEASURED_FEATURES]
    assert est.shape == state.frames.shape
    np.testing.assert_array_equal(est[:, measured], state.frames[:, measured])
    others = [i for i in range(est.shape[1]) if i not in measured]
    assert not np.allclose(est[:, others], state.frames[:, others])  # estimates, not the exact state
