"""`ultrahit views`: labels that match the environment's scoring, labels the stored state
recomputes, resume after a kill, one-line config errors."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ultrahit.rollout.views as V
from ultrahit.core.actions import ROUTINE, get_action
from ultrahit.data import DatasetReader
from ultrahit.data.schema import EXPERT_STATE_KEY, NUM_ACTIONS
from ultrahit.env import EnvConfig
from ultrahit.env.scoring import score_view
from ultrahit.policies.expert import ExpertConfig
from ultrahit.policies.expert_rule import decide, state_from_vector
from ultrahit.rollout.generate import job_subject, make_jobs
from ultrahit.ultrasound import UltrasoundRenderer

REPO = Path(__file__).resolve().parents[2]
CHILD_ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
# One real path (one subject), views of four of its decisions: both stages, every kind likely.
CFG = V.ViewsConfig.preset("tiny", subjects={"train": 1, "val": 0}, views_per_step=6, path_steps=4)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """The dataset of CFG and what the worker returned (the env's own reports of the path)."""
    root = tmp_path_factory.mktemp("views") / "ds"
    outs = []
    real = V.run_views_job

    def keep(job, cfg):
        out = real(job, cfg)
        outs.append(out)
        return out

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(V, "run_views_job", keep)
        summary = V.views(root, CFG, progress=False)
    assert summary["new"] == 1 and not summary["errors"] and summary["frames"] == 4 * 6
    return root, outs[0]


def _columns(root):
    r = DatasetReader(root)
    keys = ("label.probe_pose_patient", "label.perturbation", "label.view_kind", "label.view_scores", "label.stage",
            "label.success", "action", "label.action", "label.gate", "label.stop", EXPERT_STATE_KEY)
    return r, {k: r.column(k) for k in keys}


def test_labels_match_the_environments_own_scoring_at_the_same_pose(made):
    root, out = made
    r, c = _columns(root)
    anat = job_subject(out["job"], CFG.population_seed, CFG.population_size, CFG.cohort_seed).anatomy()
    scoring, renderer = EnvConfig().scoring, UltrasoundRenderer(anat, EnvConfig().probe)
    kinds = c["label.view_kind"].reshape(-1)
    assert set(kinds) >= {0} and len(set(kinds)) >= 3
    path_pose = None
    for i in range(r.num_frames):
        T = V.pose_from_vec(c["label.probe_pose_patient"][i])
        pert = c["label.perturbation"][i]
        if kinds[i] == 0:
            path_pose = T
            assert np.all(pert == 0)
            # The env reported this very pose during the scan: same scores, same expert decision.
            step = next(s for s in out["steps"] if np.allclose(s["T"], T, atol=1e-12))
            env_scores = [step["env_scores"]["stage1"], step["env_scores"]["stage2"]]
            assert np.array_equal(c["label.view_scores"][i], np.array(env_scores, np.float32))
            executed = -1 if step["action"] == "stop" else get_action(step["action"]).index
            assert int(c["label.action"][i]) == executed
        else:
            # The stored pose is the path pose moved by the stored perturbation, in the probe frame.
            assert np.allclose(V.perturbed_pose(path_pose, pert), T, atol=1e-9)
        force = float(c[EXPERT_STATE_KEY][i][0])
        frame = renderer.render(T, force_n=max(force, 0.0))
        s = score_view(anat, T, scoring, in_contact=frame.contact_fraction > 0.25)
        assert np.allclose(c["label.view_scores"][i], [s.stage1, s.stage2], atol=1e-6), i
        stage = int(c["label.stage"][i])
        assert int(c["label.success"][i]) == int(s.ica_longitudinal if stage == 2 else s.bifurcation_visible)
    assert {1, 2} <= set(c["label.stage"].reshape(-1))


def test_the_stored_state_recomputes_the_stored_label_on_every_frame(made):
    root, _ = made
    r, c = _columns(root)
    lab = ExpertConfig.labelling()
    for i in range(r.num_frames):
        stage = int(c["label.stage"][i])
        choice = decide(state_from_vector(c[EXPERT_STATE_KEY][i]), stage, lab)
        stop = choice.action == "stop"
        assert int(c["label.stop"][i]) == int(stop)
        idx = int(c["label.action"][i])
        assert idx == int(c["action"][i])
        assert (idx == -1) if stop else (0 <= idx < NUM_ACTIONS)
        if not stop:
            assert get_action(idx).name == choice.action
            assert int(c["label.gate"][i]) == int(choice.action != ROUTINE[stage])


def test_a_second_run_of_the_same_config_adds_nothing_and_another_config_is_refused(made):
    root, _ = made
    n = DatasetReader(root).num_frames
    again = V.views(root, CFG, progress=False)
    assert again["new"] == 0 and again["skipped"] == 1 and DatasetReader(root).num_frames == n
    with pytest.raises(ValueError, match=r"other settings \(views_per_step \(saved 6, now 5\)\)"):
        V.views(root, V.ViewsConfig.preset("tiny", subjects={"train": 1, "val": 0}, views_per_step=5, path_steps=4),
                progress=False)


# A fast fake job (frames of the right schema); the writer, resume and job bookkeeping are real.
FAKE = '''
import numpy as np
import ultrahit.rollout.views as V
from ultrahit.core.actions import ROUTINE, get_action
def fake(job, cfg):
    schema = V.views_schema()
    frame = {k: np.zeros(f.shape, f.numpy_dtype) for k, f in schema.features.items()}
    frame["label.stage"][0] = 1
    frame["label.probe_pose_patient"][3] = 1.0
    return {"job": job, "frames": [frame] * 3, "steps": [], "success": True, "failure": None, "subject_json": "{}",
            "motion_json": "[]", "scan_s": 0.0, "views_s": 0.0}
'''
KILL_CHILD = FAKE + '''
import os, signal, sys
from ultrahit.data import writer as W
V.run_views_job = fake
save = W.DatasetWriter.save_episode
def save_then_die(self, *a, **k):
    out = save(self, *a, **k)
    os.kill(os.getpid(), signal.SIGKILL)  # right after the first episode is saved
    return out
W.DatasetWriter.save_episode = save_then_die
V.views(sys.argv[1], V.ViewsConfig.preset("tiny", subjects={"train": 3, "val": 0}), progress=False)
'''


def test_a_run_killed_after_its_first_episode_resumes_with_every_job_once(tmp_path, monkeypatch):
    script, root = tmp_path / "child.py", tmp_path / "ds"
    script.write_text(KILL_CHILD)
    out = subprocess.run([sys.executable, str(script), str(root)], capture_output=True, text=True, timeout=120,
                         env=CHILD_ENV)
    assert out.returncode == -9, out.stderr
    assert DatasetReader(root).num_episodes == 1
    ns: dict = {}
    exec(FAKE, ns)
    monkeypatch.setattr(V, "run_views_job", ns["fake"])
    cfg = V.ViewsConfig.preset("tiny", subjects={"train": 3, "val": 0})
    s = V.views(root, cfg, progress=False)
    assert s["skipped"] == 1 and s["new"] == 2
    notes = sorted(e["notes"].split()[0] for e in DatasetReader(root).episodes)
    assert notes == sorted(f"job:{j.job_id}" for j in make_jobs(cfg.generate_config()))


@pytest.mark.parametrize("overrides, message", [
    ({"views_per_step": 0}, r"views_per_step must be an integer in \[1, 64\], got 0"),
    ({"path_steps": 0}, "path_steps must be None"),
    ({"paths_per_subject": float("nan")}, "paths_per_subject must be a positive number"),
    ({"kind_shares": (0.0, 0.0, 0.0)}, "kind_shares must be three non-negative numbers"),
    ({"near_steps": (2.0, 1.0)}, "near_steps must be"),
    ({"force_spread_n": (1.0, -1.0, 1.0)}, "force_spread_n must be"),
    ({"max_dz_mm": 0}, "max_dz_mm must be a positive number"),
    ({"workers": 0}, r"workers must be an integer in \[1, 64\]"),
    ({"subjects": {"train": 0, "val": 0}}, "no subjects to scan"),
    ({"subjects": {"tran": 1}}, "unknown split 'tran'"),
])
def test_bad_config_values_give_one_line_errors(overrides, message):
    with pytest.raises(ValueError, match=message) as e:
        V.ViewsConfig.preset("tiny", **overrides)
    assert "\n" not in str(e.value)


def test_an_unknown_preset_is_refused_with_the_choices():
    with pytest.raises(ValueError, match=r"unknown preset 'huge'; choose one of \['cpu', 'scale', 'tiny'\]"):
        V.ViewsConfig.preset("huge")
