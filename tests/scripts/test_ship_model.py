"""`scripts/ship_model.py`: the shipped layout, and adding heads to a shipped folder without
touching what it already holds."""
import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from ultrahit.core.paths import recorded_path, resolve_recorded
from ultrahit.policies.learned.policy import UltraHiTPolicy, UltraHiTSinglePolicy
from ultrahit.policies.learned.run import RunFolderError

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "ship_model.py"
_spec = importlib.util.spec_from_file_location("ship_model", SCRIPT)
ship_model = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ship_model)


def _digest(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*")
            if p.is_file() and p.name != "SHIPPED.json"}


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
    assert "gate_s1_T1" in meta["models"]
    assert meta["added"][0] == {"source_run": recorded_path(sim_run), "dtype": "int8", "models": meta["models"][-4:]}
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


def test_replace_e2e_with_a_classifier_on_the_shipped_encoder(sim_run, sim_data, tmp_path):
    """A better E2E baseline (its classifier on the shipped Stop Model's frozen encoder) takes the
    old one's place; nothing else changes, its weights hold no encoder copy, and e2e-single
    loads it and decides on that encoder."""
    from ultrahit.cli.main import main
    from ultrahit.policies.learned.policy import E2ESinglePolicy
    out = tmp_path / "shipped"
    ship_model.ship(sim_run, out, [5], fp16=True)
    run = tmp_path / "e2e-run"
    run.mkdir()
    shutil.copytree(out / "stop", run / "stop")
    with pytest.raises(SystemExit, match="give the reason"):
        ship_model.replace_e2e(run, out, " ")
    with pytest.raises(SystemExit, match="e2e/pretrained_model is missing"):
        ship_model.replace_e2e(run, out, "better")
    assert main(["train", "--data", str(sim_data), "--preset", "tiny", "--out", str(run), "--model", "e2e",
                 "--e2e-shared-encoder", "--e2e-stop-weight", "4"]) == 0
    stored = load_file(str(run / "e2e" / "pretrained_model" / "model.safetensors"))
    assert stored and not any(k.startswith("encoder.") for k in stored)  # the shared encoder is not duplicated
    before = _digest(out)
    assert ship_model.main([str(run), "--out", str(out), "--replace-e2e", "val 17 % vs 0 %"]) == 0
    after = _digest(out)
    assert {k for k in after if after[k] != before.get(k)} <= {k for k in after if k.startswith("e2e/")}
    assert json.loads((out / "SHIPPED.json").read_text())["replaced"][0]["reason"] == "val 17 % vs 0 %"
    policy = E2ESinglePolicy(run=out, device="cpu")
    from ultrahit.models import StopModel, load_pretrained
    shipped_stop = load_pretrained(out / "stop" / "pretrained_model", expected_type=StopModel.model_type)
    for (k, a), b in zip(policy.models.e2e.encoder.state_dict().items(), shipped_stop.encoder.state_dict().values()):
        assert torch.equal(a.float(), b.float()), k  # it reads the shipped Stop Model's features
    policy.reset({"subject_id": "S", "seed": 0})
    d = policy.act({"image": np.zeros((256, 256), np.uint8)}, None)
    assert 0.0 <= d.extras["stop_prob"] <= 1.0
    other = tmp_path / "other"
    shutil.copytree(run, other)
    w = other / "stop" / "pretrained_model" / "model.safetensors"
    save_file({k: (v + 1.0 if v.is_floating_point() else v) for k, v in load_file(str(w)).items()}, str(w))
    with pytest.raises(SystemExit, match="not trained on .* own Stop Model encoder"):
        ship_model.replace_e2e(other, out, "x")


def test_shared_encoder_e2e_needs_the_runs_stop_model(sim_data, tmp_path, capsys):
    from ultrahit.cli.main import main
    assert main(["train", "--data", str(sim_data), "--preset", "tiny", "--out", str(tmp_path / "r"), "--model", "e2e",
                 "--e2e-shared-encoder"]) == 2
    assert "e2e.shared_encoder needs the run's Stop Model" in capsys.readouterr().err


