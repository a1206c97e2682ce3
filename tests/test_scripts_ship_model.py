"""`scripts/ship_model.py`: the shipped layout, and adding heads to a shipped folder without
touching what it already holds."""
import importlib.util
import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from ultrahit.policies.learned import UltraHiTPolicy, UltraHiTSinglePolicy
from ultrahit.policies.learned_run import RunFolderError

_spec = importlib.util.spec_from_file_location("ship_model", Path(__file__).parents[1] / "scripts" / "ship_model.py")
ship_model = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ship_model)


def _digest(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file() and p.name != "SHIPPED.json"}


def test_ship_then_add_the_single_frame_heads(sim_run, tmp_path):
    out = tmp_path / "shipped"
    ship_model.main([str(sim_run), "--out", str(out), "--lengths", "5", "--fp16"])
    UltraHiTPolicy(run=out, device="cpu")
    with pytest.raises(RunFolderError, match="lacks the model gate_s1_T1.*--lengths 1"):
        UltraHiTSinglePolicy(run=out, device="cpu")
    before = _digest(out)
    assert ship_model.main([str(sim_run), "--out", str(out), "--lengths", "1", "--add", "--int8"]) == 0
    after = _digest(out)
    assert all(after[k] == v for k, v in before.items())  # nothing already shipped changes
    assert {k.split("/")[0] for k in set(after) - set(before)} == {"gate_s1_T1", "gate_s2_T1", "corrector_s1_T1",
                                                                   "corrector_s2_T1"}
    meta = json.loads((out / "SHIPPED.json").read_text())
    assert "gate_s1_T1" in meta["models"] and meta["added"][0] == {"source_run": str(sim_run), "dtype": "int8",
                                                                   "models": meta["models"][-4:]}
    stored = load_file(str(out / "gate_s1_T1" / "pretrained_model" / "model.safetensors"))
    assert any(v.dtype == torch.int8 for v in stored.values())
    single = UltraHiTSinglePolicy(run=out, device="cpu")  # the registered T = 1 policy now loads the shipped folder
    ref = UltraHiTSinglePolicy(run=sim_run, device="cpu")
    for name in ("gate", "corrector"):
        a, b = single.models.gates[1] if name == "gate" else single.models.correctors[1], \
            ref.models.gates[1] if name == "gate" else ref.models.correctors[1]
        for (k, wa), wb in zip(a.state_dict().items(), b.state_dict().values()):
            assert torch.allclose(wa, wb, atol=wb.abs().max().item() / 127 + 1e-3), k
    with pytest.raises(SystemExit, match="--int8 is for --add"):
        ship_model.main([str(sim_run), "--out", str(tmp_path / "x"), "--int8"])
    with pytest.raises(SystemExit, match="already exists"):
        ship_model.main([str(sim_run), "--out", str(out), "--lengths", "1", "--add"])


def test_add_refuses_heads_trained_on_another_encoder(sim_run, tmp_path):
    out = tmp_path / "shipped"
    ship_model.ship(sim_run, out, [5], fp16=True)
    other = tmp_path / "other"
    shutil.copytree(sim_run, other)
    weights = other / "stop" / "pretrained_model" / "model.safetensors"
    state = load_file(str(weights))
    save_file({k: (v + 1.0 if v.is_floating_point() else v) for k, v in state.items()}, str(weights))
    with pytest.raises(SystemExit, match="not trained on .* own Stop Model encoder"):
        ship_model.add(other, out, [1], fp16=True)
    assert not (out / "gate_s1_T1").exists()
    with pytest.raises(SystemExit, match="not a shipped model folder"):
        ship_model.add(sim_run, tmp_path, [1], fp16=True)
