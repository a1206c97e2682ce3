"""The anatomy cache: the few most recently used subjects kept, the rest let go; a subject still in
use is never freed nor built twice; a subject let go and asked for again is built again.

Cheap stand-ins for anatomies keep these tests to milliseconds; the real anatomy's rebuild gives
the same scan (tests/env/test_scan_env.py)."""
from __future__ import annotations

import threading
import time
import weakref

import pytest

from ultrahit.anatomy import ANATOMY_CACHE, AnatomyCache, AnatomyCacheConfig, Subject


class _Built:
    """A stand-in anatomy (weak-referenceable, like ``Anatomy``)."""

    def __init__(self, key: str):
        self.key = key


class _Builder:
    def __init__(self):
        self.calls: list[str] = []

    def __call__(self, key: str):
        def build() -> _Built:
            self.calls.append(key)
            return _Built(key)
        return build


def test_keeps_the_most_recent_subjects_and_lets_the_others_go():
    cache, build = AnatomyCache(AnatomyCacheConfig(max_subjects=2)), _Builder()
    refs = {}
    for key in ("A", "B", "C", "D", "E"):
        refs[key] = weakref.ref(cache.get(key, build(key)))
        assert len(cache.kept()) <= 2
        assert cache.kept()[-1] == key
    assert cache.kept() == ("D", "E")
    assert set(cache.alive()) == {"D", "E"}
    assert [k for k, r in refs.items() if r() is not None] == ["D", "E"]  # freed, not merely forgotten
    cache.get("D", build("D"))  # a hit: most recent again, not built again
    assert cache.kept() == ("E", "D") and build.calls == ["A", "B", "C", "D", "E"]


def test_the_oldest_subject_is_let_go_before_a_new_one_is_built():
    """A build's peak memory holds the subjects kept minus one, not all of them plus the new one."""
    cache = AnatomyCache(AnatomyCacheConfig(max_subjects=2))
    refs = {k: weakref.ref(cache.get(k, lambda k=k: _Built(k))) for k in ("A", "B")}
    seen = {}

    def build_c() -> _Built:
        seen["alive"] = [k for k, r in refs.items() if r() is not None]
        return _Built("C")
    cache.get("C", build_c)
    assert seen["alive"] == ["B"] and cache.kept() == ("B", "C")


def test_a_subject_in_use_is_never_freed_nor_built_twice():
    cache, build = AnatomyCache(AnatomyCacheConfig(max_subjects=1)), _Builder()
    live = cache.get("A", build("A"))  # held, as the environment scanning it holds it
    for key in ("B", "C", "D"):
        cache.get(key, build(key))
    assert cache.kept() == ("D",)
    assert set(cache.alive()) == {"A", "D"}
    assert cache.get("A", build("A")) is live  # found among the live ones
    assert build.calls == ["A", "B", "C", "D"]
    assert cache.kept() == ("A",)


def test_a_subject_let_go_is_built_again_when_asked_for():
    cache, build = AnatomyCache(AnatomyCacheConfig(max_subjects=1)), _Builder()
    first = weakref.ref(cache.get("A", build("A")))
    cache.get("B", build("B"))
    assert first() is None and "A" not in cache.alive()
    again = cache.get("A", build("A"))
    assert again.key == "A" and build.calls == ["A", "B", "A"]


def test_configure_trims_at_once_and_returns_the_previous_setting():
    cache, build = AnatomyCache(), _Builder()
    for key in "ABCD":
        cache.get(key, build(key))
    assert cache.kept() == tuple("ABCD")  # the default keeps four
    before = cache.configure(AnatomyCacheConfig(max_subjects=2))
    assert before == AnatomyCacheConfig() and cache.config.max_subjects == 2
    assert cache.kept() == ("C", "D") and set(cache.alive()) == {"C", "D"}
    cache.clear()
    assert cache.kept() == () and cache.alive() == ()


def test_threads_asking_for_one_subject_share_one_copy_built_once():
    cache = AnatomyCache(AnatomyCacheConfig(max_subjects=2))
    calls: list[int] = []
    started = threading.Event()

    def build() -> _Built:
        calls.append(1)
        started.set()
        time.sleep(0.2)  # the others ask while it builds
        return _Built("A")

    got: list[_Built] = []
    threads = [threading.Thread(target=lambda: got.append(cache.get("A", build))) for _ in range(4)]
    threads[0].start()
    started.wait(timeout=5)
    for t in threads[1:]:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert len(got) == 4 and all(g is got[0] for g in got)
    assert len(calls) == 1


def test_builds_of_different_subjects_never_overlap():
    cache = AnatomyCache(AnatomyCacheConfig(max_subjects=4))
    running, most = [0], [0]
    lock = threading.Lock()

    def builder(key: str):
        def build() -> _Built:
            with lock:
                running[0] += 1
                most[0] = max(most[0], running[0])
            time.sleep(0.05)
            with lock:
                running[0] -= 1
            return _Built(key)
        return build

    threads = [threading.Thread(target=cache.get, args=(k, builder(k))) for k in "ABCD"]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert most[0] == 1 and set(cache.kept()) == set("ABCD")


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2", None])
def test_the_setting_is_checked(bad):
    with pytest.raises(ValueError, match="max_subjects"):
        AnatomyCacheConfig(max_subjects=bad)
    with pytest.raises(ValueError, match="AnatomyCacheConfig"):
        AnatomyCache().configure({"max_subjects": 2})


def test_subjects_build_their_anatomy_through_the_process_cache(anat):
    # (conftest's ``anat`` is the standard subject's, built through the cache.)
    assert Subject.standard().anatomy() is anat
    assert Subject.standard().fingerprint() in ANATOMY_CACHE.alive()


def test_a_process_forked_during_a_build_can_build_its_own():
    import multiprocessing as mp
    cache = AnatomyCache(AnatomyCacheConfig(max_subjects=2))
    started, release = threading.Event(), threading.Event()

    def slow() -> _Built:
        started.set()
        release.wait(timeout=10)
        return _Built("A")

    t = threading.Thread(target=cache.get, args=("A", slow))
    t.start()
    started.wait(timeout=5)
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=lambda: q.put(cache.get("B", lambda: _Built("B")).key))
    p.start()
    p.join(timeout=20)
    release.set()
    t.join(timeout=10)
    assert p.exitcode == 0 and q.get(timeout=5) == "B"
