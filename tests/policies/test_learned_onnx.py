"""The learned policies on ONNX Runtime (``backend="onnx"``): the run's ONNX export decides as its
torch checkpoints do, loads without importing torch, and is refused once the checkpoints have
changed since it was written."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from ultrahit.anatomy import Subject
from ultrahit.cli.main import main
from ultrahit.env import EnvConfig, ScanEnv
from ultrahit.policies import make_policy
from ultrahit.policies.learned.backend import choose_backend
from ultrahit.policies.learned.onnx_export import export_onnx
from ultrahit.policies.learned.onnx_runtime import CACHE_ENV, export_dir, export_problem
from ultrahit.policies.learned.run_folder import RunFolderError


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    """The exports of this module's runs go to a cache of their own (the subprocesses inherit it)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(CACHE_ENV, str(tmp_path_factory.mktemp("cache")))
        yield


def _exported(src, tmp_path_factory, name):
    run = tmp_path_factory.mktemp("onnx") / name
    shutil.copytree(src, run)
    export_onnx(run, log=lambda s: None)
    return run


@pytest.fixture(scope="module")
def image_run(sim_run, tmp_path_factory, cache):
    """The tiny 256 px image run (hierarchy T = 1, 5 and the E2E baseline), exported."""
    return _exported(sim_run, tmp_path_factory, "image")


@pytest.fixture(scope="module")
def composed(composed_run, tmp_path_factory, cache):
    """The composed run (state heads + perception), exported."""
    return _exported(composed_run, tmp_path_factory, "composed")


def _twin_scan(run, name, steps=25, **kwargs):
    """One closed-loop scan driven by the torch policy, the ONNX one fed the same observations:
    both decisions at every step."""
    ref = make_policy(name, run=str(run), backend="torch", **kwargs)
    ort = make_policy(name, run=str(run), backend="onnx", **kwargs)
    assert (ref.models.backend, ort.models.backend) == ("torch", "onnx")
    env = ScanEnv(EnvConfig(max_scan_time_s=60.0))
    obs, _ = env.reset(Subject.standard(), start="poor", seed=4)
    ref.reset()
    ort.reset()
    pairs = []
    for _ in range(steps):
        a, b = ref.act(obs), ort.act(obs)
        pairs.append((a, b))
        if ref.finished:
            break
        obs, info = env.step(a.action)
        if info["done"]:
            break
    return pairs


def _assert_same(pairs):
    assert len(pairs) >= 5
    for a, b in pairs:
        assert (a.action, a.gate, a.extras["stage"]) == (b.action, b.gate, b.extras["stage"])
        for k in ("stop_prob", "gate_prob"):
            if a.extras.get(k) is not None:
                assert b.extras[k] == pytest.approx(a.extras[k], abs=2e-4)
        if a.extras.get("corrector_top"):
            assert [n for n, _ in a.extras["corrector_top"]][:1] == [n for n, _ in b.extras["corrector_top"]][:1]


@pytest.mark.parametrize("name", ["ultrahit", "ultrahit-single", "e2e-single"])
def test_the_onnx_backend_decides_as_torch_on_an_image_run(image_run, name):
    _assert_same(_twin_scan(image_run, name, evaluate_all=True))


def test_the_onnx_backend_decides_as_torch_on_a_composed_run(composed):
    pairs = _twin_scan(composed, "ultrahit", evaluate_all=True)
    _assert_same(pairs)
    ort = make_policy("ultrahit", run=str(composed), backend="onnx")
    assert ort.models.perception is not None


def test_the_manifest_records_each_graph_and_its_check(image_run):
    folder = export_dir(image_run)
    assert not (image_run / "onnx").exists()  # exporting leaves the run folder as it was
    manifest = json.loads((folder / "manifest.json").read_text())
    assert {"stop", "gate_s1_T5", "corrector_s2_T1", "e2e"} <= set(manifest["models"])
    assert manifest["run"] == str(image_run.resolve())
    for entry in manifest["models"].values():
        assert (folder / entry["file"]).is_file() and entry["max_abs_diff"] <= 1e-3
    assert any(k.endswith("model.safetensors") for k in manifest["sources"])