def test_a_shipped_folder_records_no_absolute_path(sim_run, sim_data, tmp_path):
    """The shipped folder is committed: SHIPPED.json names the source run, run.json and each
    train_config.json the dataset, relative to the repository, also for a run made before the
    writers did so (its absolute paths are made relative on the way)."""
    old = tmp_path / "old-run"
    shutil.copytree(sim_run, old)
    for f in [old / "run.json", *old.glob("*/pretrained_model/train_config.json")]:
        d = json.loads(f.read_text())
        assert not Path(d["dataset"]).is_absolute() and resolve_recorded(d["dataset"]).resolve() == sim_data.resolve()
        f.write_text(json.dumps({**d, "dataset": str(sim_data.resolve())}))  # as runs recorded it before
    # A recorded command line names its folders as they were typed: absolute ones too.
    command = f"ultrahit train --data {sim_data.resolve()} --out {old} --set init={old}/x --set threads=2"
    d = json.loads((old / "run.json").read_text())
    (old / "run.json").write_text(json.dumps({**d, "command": command}))
    out = tmp_path / "shipped"
    ship_model.ship(old, out, [5], fp16=True)
    assert json.loads((out / "SHIPPED.json").read_text())["source_run"] == recorded_path(old)
    for f in [out / "run.json", *out.glob("*/pretrained_model/train_config.json")]:
        d = json.loads(f.read_text())
        assert d["dataset"] == recorded_path(sim_data), f
    assert json.loads((out / "run.json").read_text())["command"] == (
        f"ultrahit train --data {recorded_path(sim_data)} --out {recorded_path(old)} "
        f"--set init={recorded_path(old / 'x')} --set threads=2")


def _image_e2e_folder(sim_run: Path, tmp_path: Path) -> Path:
    """A shipped image folder whose E2E baseline is a classifier on its own Stop Model's encoder
    (``encoder_ref``), as ``models/ultrahit-cpu/`` holds it. The classifier is freshly initialised:
    what is checked is that it travels with the very encoder it reads, not how well it scans."""
    from ultrahit.models import E2EModel, StopModel, load_pretrained, save_pretrained
    from ultrahit.models.e2e import E2EConfig
    folder = tmp_path / "image-shipped"
    ship_model.ship(sim_run, folder, [5], fp16=True, e2e=False)
    stop = load_pretrained(folder / "stop" / "pretrained_model", expected_type=StopModel.model_type)
    torch.manual_seed(0)
    e2e = E2EModel(E2EConfig(encoder=stop.config.encoder, encoder_ref="../../stop/pretrained_model"))
    e2e.encoder.load_state_dict(stop.encoder.state_dict())
    save_pretrained(e2e, folder / "e2e" / "pretrained_model", {"source_size": [256, 256]})
    meta = json.loads((folder / "SHIPPED.json").read_text())
    meta["replaced"] = [{"model": "e2e", "source_run": "e2e-run", "reason": "val 17 % vs 0 %", "dtype": "fp32"}]
    (folder / "SHIPPED.json").write_text(json.dumps(meta))
    return folder


def _decisions(policy, frames: list[np.ndarray]) -> list[tuple[str, float | None, float | None]]:
    policy.reset()
    out = []
    for f in frames:
        d = policy.act({"image": f, "force_torque": [0, 0, -4.0, 0, 0, 0]}, None)
        out.append((d.action, d.extras.get("stop_prob"), d.extras.get("gate_prob")))
    return out


