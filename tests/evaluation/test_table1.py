"""``ultrahit table1``: Wilson intervals, the report end to end on two subjects with the rule-based
policies, resume after a partial run, settings that changed, and methods that are not registered."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ultrahit.anatomy import Population
from ultrahit.cli.main import main
from ultrahit.evaluation.stats import cosine_max, pooled_force_figures, scan_force_figures, wilson_interval
from ultrahit.evaluation.table1 import run as t1
from ultrahit.evaluation.table1.folder import open_folder
from ultrahit.evaluation.table1.report import NO_ENCODER, write_report
from ultrahit.evaluation.table1.run import MethodSpec, Table1Config, parse_methods, run_table1
from ultrahit.policies import registry

METHODS = ["rule-based", "rule-based-explore"]


class BlockMeanEncoder:
    """A tiny stand-in for the Stop Model's encoder: 8x8 block means of the frame."""

    name = "block-mean-8x8 (test)"

    def encode(self, frames: np.ndarray) -> np.ndarray:
        f = np.asarray(frames, dtype=np.float64)
        n, h, w = f.shape
        return f.reshape(n, 8, h // 8, 8, w // 8).mean(axis=(2, 4)).reshape(n, 64)


def _subjects(n: int):
    pop = Population()
    return [pop.subject(i) for i in pop.split("test")[:n]]


def test_wilson_interval_matches_published_values() -> None:
    # Newcombe (1998), Stat Med 17:857, example: 81/263 -> 0.2553-0.3662; 0/10 -> 0-0.2775.
    w = wilson_interval(81, 263)
    assert (round(w.lo, 4), round(w.hi, 4)) == (0.2553, 0.3662)
    w = wilson_interval(0, 10)
    assert w.lo == 0.0 and round(w.hi, 4) == 0.2775
    w = wilson_interval(16, 20)  # the paper's UltraHiT Final-ICA
    assert (round(w.lo, 4), round(w.hi, 4)) == (0.5840, 0.9193) and w.format() == "80% (16/20) [58-92]"
    assert wilson_interval(10, 10).hi == pytest.approx(1.0)
    assert math.isnan(wilson_interval(0, 0).lo)
    for bad in ((3, 2), (-1, 4), (1.5, 4)):
        with pytest.raises(ValueError, match="k"):
            wilson_interval(*bad)


def test_force_figures_and_cosine() -> None:
    s = scan_force_figures([2.0, 9.0, 10.0, 4.0], period_s=0.5)
    assert s["seconds_above"] == 1.0 and s["mean_n"] == pytest.approx(6.25) and s["max_n"] == 10.0
    f = pooled_force_figures([[2.0, 9.0], [4.0, 4.0, 12.0]], period_s=1.0)
    assert f.mean_n == pytest.approx(6.2) and f.seconds_above_mean == pytest.approx(1.0) and f.seconds_above_max == 1.0
    assert pooled_force_figures([[]], 1.0) is None
    ref = np.array([1.0, 0.0])
    assert cosine_max(np.array([[0.0, 1.0], [1.0, 1.0], [0.0, 0.0]]), ref) == pytest.approx(2 ** -0.5)
    with pytest.raises(ValueError, match="features"):
        cosine_max(np.zeros((3, 3)), ref)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """Two test subjects x the two rule-based methods, two workers, with the test encoder."""
    out = tmp_path_factory.mktemp("t1") / "report"
    cfg = Table1Config(methods=parse_methods(METHODS), subjects=_subjects(2), workers=2, progress=False)
    records = run_table1(cfg, out, encoder=BlockMeanEncoder())
    settings = json.loads((out / "settings.json").read_text())
    return cfg, out, records, write_report(cfg, records, out, settings)


def test_table1_end_to_end_writes_every_scan_table_and_figures(report) -> None:
    cfg, out, records, rep = report
    assert len(records) == 4 and {r["method"] for r in records} == set(METHODS)
    files = sorted(out.glob("scans/*/*.json"))
    assert len(files) == 4
    for r in records:
        assert r["force_source"] in ("total_force_n", "contact_force_n") and len(r["force_samples"]) > 10
        assert -1.0 <= r["cosine"] <= 1.0 + 1e-9  # max similarity to the expert's final ICA view
        assert r["corrections"] == (0 if r["method"] == "rule-based" else r["corrections"])
    # paired comparison: both methods met the same start pose seed on each subject
    seeds = {(r["subject_id"], r["method"]): r["seed"] for r in records}
    for s in cfg.subjects:
        assert seeds[s.subject_id, "rule-based"] == seeds[s.subject_id, "rule-based-explore"]
    assert len(list(out.glob("reference/*.png"))) == 2
    md = (out / "table1.md").read_text()
    for m in records:
        k = sum(r["final_ica"] for r in records if r["method"] == m["method"])
        assert f"({k}/2)" in md
    assert "| Rule-based | paper | 10 | 20% (2/10)" in md and "0.6124" in md  # the paper's rows beside ours
    assert "block-mean-8x8" in md
    assert not [ln for ln in md.splitlines() if "| ours |" in ln and NO_ENCODER in ln]
    for name in ("failures.png", "robustness.png", "variants.png", "examples/rule-based.png",
                 "examples/rule-based-explore.png"):
        assert (out / name).stat().st_size > 10_000, name
    summary = json.loads((out / "summary.json").read_text())
    assert [m["method"] for m in summary["methods"]] == METHODS
    # Success by the subjects' ICA variant (what the Corrective Gate is for): every scan counted once.
    variant_of = {s.subject_id: s.params.ica_variant for s in cfg.subjects}
    assert summary["variant_subjects"] == {v: list(variant_of.values()).count(v) for v in set(variant_of.values())}
    for m in METHODS:
        got = summary["variants"][m]
        assert {v: g["scans"] for v, g in got.items()} == summary["variant_subjects"]
        for v, g in got.items():
            assert g["final_ica"]["k"] == sum(r["final_ica"] for r in records if r["method"] == m
                                 and variant_of[r["subject_id"]] == v)
    assert "## Final-ICA by the subject's ICA variant" in md
    assert all(f"{v} ({n})" in md for v, n in summary["variant_subjects"].items())
    assert summary["methods"][0]["final_ica"]["wilson95"][0] <= summary["methods"][0]["final_ica"]["rate"]


def test_no_encoder_says_so_instead_of_a_number(report) -> None:
    cfg, out, records, _ = report
    plain = [dict(r, cosine=None) for r in records]
    settings = dict(json.loads((out / "settings.json").read_text()), encoder=None)
    cfg2 = Table1Config(methods=cfg.methods, subjects=cfg.subjects, examples=False)
    md = write_report(cfg2, plain, out.parent / "plain", settings)["markdown"]
    rows = [ln for ln in md.splitlines() if "| ours |" in ln]
    assert len(rows) == 2 and all(NO_ENCODER in ln for ln in rows)
    # `--encoder none` beside a learned method's run folder: no encoder, as its help says
    shipped = str(Path(__file__).resolve().parents[2] / "models" / "ultrahit-cpu")
    learned = tuple(parse_methods([f"ultrahit={shipped}"]))
    assert Table1Config(methods=learned, subjects=cfg.subjects, encoder_run="none").encoder_run is None
    assert Table1Config(methods=learned, subjects=cfg.subjects).encoder_run == shipped


def test_resume_after_a_partial_run_and_refuse_changed_settings(tmp_path, monkeypatch) -> None:
    out = tmp_path / "report"
    cfg = Table1Config(methods=parse_methods(METHODS), subjects=_subjects(1), progress=False, examples=False)
    real_scan = t1.ScanWorker.scan
    calls = []

    def dies_on_second(self, job, keep_frames=False):
        if calls:
            raise KeyboardInterrupt  # a kill after the first scan was saved
        calls.append(job)
        return real_scan(self, job, keep_frames)

    monkeypatch.setattr(t1.ScanWorker, "scan", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        run_table1(cfg, out)
    done = list(out.glob("scans/*/*.json"))
    assert len(done) == 1 and not [p for p in out.rglob(".*") if p.is_file()]
    first = done[0].read_text()
    monkeypatch.setattr(t1.ScanWorker, "scan", real_scan)
    ran = []
    monkeypatch.setattr(t1.ScanWorker, "scan", lambda self, job, keep_frames=False: ran.append(job) or
                        real_scan(self, job, keep_frames))
    records = run_table1(cfg, out)
    assert len(records) == 2 and len(ran) == 1 and ran[0].method.name != calls[0].method.name
    assert done[0].read_text() == first  # the saved scan was not run again nor rewritten
    changed = Table1Config(methods=parse_methods(METHODS), subjects=_subjects(1), seed=1, progress=False)
    with pytest.raises(ValueError, match="other settings.*seed"):
        run_table1(changed, out)
    assert main(["table1", "--out", str(out), "--subject", cfg.subjects[0].subject_id, "--seed", "1",
                 "--method", "rule-based"]) == 2  # refused by the CLI too


def test_methods_join_an_existing_folder_and_the_report_covers_them_all(tmp_path, monkeypatch, capsys) -> None:
    """A researcher adds a method to a finished report (same subjects, conditions and seeds: a
    paired comparison) without rerunning the others; naming fewer methods continues the folder's;
    the same label with another policy is refused."""
    out = tmp_path / "report"
    sid = _subjects(1)[0].subject_id
    assert main(["table1", "--out", str(out), "--subject", sid, "--method", "rule-based", "--no-examples"]) == 0
    first = (out / "scans" / "rule-based" / f"{sid}__good__still__r0.json").read_text()
    ran = []
    real_scan = t1.ScanWorker.scan
    monkeypatch.setattr(t1.ScanWorker, "scan", lambda self, job, keep_frames=False: ran.append(job.method.name) or
                        real_scan(self, job, keep_frames))
    capsys.readouterr()
    assert main(["table1", "--out", str(out), "--subject", sid, "--method", "rule-based-explore", "--no-examples"]) == 0
    table = capsys.readouterr().out
    assert ran == ["rule-based-explore"]  # only the new method's scan ran
    assert "| rule-based-explore | ours |" in table and "| rule-based | ours |" in table
    saved = json.loads((out / "settings.json").read_text())
    assert [m["label"] for m in saved["methods"]] == ["rule-based", "rule-based-explore"]
    assert (out / "scans" / "rule-based" / f"{sid}__good__still__r0.json").read_text() == first
    summary = json.loads((out / "summary.json").read_text())
    assert [m["method"] for m in summary["methods"]] == ["rule-based", "rule-based-explore"]
    ran.clear()
    assert main(["table1", "--out", str(out), "--subject", sid, "--method", "rule-based", "--no-examples"]) == 0
    assert ran == [] and "| rule-based-explore | ours |" in capsys.readouterr().out  # fewer: the folder's, resumed
    cfg = Table1Config(methods=[MethodSpec("rule-based-explore", label="rule-based")], subjects=_subjects(1),
                       cohort="given", population=saved["population"], progress=False, examples=False)
    with pytest.raises(ValueError, match="other settings.*methods: 'rule-based' has another policy"):
        run_table1(cfg, out)
    assert json.loads((out / "settings.json").read_text()) == saved  # nothing already saved is changed
    (out / "scans" / "rule-based-explore" / f"{sid}__good__still__r0.json").unlink()
    assert main(["table1", "--out", str(out), "--subject", sid, "--method", "rule-based", "--no-examples"]) == 0
    assert ran == ["rule-based-explore"]  # a folder's method not named still completes its scans
    ran.clear()
    (out / "scans" / "rule-based-explore" / f"{sid}__good__still__r0.json").unlink()
    stale = {**saved, "methods": [saved["methods"][0], {**saved["methods"][1], "run_runtime": {"x": 1}}]}
    (out / "settings.json").write_text(json.dumps(stale))  # as if its run folder had changed since
    assert main(["table1", "--out", str(out), "--subject", sid, "--method", "rule-based", "--no-examples"]) == 2
    assert "'rule-based-explore' of the report folder has scans to run" in capsys.readouterr().err and ran == []


def test_unknown_method_is_a_clear_error_naming_the_registered(capsys, tmp_path) -> None:
    with pytest.raises(ValueError, match=r"'ultrahit-v9' is not a registered policy; registered: .*rule-based"):
        parse_methods(["ultrahit-v9=runs/cpu"])
    assert main(["table1", "--out", str(tmp_path / "r"), "--method", "no-such-policy", "--subjects", "1"]) == 2
    err = capsys.readouterr().err
    assert "no-such-policy" in err and "expert" in err and "rule-based-explore" in err
    assert not (tmp_path / "r").exists()  # nothing written for a bad command
    with pytest.raises(ValueError, match="run folder .* does not exist"):
        parse_methods([f"rule-based={tmp_path / 'missing'}"])


def test_a_run_folder_reaches_the_policy_as_run(tmp_path, monkeypatch) -> None:
    seen = []

    def factory(run=None):
        seen.append(run)
        return registry.make_policy("rule-based")
    monkeypatch.setitem(registry._EXTRA, "fake-learned", ("test policy", factory))
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    ms = parse_methods([f"fake-learned={tmp_path / 'a'}", f"fake-learned={tmp_path / 'b'}", "rule-based"])
    assert [m.name for m in ms] == ["fake-learned[a]", "fake-learned[b]", "rule-based"]
    ms[0].make()
    assert seen == [tmp_path / "a"]
    assert MethodSpec("rule-based").make().name == "rule-based"


def test_settings_record_the_learned_policies_runtime_options(tmp_path) -> None:
    """A learned method's settings carry its decision options (force guard, loop escape,
    thresholds), so a folder made before one of them changed is not continued with it."""
    from ultrahit.policies.learned import config as learned
    cfg = Table1Config(methods=parse_methods(["ultrahit", "rule-based"]), subjects=_subjects(1), progress=False)
    settings = t1.settings_of(cfg, None)
    options = settings["methods"][0]["options"]
    assert options["loop_escape_steps"] == learned.LOOP_ESCAPE_STEPS
    assert options["force_band_n"] == list(learned.FORCE_BAND_N)
    assert "options" not in settings["methods"][1]
    out = tmp_path / "report"
    open_folder(out, settings)
    saved = json.loads((out / "settings.json").read_text())
    saved["methods"][0]["options"]["loop_escape_steps"] = None  # made by a policy without the escape
    (out / "settings.json").write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="other settings.*methods"):
        open_folder(out, settings)


def test_option_overrides_reach_the_learned_policies_and_their_settings(tmp_path, capsys, monkeypatch) -> None:
    """``--option revisit_after_s=null``: the learned methods are built with it and the settings
    record it (so it never mixes with default scans); a bad name or value is a one-line error
    before any scan runs."""
    from dataclasses import replace
    opts = t1.parse_options(["revisit_after_s=null", "force_band_n=[2.5, 6.0]"])
    assert opts == {"revisit_after_s": None, "force_band_n": (2.5, 6.0)}
    m = replace(parse_methods(["ultrahit"])[0], options=tuple(sorted(opts.items())))
    cfg = Table1Config(methods=[m], subjects=_subjects(1), progress=False)
    rec = t1.settings_of(cfg, None)["methods"][0]["options"]
    assert rec["revisit_after_s"] is None and rec["force_band_n"] == [2.5, 6.0]
    seen = {}
    monkeypatch.setattr(t1, "make_policy", lambda name, **kw: seen.update(kw) or name)
    m.make()
    assert seen == {"revisit_after_s": None, "force_band_n": (2.5, 6.0)}
    with pytest.raises(ValueError, match="unknown field 'no_such_option' of LearnedPolicyConfig; "
                                         "allowed: .*revisit_after_s"):
        t1.parse_options(["no_such_option=1"])
    with pytest.raises(ValueError, match="stop_threshold_s2 must be in"):
        t1.parse_options(["stop_threshold_s2=2"])
    with pytest.raises(ValueError, match="--option revisit_after_s: expected a number or null, got 'soon'"):
        t1.parse_options(["revisit_after_s=soon"])
    with pytest.raises(ValueError, match="--option: device cannot be set here"):
        t1.parse_options(["device=cpu"])
    assert main(["table1", "--out", str(tmp_path / "r"), "--method", "ultrahit", "--option", "bogus=1"]) == 2
    assert "bogus" in capsys.readouterr().err and not (tmp_path / "r").exists()


def test_set_overrides_the_runs_configuration_by_field(tmp_path, capsys) -> None:
    """``table1 --set FIELD=VALUE`` goes through the same typed helper as ``train --set``: fields of
    Table1Config by name, the ones other options own refused, a bad value a one-line error."""
    cfg = Table1Config(methods=parse_methods(["rule-based"]), subjects=_subjects(1), progress=False)
    assert cfg.start_method == "fork"
    got = t1.set_fields(cfg, ["repeats=2", "starts=[\"good\", \"poor\"]", "encoder_run=none"])
    assert (got.repeats, got.starts, got.encoder_run, got.start_method) == (2, ("good", "poor"), None, "fork")
    assert t1.set_fields(cfg, []) is cfg
    with pytest.raises(ValueError, match="--set: methods cannot be set here; allowed: cohort, starts"):
        t1.set_fields(cfg, ["methods=[]"])
    with pytest.raises(ValueError, match="--set repeats: expected an integer, got 'twice'"):
        t1.set_fields(cfg, ["repeats=twice"])
    with pytest.raises(ValueError, match=r"start must be among \['good', 'poor'\]"):
        t1.set_fields(cfg, ["starts=[\"bad\"]"])
    sid = _subjects(1)[0].subject_id
    assert main(["table1", "--out", str(tmp_path / "r"), "--subject", sid, "--method", "rule-based",
                 "--set", "bogus=1"]) == 2
    err = capsys.readouterr().err
    assert "unknown field 'bogus' of Table1Config" in err and err.count("\n") == 1 and not (tmp_path / "r").exists()


def test_settings_record_the_run_folders_own_runtime_recommendation(tmp_path, sim_run) -> None:
    """A run whose ``run.json`` recommends another stop rule (``runtime``) decides differently,
    so its scans never join a folder made before that recommendation changed."""
    import shutil
    run = tmp_path / "run"
    shutil.copytree(sim_run, run)
    cfg = Table1Config(methods=parse_methods([f"ultrahit={run}"]), subjects=_subjects(1), progress=False)
    before = t1.settings_of(cfg, None)
    assert before["methods"][0]["run_runtime"] == {}
    meta = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**meta, "runtime": {"stop_consecutive_s2": 3}}))
    after = t1.settings_of(cfg, None)
    assert after["methods"][0]["run_runtime"] == {"stop_consecutive_s2": 3}
    out = tmp_path / "report"
    open_folder(out, before)
    with pytest.raises(ValueError, match="other settings.*methods"):
        open_folder(out, after)