def test_a_policy_on_the_onnx_backend_never_imports_torch(composed):
    code = ("import sys; from ultrahit.policies import make_policy; import numpy as np\n"
            f"p = make_policy('ultrahit', run={str(composed)!r}, backend='auto')\n"
            "d = p.act({'image': np.zeros((256, 256), np.uint8)})\n"
            "print(p.models.backend, d.action, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    backend, _, torch_loaded = out.stdout.split()
    assert backend == "onnx" and torch_loaded == "False"


def test_an_export_older_than_its_checkpoints_is_refused_and_auto_falls_back_to_torch(image_run, tmp_path):
    run = tmp_path / "changed"
    shutil.copytree(image_run, run)
    assert "has no ONNX export" in export_problem(run)  # a copy is another run: it has its own export
    export_onnx(run, log=lambda s: None)
    weights = run / "gate_s1_T5" / "pretrained_model" / "model.safetensors"
    shutil.copy(run / "gate_s2_T5" / "pretrained_model" / "model.safetensors", weights)  # a retrained gate
    problem = export_problem(run)
    assert problem is not None and "gate_s1_T5/pretrained_model/model.safetensors" in problem
    with pytest.raises(RunFolderError, match="re-export with `ultrahit export-onnx"):
        make_policy("ultrahit", run=str(run), backend="onnx")
    assert make_policy("ultrahit", run=str(run), backend="auto").models.backend == "torch"
    assert main(["export-onnx", str(run), "--check"]) == 1
    assert main(["export-onnx", str(run)]) == 0
    assert export_problem(run) is None and main(["export-onnx", str(run), "--check"]) == 0
    assert make_policy("ultrahit", run=str(run), backend="auto").models.backend == "onnx"


def test_auto_says_why_it_chose_torch(sim_run, image_run):
    assert choose_backend(image_run) == ("onnx", f"the ONNX export of {image_run}")
    backend, why = choose_backend(sim_run)
    assert backend == "torch" and "no ONNX export" in why and "ultrahit export-onnx" in why
    assert choose_backend(image_run, precision="bf16")[0] == "torch"
    assert choose_backend(image_run, device="cuda")[0] == "torch"


def test_bad_backend_requests_are_clear_errors(sim_run, image_run):
    with pytest.raises(ValueError, match="backend must be one of torch, onnx, auto"):
        make_policy("ultrahit", run=str(image_run), backend="tensorrt")
    with pytest.raises(RunFolderError, match="has no ONNX export"):
        make_policy("ultrahit", run=str(sim_run), backend="onnx")
    with pytest.raises(ValueError, match="backend onnx runs fp32 on the CPU"):
        make_policy("ultrahit", run=str(image_run), backend="onnx", precision="bf16")
    pol = make_policy("ultrahit", run=str(image_run), backend="onnx")
    pol.act({"image": np.zeros((256, 256), np.uint8)})
    with pytest.raises(RuntimeError, match="torch backend's reference path"):
        pol.head_logits("gate", reencode=True)


def test_the_privileged_state_policy_on_onnx_imports_no_torch_either(state_run, tmp_path_factory, cache):
    run = _exported(state_run, tmp_path_factory, "state")
    code = ("import sys; from ultrahit.policies import make_policy\n"
            f"p = make_policy('ultrahit-state', run={str(run)!r}, backend='onnx')\n"
            "print(p.models.backend, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["onnx", "False"]


def test_a_model_added_after_the_export_makes_it_stale(image_run, tmp_path):
    run = tmp_path / "refit"
    shutil.copytree(image_run, run)
    export_onnx(run, log=lambda s: None)
    shutil.copytree(run / "stop", run / "stop_s2")  # as `ultrahit stop-refit --fine-tune-epochs` adds one
    problem = export_problem(run)
    assert problem is not None and "added stop_s2/pretrained_model" in problem
    assert make_policy("ultrahit", run=str(run), backend="auto").models.backend == "torch"


def test_a_missing_or_unreadable_graph_is_a_run_folder_error_and_auto_falls_back(image_run, tmp_path):
    run = tmp_path / "broken"
    shutil.copytree(image_run, run)
    export_onnx(run, log=lambda s: None)
    folder = export_dir(run)
    (folder / "gate_s1_T5.onnx").unlink()
    assert "lacks gate_s1_T5.onnx" in export_problem(run)
    shutil.copy(export_dir(image_run) / "gate_s1_T5.onnx", folder / "gate_s1_T5.onnx")
    (folder / "corrector_s1_T5.onnx").write_bytes(b"not a graph")
    with pytest.raises(RunFolderError, match="ONNX Runtime cannot load .*corrector_s1_T5.onnx"):
        make_policy("ultrahit", run=str(run), backend="onnx")
    assert make_policy("ultrahit", run=str(run), backend="auto").models.backend == "torch"
