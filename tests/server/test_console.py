"""The console over a day of subjects: it keeps ``subjects_kept`` subjects in memory, never lets the
robot's current one go, and a subject it let go gives the same observation when chosen again.

Counted from the library's anatomy cache (every anatomy the console builds goes through it) and
from the environments alive in the process, for the subjects this module loads only (other test
modules may hold subjects of their own, so the module picks subjects nobody holds)."""
from __future__ import annotations

import gc

import cv2
import numpy as np
import pytest
from console_helpers import live_console, polite_client, wait_until

from server.config import ConsoleConfig
from ultrahit.anatomy import ANATOMY_CACHE, Population
from ultrahit.env import ScanEnv

KEPT = 2


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with live_console(tmp_path_factory.mktemp("subjects"), subjects_kept=KEPT) as s:
        yield s


@pytest.fixture(scope="module")
def subjects(srv) -> dict[str, str]:
    """Three subjects (more than KEPT) that nothing else in this process holds, id -> fingerprint.

    Other test modules in the same process may still hold environments or anatomies of their own
    subjects (the cache finds an anatomy again while anyone uses it), so the module counts only
    subjects nobody had loaded when it started: the training split's last ones, checked free."""
    pop = Population(srv.config.population_seed, srv.config.population_size)
    gc.collect()
    held = set(ANATOMY_CACHE.alive()) | {o._subject.fingerprint() for o in gc.get_objects()
                                         if type(o) is ScanEnv and o._subject is not None}
    free = {}
    for sid in reversed(pop.split("train")):
        fp = pop.subject(sid).fingerprint()
        if fp not in held:
            free[sid] = fp
        if len(free) == 3:
            return free
    raise AssertionError("no three subjects free of other tests' environments")


def _ours_alive(subjects: dict[str, str]) -> set[str]:
    return {sid for sid, fp in subjects.items() if fp in ANATOMY_CACHE.alive()}


def _worlds_of(subjects: dict[str, str]) -> list[ScanEnv]:
    """Environments (physics, renderer) alive for this module's subjects."""
    fps = set(subjects.values())
    return [o for o in gc.get_objects() if type(o) is ScanEnv
            and o._subject is not None and o._subject.fingerprint() in fps]


@pytest.fixture(scope="module")
def first_observation(srv, subjects) -> np.ndarray:
    """The first subject loaded (seed 5): the observation a policy decides on first."""
    with polite_client(srv) as api:
        api.acquire()
        api.ok(api.put("/api/mode", {"mode": "teleop"}))
        return _reset(api, next(iter(subjects)), seed=5)


def _reset(api, sid: str, seed: int) -> np.ndarray:
    """Load ``sid`` on the robot; the observation a policy would decide on first."""
    api.acquire()
    # (Building a subject takes seconds, more on a loaded machine than the client's default wait.)
    out = api.ok(api.post("/api/episode/reset", {"subject": sid, "start": "good", "seed": seed}, timeout=300))
    assert out["subject_id"] == sid
    return api.srv.service.backend.last_obs["image"].copy()


def test_the_setting_is_checked():
    for bad in (0, 9, 1.5, True, "2"):
        with pytest.raises(ValueError, match="subjects_kept"):
            ConsoleConfig(subjects_kept=bad)
    assert ConsoleConfig().subjects_kept == 2


def test_switching_subjects_keeps_at_most_the_bound_and_never_the_current_one_away(srv, subjects,
                                                                                   first_observation):
    backend = srv.service.backend
    assert ANATOMY_CACHE.config.max_subjects == KEPT  # the console's setting, while it runs
    with polite_client(srv) as api:
        api.acquire()
        api.ok(api.put("/api/mode", {"mode": "teleop"}))
        for i, (sid, fp) in enumerate(subjects.items()):
            if i:  # (the first is loaded by first_observation)
                _reset(api, sid, seed=5)
            alive = _ours_alive(subjects)
            assert sid in alive and len(alive) <= KEPT, alive
            assert backend.anatomy is not None and backend.spec.subject.fingerprint() == fp
            assert [w.anatomy for w in _worlds_of(subjects)] == [backend.anatomy]  # one world: the robot's
        first = next(iter(subjects))
        assert first not in _ours_alive(subjects)  # let go: two subjects came after it

        # The current subject is kept: a learned scan on it reuses its anatomy, and scans.
        current = list(subjects)[-1]
        live = backend.anatomy
        api.acquire()
        api.ok(api.put("/api/mode", {"mode": "autonomous"}))
        scan_id = api.ok(api.post("/api/scans", {"policy": "ultrahit", "subject": current, "seed": 5},
                                  timeout=300))["scan_id"]
        assert backend.anatomy is live
        tl = wait_until(lambda: (lambda t: t if t["count"] >= 3 else None)(
            api.ok(api.get(f"/api/scans/{scan_id}/timeline"))), 300, 0.2, "three decisions")
        assert all(0.0 <= d["stop_prob"] <= 1.0 and d["kind"] in ("routine", "corrective", "stop")
                   for d in tl["decisions"])
        # The scan's resource counts a decision once it is applied, a moment after the timeline shows it.
        scan = wait_until(lambda: (lambda s: s if s["decisions"] >= 3 else None)(
            api.ok(api.get(f"/api/scans/{scan_id}"))), 60, 0.2, "three applied decisions")
        assert scan["subject_id"] == current
        rob = api.state()["robot"]
        assert 0.5 < rob["contact_force_n"] < 10.0  # the probe on the neck
        img = cv2.imdecode(np.frombuffer(api.get("/api/image.png").content, np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.shape == (256, 256) and img.std() > 5  # a B-mode image, not a blank frame
        assert len(_ours_alive(subjects)) <= KEPT
        if scan["state"] == "running":
            api.ok(api.post("/api/scans/abort"))
        wait_until(lambda: api.ok(api.get(f"/api/scans/{scan_id}"))["state"] != "running", 30, 0.1,
                   "the scan to end")
        api.acquire()
        api.ok(api.put("/api/mode", {"mode": "teleop"}))


def test_a_subject_let_go_gives_the_same_observation_when_chosen_again(srv, subjects, first_observation):
    first, *others = subjects
    with polite_client(srv) as api:
        api.acquire()
        api.ok(api.put("/api/mode", {"mode": "teleop"}))
        for sid in others:  # (already loaded, and kept, after the test above)
            _reset(api, sid, seed=0)
        assert first not in _ours_alive(subjects)
        again = _reset(api, first, seed=5)  # built again
        assert np.array_equal(first_observation, again)
        assert len(_ours_alive(subjects)) <= KEPT
