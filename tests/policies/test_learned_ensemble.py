"""An ensemble of twin runs (``ultrahit ensemble``): the policy decides on the mean of the
members' probabilities; members that read other features, or a member gone missing, are refused
with a clear error."""
import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from ultrahit.anatomy import Subject
from ultrahit.cli.main import main
from ultrahit.env import EnvConfig, ScanEnv
from ultrahit.policies import make_policy
from ultrahit.policies.learned.ensemble import write_ensemble
from ultrahit.policies.learned.policy import softmax
from ultrahit.policies.learned.run import RunFolderError
from ultrahit.rollout.scan import run_scan


def _twin(run, out, seed: int):
    """A copy of ``run`` with its gates and correctors perturbed: another member, one perception."""
    shutil.copytree(run, out)
    g = torch.Generator().manual_seed(seed)
    for f in out.glob("*_T*/pretrained_model/model.safetensors"):
        w = load_file(str(f))
        save_file({k: v + 0.3 * torch.randn(v.shape, generator=g) if v.is_floating_point() else v
                   for k, v in w.items()}, str(f))
    return out


def _scan(pol, seconds: float = 6.0):
    rows: list = []
    run_scan(ScanEnv(EnvConfig(max_scan_time_s=seconds)), pol, Subject.standard(), seed=2,
             on_step=lambda o, i, d: rows.append((d.action, d.extras.get("gate_prob"))))
    return rows


def test_an_ensemble_of_a_run_and_its_copy_decides_as_the_run(composed_run, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(composed_run, copy)
    ens = write_ensemble([composed_run, copy], tmp_path / "ens")
    assert json.loads((ens / "run.json").read_text())["preset"] == json.loads(
        (composed_run / "run.json").read_text())["preset"]
    one, both = _scan(make_policy("ultrahit", run=str(composed_run))), _scan(make_policy("ultrahit", run=str(ens)))
    assert one and [a for a, _ in both] == [a for a, _ in one]
    assert np.allclose([p for _, p in both if p is not None], [p for _, p in one if p is not None], atol=1e-5)


def test_the_ensemble_decides_on_the_members_mean_probability(composed_run, tmp_path):
    a = _twin(composed_run, tmp_path / "a", 1)
    ens = write_ensemble([composed_run, a], tmp_path / "ens")
    pols = [make_policy("ultrahit", run=str(r)) for r in (composed_run, a, ens)]
    obs = {"image": np.random.default_rng(0).integers(0, 255, (256, 256), dtype=np.uint8),
           "force_torque": [0, 0, -4.0, 0, 0, 0]}
    for p in pols:
        p.reset()
        p._push(obs)  # the same frame in every window
    gate = [float(softmax(p.head_logits("gate"))[0, 1]) for p in pols]
    stop = [p.stop_prob() for p in pols]
    assert gate[0] != pytest.approx(gate[1])  # the twin is another member
    assert gate[2] == pytest.approx((gate[0] + gate[1]) / 2, abs=1e-5)
    assert stop[2] == pytest.approx((stop[0] + stop[1]) / 2, abs=1e-5)
    corr = [softmax(p.head_logits("corrector"))[0] for p in pols]
    assert np.allclose(corr[2], (corr[0] + corr[1]) / 2, atol=1e-5)


def test_members_that_read_other_features_or_a_missing_member_are_refused(composed_run, state_run, sim_run,
                                                                             tmp_path, capsys):
    with pytest.raises(ValueError, match="at least two"):
        write_ensemble([composed_run], tmp_path / "e1")
    with pytest.raises(ValueError, match="named twice"):
        write_ensemble([composed_run, composed_run], tmp_path / "e2")
    with pytest.raises(ValueError, match="perception"):  # the heads without the perception they were composed with
        write_ensemble([composed_run, state_run], tmp_path / "e3")
    with pytest.raises(ValueError, match="trained on images"):
        write_ensemble([composed_run, sim_run], tmp_path / "e4")
    other = tmp_path / "other"
    shutil.copytree(composed_run, other)
    meta = json.loads((other / "run.json").read_text())
    meta["preset"]["stage_features"] = not meta["preset"].get("stage_features", False)
    (other / "run.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="stage_features"):
        write_ensemble([composed_run, other], tmp_path / "e5")
    copy = tmp_path / "copy"
    shutil.copytree(composed_run, copy)
    ens = write_ensemble([composed_run, copy], tmp_path / "ens")
    with pytest.raises(ValueError, match="not empty"):
        write_ensemble([composed_run, copy], ens)
    assert main(["export-onnx", str(ens)]) == 2
    assert "is an ensemble" in capsys.readouterr().err
    shutil.rmtree(copy)
    with pytest.raises(RunFolderError, match="missing"):
        make_policy("ultrahit", run=str(ens))
    assert main(["ensemble", "--member", str(composed_run), "--out", str(tmp_path / "e6")]) == 2
    assert "at least two" in capsys.readouterr().err
