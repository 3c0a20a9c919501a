"""What a gridded LPV problem will cost, before it is solved; a memory budget and a wall-clock limit.

The dense interior-point solver (``synthesis.lpv.small_sdp``, the default backend) holds, per LMI block
of size m, its coefficients against every variable (m^2 x n_vars numbers), and the Schur complement
(n_vars^2); each iteration costs about sum(m^2) n_vars^2 + n_vars^3 / 3 flops. Those numbers grow
with the fourth power of the state count: a 64-state plant on the Wu example's grid and basis needs
~12,500 variables, and was still solving after 180 s at 3.4 GB before this check existed.

:func:`synthesis_size` and :func:`analysis_size` count the variables and blocks of the LMIs that
:func:`synthesis.lpv.lpvsyn` and :func:`synthesis.lpv.lpvnorm` build (upper bounds: every projected
block counted at its unprojected size), and :meth:`ProblemSize.check` refuses one above a budget
with an error that names the size and the limit. :func:`time_limit` bounds the wall-clock time of a
block of code (the command line's ``--time-limit``).
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
from dataclasses import asdict, dataclass
from typing import Iterator

from synthesis.lpv.system import GriddedLPV, LPVError

__all__ = ["ProblemSize", "synthesis_size", "analysis_size", "BudgetError", "TimeLimitReached", "time_limit",
           "DEFAULT_MAX_BYTES", "ITERATIONS"]

#: the default memory budget of one solve (bytes): 4 GiB, a sixth of this machine's 24 GiB
DEFAULT_MAX_BYTES = 4 * 2 ** 30
#: interior-point iterations assumed by the time estimate (the Wu example's solves take 20-40)
ITERATIONS = 40
#: sustained dense flop rate assumed by the time estimate, one core (numpy's BLAS on this machine, order of)
FLOPS_PER_S = 5e9


class BudgetError(LPVError):
    """The problem is larger than the budget; the message names its size and the limit."""


class TimeLimitReached(RuntimeError):
    """The wall-clock limit passed before the solve ended."""

    status = "time_limit"


@dataclass(frozen=True)
class ProblemSize:
    """Variables and LMI blocks of one problem, and what the dense solver needs for it (upper bounds)."""

    what: str
    variables: int
    blocks: int
    largest_block: int
    block_entries: int          # sum of m^2 over the blocks
    bytes: int                  # coefficients (block_entries x variables) + Schur complement, float64
    flops_per_iteration: float

    @property
    def seconds_estimate(self) -> float:
        """Order of magnitude of the solve time on one core (``ITERATIONS`` x flops / ``FLOPS_PER_S``)."""
        return ITERATIONS * self.flops_per_iteration / FLOPS_PER_S

    def summary(self) -> dict:
        return {**asdict(self), "gib": self.bytes / 2 ** 30, "seconds_estimate": self.seconds_estimate}

    def check(self, max_bytes: float = DEFAULT_MAX_BYTES) -> "ProblemSize":
        """Self, or BudgetError when :attr:`bytes` exceeds ``max_bytes``."""
        if not (isinstance(max_bytes, (int, float)) and max_bytes > 0):
            raise ValueError(f"max_bytes: expected a number of bytes > 0, got {max_bytes!r}")
        if self.bytes > max_bytes:
            raise BudgetError(
                f"{self.what}: {self.variables:,} variables in {self.blocks} LMI blocks (largest {self.largest_block}) "
                f"need ~{_bytes(self.bytes)} and ~{_duration(self.seconds_estimate)} on the dense solver; "
                f"the budget is {_bytes(max_bytes)}. Reduce the states (balanced truncation), the grid "
                f"points or the basis functions, or raise the budget (--max-memory-gib)")
        return self


def _bytes(b: float) -> str:
    return f"{b / 2 ** 30:.1f} GiB" if b >= 2 ** 29 else f"{b / 2 ** 20:.1f} MiB"


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.0f} h"


def _size(what: str, variables: int, blocks: list[int]) -> ProblemSize:
    entries = sum(m * m for m in blocks)
    return ProblemSize(what=what, variables=variables, blocks=len(blocks), largest_block=max(blocks),
                       block_entries=entries, bytes=8 * (entries * variables + variables * variables),
                       flops_per_iteration=float(entries) * variables * variables + variables ** 3 / 3)


def _n_rates(plant: GriddedLPV, moving: bool) -> int:
    return len(plant.rates) if moving else 1


def synthesis_size(plant: GriddedLPV, *, quadratic: bool = False, constant_R: bool = False) -> ProblemSize:
    """The size of :func:`synthesis.lpv.lpvsyn`'s minimising solve on ``plant`` (the largest of its solves)."""
    n, N = plant.n_states, plant.n_points
    const_S = quadratic or plant.quadratic
    k_S = 1 if const_S else plant.n_basis
    k_R = 1 if (constant_R or const_S) else plant.n_basis
    tri = n * (n + 1) // 2
    variables = (k_R + k_S) * tri + 1
    m = n + plant.n_w + plant.n_z      # an R- or S-LMI block, before its projection
    rates = _n_rates(plant, not const_S)
    points = 1 if (const_S and k_R == 1) else N
    blocks = [m] * (2 * rates * N) + [2 * n] * points + [1]
    return _size("lpvsyn", variables, blocks)


def analysis_size(plant: GriddedLPV, controller_states: int, *, quadratic: bool = False) -> ProblemSize:
    """The size of :func:`synthesis.lpv.lpvnorm`'s analysis LMI for a controller with ``controller_states``."""
    if isinstance(controller_states, bool) or not isinstance(controller_states, int) or controller_states < 0:
        raise LPVError(f"controller_states: expected an integer >= 0, got {controller_states!r}")
    n, N = plant.n_states + controller_states, plant.n_points
    const = quadratic or plant.quadratic
    k = 1 if const else plant.n_basis
    variables = k * n * (n + 1) // 2 + 1
    m = n + plant.n_w + plant.n_z
    blocks = [m] * (_n_rates(plant, not const) * N) + [n] * (1 if const else N) + [1]
    return _size("lpvnorm", variables, blocks)


@contextlib.contextmanager
def time_limit(seconds: float | None) -> Iterator[None]:
    """Raise :class:`TimeLimitReached` in the calling (main) thread once ``seconds`` of wall time have passed.

    None: no limit. The signal is delivered between Python bytecodes, so a long call into a compiled solver
    ends first (the dense solver's iterations are fractions of a second; one Clarabel or SCS call is not
    interrupted). Only in the main thread (a POSIX interval timer); elsewhere it raises ValueError.
    """
    if seconds is None:
        yield
        return
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"time limit: expected a number of seconds > 0, got {seconds!r}")
    if threading.current_thread() is not threading.main_thread():
        raise ValueError("time limit: only in the main thread (it uses SIGALRM)")

    def fire(signum, frame):
        raise TimeLimitReached(f"the time limit of {seconds:g} s passed before the solve ended")

    previous = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, float(seconds))
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)
