"""``ultrahit probe``: how well a run's encoder features predict the expert's state variables on
val subjects, written as JSON, markdown and a PNG, with the noise the decision ceiling takes."""
import json

import numpy as np
import pytest

from ultrahit.cli.main import main
from ultrahit.evaluation.probe import mlp_probe, probe_run, ridge_probe


def test_the_linear_probe_recovers_a_linear_quantity_and_the_mlp_a_nonlinear_one():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 8))
    y = x @ rng.normal(size=8) + 0.01 * rng.normal(size=2000)
    p = ridge_probe(x[:1500], y[:1500], x[1500:])
    assert np.corrcoef(p, y[1500:])[0, 1] > 0.99
    y2 = np.abs(x[:, 0]) * 3
    lin = ridge_probe(x[:1500], y2[:1500], x[1500:])
    mlp = mlp_probe(x[:1500], y2[:1500], x[1500:], epochs=15)
    assert np.mean((mlp - y2[1500:]) ** 2) < 0.5 * np.mean((lin - y2[1500:]) ** 2)


def test_probe_writes_each_variables_scores_and_the_noise_it_implies(sim_run, state_data, tmp_path):
    res = probe_run(sim_run, state_data, tmp_path / "p", log=lambda m: None)
    v = res["variables"]
    assert {"force_n", "s1_lateral_mm", "s2_dx_mm"} <= set(v) and "s2_stop_score" not in v
    for r in v.values():
        assert r["rmse"] >= 0 and (r["r2"] is None or r["r2"] <= 1)
    assert v["s1_lateral_mm"]["stages"] == [1] and v["s2_dx_mm"]["stages"] == [2]
    # the synthetic lateral error is 9 mm on corrective frames: beyond the 3 mm tolerance there
    assert v["s1_lateral_mm"]["beyond_tolerance"] > 0 and v["s1_lateral_mm"]["sign_accuracy"] is not None
    saved = json.loads((tmp_path / "p" / "probe.json").read_text())
    assert saved["noise_std"]["s1_lateral_mm"] == pytest.approx(v["s1_lateral_mm"]["rmse"], abs=1e-4)
    assert (tmp_path / "p" / "probe.png").stat().st_size > 1000
    assert "| s1_lateral_mm |" in (tmp_path / "p" / "probe.md").read_text()


def test_a_dataset_without_the_expert_state_is_a_clear_error(sim_run, sim_data, tmp_path, capsys):
    assert main(["probe", str(sim_run), "--data", str(sim_data), "--out", str(tmp_path / "p")]) == 2
    assert "label.expert_state" in capsys.readouterr().err
