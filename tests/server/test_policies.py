"""The console's policy pool: an idle instance holds nothing of its last scan."""
from __future__ import annotations

from server.policies import PolicyPool


def test_an_idle_policy_holds_nothing_of_its_last_scan(anat):
    pool = PolicyPool()
    expert, key = pool.take("expert")
    expert.reset({"anatomy": anat, "seed": 0})  # as a scan's policy thread does
    pool.give_back(key, expert)
    # It reads its subject's anatomy and cannot be reset without one: kept idle, it would hold
    # that subject in memory after the console let it go; it is cheap to make again instead.
    assert pool.idle_count() == 0
    assert pool.take("expert")[0] is not expert
    rule, key = pool.take("rule-based")
    pool.give_back(key, rule)
    assert pool.idle_count() == 1 and pool.take("rule-based")[0] is rule  # kept, reset, handed out again
