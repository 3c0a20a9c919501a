"""Real-time hygiene is applied when permitted, reported when not, and never raises."""

from __future__ import annotations

import gc
import os
import threading

from rt_core.rt_hygiene import HygieneReport, apply_rt_hygiene, gc_paused


def _in_thread(fn):
    box = {}
    th = threading.Thread(target=lambda: box.setdefault("r", fn()))
    th.start()
    th.join(30)
    return box["r"]


def test_impossible_requests_are_reported_not_raised():
    rep = _in_thread(lambda: apply_rt_hygiene(fifo_priority=1000, cpus=[10_000], lock_memory=False, timer_slack_ns=None))
    assert isinstance(rep, HygieneReport)
    assert "sched" in rep.refused and "affinity" in rep.refused
    assert "not applied" in str(rep)


def test_every_measure_is_either_applied_or_refused():
    def work():
        rep = apply_rt_hygiene(fifo_priority=10, cpus=sorted(os.sched_getaffinity(0)), lock_memory=False)
        policy = os.sched_getscheduler(0)
        return rep, policy

    rep, policy = _in_thread(work)
    for key in ("sched", "affinity", "timer_slack"):
        assert (key in rep.applied) != (key in rep.refused)
    if "sched" in rep.applied:
        assert policy == os.SCHED_FIFO  # the report tells the truth
    assert set(rep.as_dict()) == {"applied", "refused"}


def test_gc_paused_restores_the_collector():
    assert gc.isenabled()
    with gc_paused():
        assert not gc.isenabled()
    assert gc.isenabled()
    gc.disable()
    try:
        with gc_paused(freeze=False):
            assert not gc.isenabled()
        assert not gc.isenabled()
    finally:
        gc.enable()
