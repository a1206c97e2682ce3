"""`ultrahit generate`: deterministic jobs, resumable runs, dataset content."""
import subprocess
import sys

import numpy as np
import pytest

from ultrahit.data import DatasetReader
from ultrahit.data.info import dataset_summary, summary_png
from ultrahit.generation import GenerateConfig, done_jobs, generate, make_jobs


def test_job_list_is_deterministic_and_follows_the_paper_preset():
    cfg = GenerateConfig.preset("paper")
    jobs = make_jobs(cfg)
    assert len(jobs) == 233
    assert len({j.subject_id for j in jobs}) == 81
    assert {j.split for j in jobs} == {"train", "val"}
    assert len({j.subject_id for j in jobs if j.record_stage2}) == 28
    assert make_jobs(cfg) == jobs
    poor = np.mean([j.start == "poor" for j in jobs])
    assert 0.15 < poor < 0.45
    with pytest.raises(ValueError, match="preset"):
        GenerateConfig.preset("huge")


def test_generate_resumes_and_writes_labelled_episodes(tmp_path):
    cfg = GenerateConfig.preset("tiny", subjects={"train": 1, "val": 1})
    root = tmp_path / "ds"
    first = generate(root, GenerateConfig.preset("tiny", subjects={"train": 1, "val": 0}), progress=False)
    assert first["new"] == 1 and not first["errors"]
    again = generate(root, cfg, progress=False)  # the train job is already there
    assert again["skipped"] == 1 and again["new"] == 1
    assert done_jobs(root) == {j.job_id for j in make_jobs(cfg)}
    r = DatasetReader(root)
    assert r.num_episodes == 2
    eps = r.episodes
    assert {e["split"] for e in eps} == {"train", "val"}
    assert all(e["operator"] == "expert-sim" for e in eps)
    stage = r.column("label.stage")
    stop = r.column("label.stop")
    assert set(np.unique(stage)) == {1, 2}
    assert stop.sum() == 4  # end of stage 1 and stage 2 in both episodes
    gate = r.column("label.gate")
    assert 0 < gate.mean() < 0.5
    img = r.frame(0)["observation.images.ultrasound"]
    assert img.shape == (256, 256, 1) and img.dtype == np.uint8
    s = dataset_summary(root)
    assert s["episodes"] == 2 and s["trajectories_with_stage"][2] == 2
    assert summary_png(s, tmp_path / "s.png").stat().st_size > 10_000


def test_cli_dataset_info_rejects_a_non_dataset(tmp_path):
    out = subprocess.run([sys.executable, "-m", "ultrahit.cli", "dataset", "info", str(tmp_path)],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "not a dataset" in out.stderr
