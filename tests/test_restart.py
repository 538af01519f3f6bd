"""The launcher's restart budget: a number of restarts within a sliding window."""

from __future__ import annotations

from mdb.restart import BACKOFF_MAX_S, RestartBudget


def test_a_crash_loop_is_given_up_on_after_the_burst():
    b = RestartBudget(burst=3, window_s=60.0)
    now = 0.0
    for _ in range(3):
        assert b.allow(now)
        now += b.delay(now, ran_s=1.0) + 1.0
    assert not b.allow(now) and b.total == 3


def test_occasional_crashes_over_a_long_run_keep_being_restarted():
    # The case: killed six times in 85 s (and more later); never five within 60 s.
    b = RestartBudget(burst=5, window_s=60.0)
    for kill in range(20):
        now = 15.0 * kill
        assert b.allow(now), kill
        b.delay(now, ran_s=14.0)
    assert b.total == 20 and len(b.recent) == 4


def test_a_zero_window_counts_over_the_whole_run():
    b = RestartBudget(burst=2, window_s=0.0)
    for now in (0.0, 1000.0):
        assert b.allow(now)
        b.delay(now, ran_s=100.0)
    assert not b.allow(1e6)


def test_back_off_doubles_within_the_window_and_is_skipped_after_a_long_run():
    b = RestartBudget(burst=10, window_s=60.0)
    assert [b.delay(float(t), ran_s=1.0) for t in range(5)] == [0.5, 1.0, 2.0, 4.0, BACKOFF_MAX_S]
    assert b.delay(5.0, ran_s=120.0) == 0.0