def test_a_composed_run_ships_with_its_perception_and_an_e2e_baseline_carried_with_its_encoder(
        composed_run, sim_run, tmp_path):
    """A composed run ships whole (perception fp16, the T = 1 heads int8, the E2E baseline of a
    shipped image folder nested with the encoder it reads), and the shipped copy decides like its
    sources on the same frames: the hierarchy like the fp32 composed run, e2e-single like the
    folder its baseline came from."""
    from ultrahit.policies.learned.policy import E2ESinglePolicy
    from ultrahit.policies.learned.run import hierarchy_policy_for
    image = _image_e2e_folder(sim_run, tmp_path)
    out = tmp_path / "shipped"
    assert ship_model.main([str(composed_run), "--out", str(out), "--lengths", "1,5", "--fp16", "--int8-lengths", "1",
                            "--e2e-from", str(image)]) == 0
    meta = json.loads((out / "SHIPPED.json").read_text())
    run_meta = json.loads((composed_run / "run.json").read_text())["composed"]
    assert meta["composed"]["perception"] == run_meta["perception"]
    assert meta["composed"]["perception_fingerprint"] == run_meta["perception_fingerprint"]
    assert {"perception", "e2e", "gate_s1_T1", "corrector_s2_T5"} <= set(meta["models"])
    assert meta["int8"] == ["gate_s1_T1", "corrector_s1_T1", "gate_s2_T1", "corrector_s2_T1"]
    assert meta["e2e_from"] == {"folder": recorded_path(image), "encoder": "e2e/encoder",
                                "provenance": {"model": "e2e", "source_run": "e2e-run", "reason": "val 17 % vs 0 %",
                                               "dtype": "fp32"}}

    def dtypes(name: str) -> set[torch.dtype]:
        return {v.dtype for v in load_file(str(out / name / "pretrained_model" / "model.safetensors")).values()}
    assert dtypes("perception") - {torch.int64} == {torch.float16}  # int64: batch-norm counters
    assert torch.int8 in dtypes("gate_s1_T1") and torch.int8 not in dtypes("gate_s1_T5")
    cfg = json.loads((out / "e2e" / "pretrained_model" / "config.json").read_text())
    assert cfg["encoder_ref"] == "../encoder/pretrained_model"
    carried, own = (load_file(str(f / "model.safetensors")) for f in (out / "e2e" / "encoder" / "pretrained_model",
                                                                        image / "stop" / "pretrained_model"))
    assert carried.keys() == own.keys() and all(torch.equal(carried[k], own[k]) for k in own)
    assert not any(p.parent.parent.name == "encoder" for p in out.glob("*/pretrained_model/config.json"))
    assert hierarchy_policy_for(out) == "ultrahit"

    frames = [np.random.default_rng(s).integers(0, 255, (256, 256), dtype=np.uint8) for s in range(6)]
    for cls in (UltraHiTPolicy, UltraHiTSinglePolicy):
        shipped, source = (_decisions(cls(run=r, device="cpu"), frames) for r in (out, composed_run))
        assert [d[0] for d in shipped] == [d[0] for d in source], cls.name
        for a, b in zip(shipped, source):  # only the fp16 / int8 rounding differs
            assert all(x is None and y is None or abs(x - y) < 0.02 for x, y in zip(a[1:], b[1:])), (cls.name, a, b)
    e2e = E2ESinglePolicy(run=out, device="cpu")
    assert _decisions(e2e, frames) == _decisions(E2ESinglePolicy(run=image, device="cpu"), frames)
    for k, v in e2e.models.e2e.encoder.state_dict().items():  # it reads the carried image encoder
        assert torch.equal(v.float(), own[f"encoder.{k}"].float()), k

    # the next composed model carries the baseline on from this shipped folder: the same
    # weights and encoder, and the provenance of where it was trained, not of the folder between
    again = tmp_path / "shipped-again"
    assert ship_model.main([str(composed_run), "--out", str(again), "--lengths", "1,5", "--fp16",
                            "--int8-lengths", "1", "--e2e-from", str(out)]) == 0
    meta2 = json.loads((again / "SHIPPED.json").read_text())
    assert meta2["e2e_from"]["provenance"] == meta["e2e_from"]["provenance"]
    assert meta2["e2e_from"]["folder"] == recorded_path(out)
    assert _decisions(E2ESinglePolicy(run=again, device="cpu"), frames) == _decisions(e2e, frames)


def test_a_bad_composed_ship_is_a_clear_error_and_leaves_nothing(composed_run, sim_run, tmp_path):
    image = _image_e2e_folder(sim_run, tmp_path)
    out = tmp_path / "shipped"

    def refused(*args: str, match: str) -> None:
        with pytest.raises(SystemExit, match=match):
            ship_model.main([*args, "--out", str(out)])
        assert not out.exists() and not out.with_name(out.name + ".partial").exists()

    comp = str(composed_run)
    refused(comp, "--lengths", "1,5", "--int8-lengths", "3", "--no-e2e",
            match=r"--int8-lengths 3 names a window length that is not shipped \(--lengths 1,5\)")
    refused(comp, "--lengths", "5", match="composed run: it has no image E2E baseline.*--e2e-from.*--no-e2e")
    refused(comp, "--e2e-from", str(tmp_path), match="holds no E2E baseline")
    refused(comp, "--e2e-from", str(image), "--no-e2e", match="contradict")
    refused(str(sim_run), "--e2e-from", str(image), match="has an E2E baseline of its own")
    refused(comp, "--lengths", "1,5", "--fp16", "--no-e2e", "--max-mb", "0.01", match="over the 0.01 MB budget")
    refused(comp, "--int8-lengths", "5", "--add", match="for a new shipped folder")
    other = tmp_path / "other-size"
    shutil.copytree(image, other)
    tc = other / "e2e" / "pretrained_model" / "train_config.json"
    tc.write_text(json.dumps({**json.loads(tc.read_text()), "source_size": [128, 128]}))
    refused(comp, "--e2e-from", str(other), match="trained on 128x128 images")
    mixed = tmp_path / "mixed"  # a perception beside image heads: the shipped copy would not load
    shutil.copytree(sim_run, mixed)
    shutil.copytree(composed_run / "perception", mixed / "perception")
    refused(str(mixed), "--lengths", "5", "--no-e2e", match="does not load .*perception feeds only heads")
