"""`ultrahit generate`: deterministic jobs, resumable runs, dataset content."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ultrahit.data import DatasetReader
from ultrahit.data.info import dataset_summary, summary_png
from ultrahit.rollout.generate import GenerateConfig, done_jobs, generate, make_jobs

REPO = Path(__file__).resolve().parents[2]
# child scripts run this checkout's code, whatever checkout an editable install points at
CHILD_ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}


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
    # Resuming with settings that would redefine the scan already saved is refused, before any scan.
    with pytest.raises(ValueError, match=r"other settings \(seed \(saved 0, now 7\)\)"):
        generate(root, GenerateConfig.preset("tiny", subjects={"train": 1, "val": 0}, seed=7), progress=False)
    again = generate(root, cfg, progress=False)  # the train job is already there; adding a val subject is fine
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


def test_consistent_labels_keep_the_trajectory_and_label_it_by_the_labelling_mode(tmp_path):
    """``labels="consistent"``: the same demonstration (executed actions, frames, stops), with
    ``label.gate`` / ``label.action`` from the expert's deterministic labelling mode, which a
    fresh labelling-mode expert replayed over the recorded states reproduces; a resume with the
    other label mode is refused before anything is written."""
    from ultrahit.anatomy import Population
    from ultrahit.core.actions import ACTIONS
    from ultrahit.env import ScanEnv
    from ultrahit.policies.expert import Expert, ExpertConfig
    sub = {"train": 1, "val": 0}
    plain, cons = tmp_path / "plain", tmp_path / "cons"
    generate(plain, GenerateConfig.preset("tiny", subjects=sub), progress=False)
    generate(cons, GenerateConfig.preset("tiny", subjects=sub, labels="consistent"), progress=False)
    a, b = DatasetReader(plain), DatasetReader(cons)
    for k in ("action", "label.stop", "label.stage", "observation.state"):
        assert np.array_equal(a.column(k), b.column(k)), k
    assert "label.action" not in a.schema.features and "label.action" in b.schema.features
    label_action = b.column("label.action").ravel()
    gate, demo_gate = b.column("label.gate").ravel(), a.column("label.gate").ravel()
    assert (gate != demo_gate).any() or (label_action != a.column("action").ravel()).any()  # some labels change
    assert "labels:consistent" in b.episodes[0]["notes"]
    differs = int((label_action != a.column("action").ravel()).sum())
    assert (dataset_summary(cons)["label_action_differs"] == differs
            and dataset_summary(plain)["label_action_differs"] is None)
    # Replay the labelling mode along the recorded scan: the same labels.
    job = make_jobs(GenerateConfig.preset("tiny", subjects=sub))[0]
    env = ScanEnv()
    obs, info = env.reset(Population().subject(job.subject_id), start=job.start,
                          motion=None if job.motion == "still" else job.motion, seed=job.seed, render_seed=job.seed)
    lab = Expert(ExpertConfig.labelling())
    lab.reset({"anatomy": env.anatomy, "seed": job.seed, "scoring": env.config.scoring})
    acts, stops = a.column("action").ravel(), a.column("label.stop").ravel()
    names = [x.name for x in ACTIONS]
    for i in range(len(acts)):
        d = lab.act(obs, info)
        if not stops[i]:
            assert gate[i] == (0 if d.action == "stop" else d.gate), i
            assert label_action[i] == (-1 if d.action == "stop" else names.index(d.action)), i
        obs, info = env.step("stop" if stops[i] else names[acts[i]])
    with pytest.raises(ValueError, match="labels=consistent.*--labels consistent"):
        generate(cons, GenerateConfig.preset("tiny", subjects={"train": 1, "val": 1}), progress=False)
    assert DatasetReader(cons).num_episodes == 1


def test_the_expert_label_of_every_frame_is_recomputed_from_its_stored_state(tmp_path):
    """Every frame carries the expert's decision variables (``label.expert_state``), and its rule
    recomputed from them alone gives the stored (consistent) expert label on every frame the
    demonstration did not stop on; stage-1 frames leave the stage-2 focus scores NaN."""
    from ultrahit.core.actions import ACTIONS
    from ultrahit.data.schema import EXPERT_STATE_KEY, EXPERT_STATE_NAMES
    from ultrahit.policies.expert import ExpertConfig
    from ultrahit.policies.expert_rule import decide, state_from_vector
    names = [a.name for a in ACTIONS]
    cons = tmp_path / "cons"
    generate(cons, GenerateConfig.preset("tiny", subjects={"train": 1, "val": 0}, cohort=1, labels="consistent"),
             progress=False)
    r = DatasetReader(cons)
    # The cohort's anatomy is scanned as a train subject, its separation from val/test recorded.
    assert sorted(e["subject_id"][0] for e in r.episodes) == ["C", "S"]
    assert {e["split"] for e in r.episodes} == {"train"}
    sep = json.loads((cons / "meta" / "ultrahit_generation.json").read_text())["separation"]
    assert sep["identical"] == 0 and sep["min_distance"] > 0.01 and sep["cohort"] == 1
    assert r.schema.features[EXPERT_STATE_KEY].names == EXPERT_STATE_NAMES
    states, stages = r.column(EXPERT_STATE_KEY), r.column("label.stage").ravel()
    stops, gates = r.column("label.stop").ravel(), r.column("label.gate").ravel()
    label_action = r.column("label.action").ravel()
    assert len(states) == len(stages) > 20 and np.isfinite(states[stages == 2]).all()
    assert np.isnan(states[stages == 1][:, EXPERT_STATE_NAMES.index("s2_score_up")]).all()
    checked = 0
    for i in range(len(states)):
        if stops[i]:
            continue  # the demonstration's own stop keeps its labels
        c = decide(state_from_vector(states[i]), int(stages[i]), ExpertConfig.labelling())
        assert label_action[i] == (-1 if c.action == "stop" else names.index(c.action)), i
        assert gates[i] == (0 if c.action == "stop" or c.action == ("forward", "yaw+")[stages[i] - 1] else 1), i
        checked += 1
    assert checked == len(states) - int(stops.sum())


def test_cli_dataset_info_rejects_a_non_dataset(tmp_path):
    out = subprocess.run([sys.executable, "-m", "ultrahit", "dataset", "info", str(tmp_path)],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "not a dataset" in out.stderr


# --- a kill at every step of a save, then a resumed run ----------------------------------
# The expert scan is replaced by a fast fake (generation's job -> frames step); everything
# from the writer down is the real code. The child arms a counter while the second job's
# episode is being saved and SIGKILLs itself right before step KILL_AT: each write of a
# journal part, the commit plan, the data file, the episodes file, tasks, stats, info, the
# journal's removal and the trash deletion.
FAKE_JOB = '''
import numpy as np
def fake_run_job(job, population_seed, population_size, labels="executed", expert_state=True, cohort_seed=1):
    rng = np.random.default_rng(job.seed % 1000)
    frames = []
    for i in range(5):
        frames.append({
            "observation.images.ultrasound": rng.integers(0, 256, (256, 256, 1), dtype=np.uint8),
            "observation.state": rng.normal(size=13).astype(np.float32),
            "action": np.array([-1 if i == 4 else i], dtype=np.int64),
            "label.stage": np.array([1], dtype=np.int64), "label.gate": np.array([0], dtype=np.int64),
            "label.stop": np.array([int(i == 4)], dtype=np.int64),
            "label.distances": np.zeros(6, np.float32), "label.view_scores": np.zeros(2, np.float32)})
        if expert_state:
            frames[-1]["label.expert_state"] = np.zeros(19, np.float32)
    return {"job": job, "frames": frames, "success": True, "result": {"failure": None},
            "subject_json": "{}", "motion_json": "{}", "rss_mib": 0.0}
'''

KILL_CHILD = FAKE_JOB + '''
import os, signal, sys, types
from pathlib import Path
import ultrahit.rollout.generate as gen
from ultrahit.data import commit as C, journal as J, writer as W

root, kill_at = Path(sys.argv[1]), int(sys.argv[2])
gen.run_job = fake_run_job
state = {"armed": False, "step": 0}

def step(name, fn):
    def wrapped(*a, **k):
        if state["armed"]:
            if state["step"] == kill_at:
                print("KILL", name, flush=True)
                os.kill(os.getpid(), signal.SIGKILL)
            state["step"] += 1
        return fn(*a, **k)
    return wrapped

C.atomic_write_parquet = step("commit.parquet", C.atomic_write_parquet)
W.atomic_write_parquet = step("writer.parquet", W.atomic_write_parquet)
W.atomic_write_json = step("writer.json", W.atomic_write_json)
J.atomic_write_parquet = step("journal.part", J.atomic_write_parquet)
J.atomic_write_json = step("journal.json", J.atomic_write_json)
J.EpisodeJournal.remove = step("journal.remove", J.EpisodeJournal.remove)
J.shutil = types.SimpleNamespace(rmtree=step("trash.rmtree", J.shutil.rmtree))
save = W.DatasetWriter.save_episode
def save_episode(self, *a, **k):
    state["armed"] = self.num_episodes == 1  # the second job's save
    try:
        return save(self, *a, **k)
    finally:
        state["armed"] = False
W.DatasetWriter.save_episode = save_episode
cfg = gen.GenerateConfig.preset("tiny", subjects={"train": 3, "val": 0})
gen.generate(root, cfg, progress=False)
print("STEPS", state["step"], flush=True)
'''


def _kill_run(tmp_path, kill_at: int) -> tuple[subprocess.CompletedProcess, object]:
    tmp_path.mkdir(parents=True, exist_ok=True)
    script = tmp_path / "child.py"
    script.write_text(KILL_CHILD)
    root = tmp_path / "ds"
    out = subprocess.run([sys.executable, str(script), str(root), str(kill_at)], capture_output=True,
                         text=True, timeout=120, env=CHILD_ENV)
    return out, root


def test_resume_after_a_kill_at_every_step_of_a_save_records_each_job_once(tmp_path, monkeypatch):
    import ultrahit.rollout.generate as gen
    ns: dict = {}
    exec(FAKE_JOB, ns)
    monkeypatch.setattr(gen, "run_job", ns["fake_run_job"])
    cfg = GenerateConfig.preset("tiny", subjects={"train": 3, "val": 0})
    jobs = sorted(j.job_id for j in make_jobs(cfg))
    full, _ = _kill_run(tmp_path / "count", 10**6)
    assert full.returncode == 0, full.stderr
    n_steps = int(full.stdout.split("STEPS")[1])
    assert n_steps >= 9  # part, plan, data, episodes, tasks, stats, info, remove, rmtree
    killed_in = []
    for k in range(n_steps):
        out, root = _kill_run(tmp_path / f"k{k}", k)
        assert out.returncode == -9, f"step {k}: {out.stdout} {out.stderr}"
        killed_in.append(out.stdout.split("KILL")[1].strip())
        s = generate(root, cfg, progress=False)
        r = DatasetReader(root)
        notes = [e["notes"].split()[0] for e in r.episodes]
        assert sorted(notes) == [f"job:{j}" for j in jobs], f"kill before {killed_in[-1]} (step {k}): {notes}"
        assert s["skipped"] + s["new"] == len(jobs)
        assert r.num_frames == 5 * len(jobs) and r.info["total_episodes"] == len(jobs)
        assert done_jobs(root) == set(jobs)
    assert {"commit.parquet", "writer.json", "journal.remove", "trash.rmtree"} <= set(killed_in)


@pytest.mark.parametrize("overrides, message", [
    ({"subjects": {"train": 0, "val": 0}}, "no subjects to scan"),
    ({"trajectories_per_subject": float("nan")}, "trajectories_per_subject must be a positive number"),
])
def test_a_config_that_would_scan_nothing_is_refused(overrides, message):
    with pytest.raises(ValueError, match=message):
        GenerateConfig.preset("tiny", **overrides)
