"""``ultrahit compose``: heads trained on the expert's state plus an encoder pre-trained to estimate
that state make one run folder that the ordinary image policy serves, copied exactly, recorded in
its card and ``run.json``, and refused with a clear message for every wrong input."""
import json

from safetensors.torch import load_file

from ultrahit.cli.main import main
from ultrahit.policies.learned.run import hierarchy_policy_for


def test_the_composed_folder_holds_the_heads_unchanged_and_the_perception(composed_run, state_run, state_pretrain):
    for name in ("stop", "gate_s1_T5", "corrector_s2_T5"):
        a = load_file(str(state_run / name / "pretrained_model" / "model.safetensors"))
        b = load_file(str(composed_run / name / "pretrained_model" / "model.safetensors"))
        assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    assert (composed_run / "perception" / "pretrained_model" / "model.safetensors").is_file()
    meta = json.loads((composed_run / "run.json").read_text())
    assert meta["preset"]["stop"]["encoder"] == "expert_state"
    comp = meta["composed"]
    assert set(comp["heads_fingerprints"]) >= {"stop", "gate_s1_T5", "corrector_s1_T5"}
    assert len(comp["perception_fingerprint"]) == 16 and "ultrahit compose" in comp["command"]
    card = (composed_run / "README.md").read_text()
    assert "(composed)" in card and "force, stage_steps, s2_focus_known" in card and "R²" in card
    # The state run alone is the privileged ceiling; composed, the image policy runs it.
    assert hierarchy_policy_for(state_run) == "ultrahit-state"
    assert hierarchy_policy_for(composed_run) == "ultrahit"


def test_wrong_inputs_are_one_line_errors_and_nothing_saved_is_overwritten(composed_run, state_run, state_pretrain,
                                                                             tiny_run, tmp_path, capsys):
    def fails(*args: str, match: str) -> None:
        assert main(["compose", *args]) == 2
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1, err

    out = str(tmp_path / "new")
    fails("--heads", str(tiny_run), "--perception", str(state_pretrain), "--out", out,
          match="trained on images")
    fails("--heads", str(state_run), "--perception", str(state_run), "--out", out,
          match="no pretrained_model/config.json")
    fails("--heads", str(state_run), "--perception", str(state_run / "stop"), "--out", out,
          match="not an encoder pre-trained by `ultrahit pretrain`")
    fails("--heads", str(tmp_path), "--perception", str(state_pretrain), "--out", out, match="no run.json")
    before = sorted(p.name for p in composed_run.iterdir())
    fails("--heads", str(state_run), "--perception", str(state_pretrain), "--out", str(composed_run),
          match="already exists and is not empty")
    assert sorted(p.name for p in composed_run.iterdir()) == before
    assert not (tmp_path / "new").exists()


def test_a_feature_without_a_val_r2_is_listed_as_n_a_not_an_error(state_run, state_pretrain, tmp_path):
    # A DAgger fine-tune validates on frames where some target is constant: its R² is null.
    import shutil
    perc = tmp_path / "perception"
    shutil.copytree(state_pretrain, perc)
    rec = json.loads((perc / "pretrain.json").read_text())
    key = next(k for k in rec["val"] if k.startswith("r2.") and k[3:] not in ("force", "stage_steps"))
    rec["val"][key] = None
    (perc / "pretrain.json").write_text(json.dumps(rec))
    out = tmp_path / "composed"
    assert main(["compose", "--heads", str(state_run), "--perception", str(perc), "--out", str(out)]) == 0
    assert f"| {key[3:]} | n/a |" in (out / "README.md").read_text()
