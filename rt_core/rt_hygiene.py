"""Real-time hygiene: scheduling class, memory locking, CPU affinity, garbage collector.

Each measure is applied when the process is permitted to, and reported when it
is not; none is ever fatal. Not real-time safe (call before entering a loop).
"""

from __future__ import annotations

import ctypes
import gc
import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

__all__ = ["HygieneReport", "apply_rt_hygiene", "gc_paused", "set_context_thread_priority"]

_MCL_CURRENT = 1
_MCL_FUTURE = 2
_PR_SET_TIMERSLACK = 29


@dataclass
class HygieneReport:
    """What was applied and what was refused (with the reason), per measure.

    Attributes
    ----------
    applied
        Measure name -> what was set, e.g. ``{"sched": "SCHED_FIFO priority 50"}``.
    refused
        Measure name -> why not, e.g. ``{"mlockall": "EPERM: Operation not permitted"}``.
    """

    applied: dict[str, str] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict[str, dict[str, str]]:
        """Return ``{"applied": ..., "refused": ...}`` (for JSON)."""
        return {"applied": dict(self.applied), "refused": dict(self.refused)}

    def __str__(self) -> str:
        parts = [f"{k}: {v}" for k, v in self.applied.items()]
        parts += [f"{k}: not applied ({v})" for k, v in self.refused.items()]
        return "; ".join(parts) if parts else "no real-time measures requested"


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def apply_rt_hygiene(
    *,
    fifo_priority: int | None = 50,
    cpus: Iterable[int] | None = None,
    lock_memory: bool = True,
    timer_slack_ns: int | None = 1,
) -> HygieneReport:
    """Apply real-time measures to the calling thread (scheduling, slack) and process (memory lock).

    Parameters
    ----------
    fifo_priority
        SCHED_FIFO priority (1..99) for the calling thread; ``None`` leaves the
        scheduling class alone.
    cpus
        CPU ids to pin the calling thread to; ``None`` leaves the affinity alone.
    lock_memory
        ``mlockall(MCL_CURRENT | MCL_FUTURE)`` for the whole process (no page
        faults to disk; needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK).
    timer_slack_ns
        Timer slack of the calling thread (``prctl(PR_SET_TIMERSLACK)``), so
        that absolute sleeps wake on time; ``None`` leaves it.

    Returns
    -------
    HygieneReport
    """
    rep = HygieneReport()
    if fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(fifo_priority)))
            rep.applied["sched"] = f"SCHED_FIFO priority {int(fifo_priority)}"
        except (OSError, ValueError, AttributeError) as exc:
            rep.refused["sched"] = f"SCHED_FIFO priority {fifo_priority}: {exc}"
    if cpus is not None:
        want = sorted(set(int(c) for c in cpus))
        try:
            os.sched_setaffinity(0, want)
            rep.applied["affinity"] = f"CPUs {want}"
        except (OSError, ValueError) as exc:
            rep.refused["affinity"] = f"CPUs {want}: {exc}"
    if lock_memory:
        libc = _libc()
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            rep.applied["mlockall"] = "MCL_CURRENT|MCL_FUTURE"
        else:
            err = ctypes.get_errno()
            rep.refused["mlockall"] = f"{os.strerror(err)} (errno {err})"
    if timer_slack_ns is not None:
        libc = _libc()
        if libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(int(timer_slack_ns)), 0, 0, 0) == 0:
            rep.applied["timer_slack"] = f"{int(timer_slack_ns)} ns"
        else:
            err = ctypes.get_errno()
            rep.refused["timer_slack"] = f"{os.strerror(err)} (errno {err})"
    return rep


def set_context_thread_priority(ctx, fifo_priority: int, report: HygieneReport | None = None) -> HygieneReport:
    """Ask libzmq to run the I/O threads of ``ctx`` under SCHED_FIFO (before any socket is created).

    Parameters
    ----------
    ctx
        A ``zmq.Context`` with no sockets yet.
    fifo_priority
        SCHED_FIFO priority of libzmq's I/O threads.
    report
        Report to add to (a new one when ``None``).

    Returns
    -------
    HygieneReport
        libzmq applies the setting when it starts its threads and ignores a
        refusal silently; the report says only that it was requested.
    """
    import zmq

    rep = report if report is not None else HygieneReport()
    try:
        ctx.set(zmq.THREAD_SCHED_POLICY, os.SCHED_FIFO)
        ctx.set(zmq.THREAD_PRIORITY, int(fifo_priority))
        rep.applied["zmq_io_threads"] = f"SCHED_FIFO priority {int(fifo_priority)} requested"
    except (zmq.ZMQError, AttributeError, ValueError) as exc:
        rep.refused["zmq_io_threads"] = str(exc)
    return rep


@contextmanager
def gc_paused(freeze: bool = True) -> Iterator[None]:
    """Disable the cyclic garbage collector (and move existing objects to the permanent generation).

    Restores the collector's previous enabled state on exit; ``gc.unfreeze`` is
    called when ``freeze`` was used.
    """
    was_enabled = gc.isenabled()
    if freeze:
        gc.collect()
        gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        if freeze:
            gc.unfreeze()
        if was_enabled:
            gc.enable()
