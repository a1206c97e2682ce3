"""The model-family table (:mod:`ultrahit.models.families`): adding a family is one table entry
plus the family's own modules. A toy family registered here (its train function is this file's)
is offered by ``ultrahit train --model``, trained into a run folder, listed by ``model_dirs``
and named on the run's card, with nothing else changed."""
import json
import time

import pytest

from ultrahit.cli.main import build_parser, main
from ultrahit.models import CausalTransformerPolicy, E2EModel, StopModel
from ultrahit.models.families import (
    LEARNED_POLICIES,
    ModelFamily,
    families,
    family_of_folder,
    get_family,
    model_choices,
    register_family,
    runtime_folders,
    runtime_kinds,
    unregister_family,
)
from ultrahit.policies.registry import available_policies
from ultrahit.training.presets import get_preset
from ultrahit.training.recipes import model_dirs

TOY = ModelFamily("toy", "Toy family: records one fixed metric per stage (the family-table test)",
                  ("toy_s{stage}",), "toy_model", f"{__name__}:train_toy")


def train_toy(run) -> None:
    """The toy family's train function: one metrics row and one recorded result per folder."""
    for name in TOY.folder_names(run.preset.lengths):
        t = time.time()
        (run.out / name).mkdir(parents=True, exist_ok=True)
        (run.out / name / "metrics.jsonl").write_text(json.dumps(
            {"epoch": 1, "train_loss": 1.0, "val_f1": 0.5, "samples_per_s": 10.0}) + "\n")
        run.record(name, {"best": {"epoch": 1, "accuracy": 0.5, "precision": 0.5, "recall": 0.5, "f1": 0.5}}, t)


def _train_choices() -> list[str]:
    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["train"]
    return next(a for a in sub._actions if a.dest == "model").choices


def test_a_registered_family_is_offered_trained_and_listed(learn_data, tmp_path):
    register_family(TOY)
    try:
        assert "toy" in model_choices() and "toy" in _train_choices()
        assert model_dirs(get_preset("tiny"))["toy"] == ["toy_s1", "toy_s2"]
        out = tmp_path / "run"
        assert main(["train", "--data", str(learn_data), "--preset", "tiny", "--out", str(out), "--model", "toy"]) == 0
        run = json.loads((out / "run.json").read_text())
        assert set(run["models"]) == {"toy_s1", "toy_s2"} and run["timings"]["toy_s1"]["samples_per_s"] == 10.0
        card = (out / "README.md").read_text()
        assert f"- `toy`: {TOY.description}" in card and "| toy_s2 | 1 |" in card
        assert (out / "curves.png").is_file()
        assert family_of_folder("toy_s2", (1, 5)) is TOY
        assert runtime_kinds() == ("hierarchy", "e2e")  # a family no runtime loads adds no kind
        with pytest.raises(ValueError, match="already registered"):
            register_family(TOY)
    finally:
        unregister_family("toy")
    assert "toy" not in families() and "toy" not in _train_choices()


def test_the_built_in_table_feeds_the_runtime_and_the_registry():
    assert model_choices() == ("all", "stop", "gate", "corrector", "e2e")
    types = {"stop": StopModel, "gate": CausalTransformerPolicy, "corrector": CausalTransformerPolicy, "e2e": E2EModel}
    assert {n: f.model_type for n, f in families().items()} == {n: c.model_type for n, c in types.items()}
    assert list(runtime_folders("hierarchy", 5)) == ["stop", "gate_s1_T5", "gate_s2_T5", "corrector_s1_T5",
                                                     "corrector_s2_T5"]
    assert runtime_folders("e2e", 1) == {"e2e": E2EModel.model_type}
    with pytest.raises(ValueError, match="kind must be one of 'hierarchy', 'e2e', got 'flat'"):
        runtime_folders("flat", 5)
    from ultrahit.policies.learned.policy import E2ESinglePolicy, UltraHiTPolicy, UltraHiTSinglePolicy
    for cls in (UltraHiTPolicy, UltraHiTSinglePolicy, E2ESinglePolicy):
        spec = LEARNED_POLICIES[cls.name]
        assert available_policies()[cls.name] == cls.description == spec.description
        assert spec.factory.endswith(":" + cls.__name__) and spec.runtime in runtime_kinds()


def test_bad_family_names_and_built_in_removal_are_refused():
    with pytest.raises(ValueError, match="unknown model 'toys'; choose one of all, stop, gate, corrector, e2e"):
        get_family("toys")
    with pytest.raises(ValueError, match="built in"):
        unregister_family("stop")
    with pytest.raises(ValueError, match="not 'all'"):
        ModelFamily("all", "", ("x",), "t", "m:f")
