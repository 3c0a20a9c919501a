"""Axial load profiles F_x(t) of the HIL experiments (paper section 5).

A profile is a small description (kind and numbers) that the compiled emulator evaluates at every
sample; :meth:`LoadProfile.evaluate` is the numpy statement of the same formulas.

- ``constant``: ``F_x = F0``.
- ``ramp``: ``F_x = F0 + rate t`` until ``F_end``, then held (paper 5.1: from 337 N at about 20 N/s).
- ``step``: the lever load after the electromagnet releases the weight (paper 5.2), as the step response
  of a second-order system fitted to the reported shape: ``F0 = 1500 N`` until ``t_step = 0.27 s``,
  then towards ``F1 = 2050 N`` with the peak at ``t_step + t_peak`` (paper: about 2600 N at about
  0.3 s) and inside ``SETTLE_BAND`` of the step by 1.5 s. The two shape numbers give the natural
  frequency and damping in closed form (:func:`step_profile`); the fitted peak is then 2550 N: a
  second-order response that settles by 1.5 s cannot overshoot by the 100 % that 2600 N would need.
  The experiment's step (``parse_profile("step")``) holds F0 for ``STEP_SETTLE_S`` first, with the
  loop closed: in the paper the active beam was in closed loop long before the step, so the record
  before it holds no transient of closing the loop. Its times are on the paper's axis shifted by
  that settle (``LoadProfile.t_origin_s``): the step comes at t_origin + 0.27 s.
- ``table``: a CSV file of ``t, F_x`` (s, N), linear interpolation, held after the last row.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["LoadProfile", "ProfileError", "constant_profile", "ramp_profile", "step_profile", "table_profile",
           "parse_profile", "PROFILE_KINDS", "KIND_CODES"]

PROFILE_KINDS = ("constant", "ramp", "step", "table")
#: integer codes of the kinds, as the compiled emulator reads them
KIND_CODES = {k: i for i, k in enumerate(PROFILE_KINDS)}

#: paper 5.1 / 5.2 numbers
RAMP_F0_N = 337.0
RAMP_RATE_N_PER_S = 20.0
STEP_F0_N = 1500.0
STEP_F1_N = 2050.0
STEP_T_S = 0.27
STEP_T_PEAK_S = 0.30
STEP_T_SETTLED_S = 1.5
#: s of F0 with the loop closed before the experiment's step (its t = 0): the integrator's transient of
#: closing the loop on the imperfect beam (0.03 mm at 1500 N) is over by then (measured: |mean q| < 1e-4 mm
#: after 1.5 s of closed loop)
STEP_SETTLE_S = 2.0
#: the step load is "settled" when inside this fraction of the step (2 %: the usual settling band)
SETTLE_BAND = 0.02
#: largest accepted load in a profile, N (the rig's lever reaches about 5000 N; margin for tests)
F_MAX_ACCEPTED_N = 1.0e5


class ProfileError(ValueError):
    """A load profile is malformed: bad numbers, or a CSV file that cannot be used."""


@dataclass(frozen=True)
class LoadProfile:
    """A load profile: ``kind`` and its numbers (``params``, N, s) or a table ``t_s``, ``F_N``.

    ``duration_s`` is the natural length of the experiment (ramp: until ``F_end``; step: 2.5 s;
    table: its last time; constant: ``inf``).
    """

    kind: str
    params: tuple[float, ...]
    t_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(1), repr=False)
    F_N: NDArray[np.float64] = field(default_factory=lambda: np.zeros(1), repr=False)
    duration_s: float = math.inf
    source: str = ""
    #: s, where the paper's t = 0 lies on the run's time axis (the step's settle before it; 0 otherwise)
    t_origin_s: float = 0.0

    @property
    def code(self) -> int:
        return KIND_CODES[self.kind]

    def evaluate(self, t: NDArray | float) -> NDArray[np.float64]:
        """F_x(t) in N for times t in s (numpy reference of the compiled evaluation)."""
        t = np.asarray(t, dtype=float)
        a = self.params
        if self.kind == "constant":
            return np.full_like(t, a[0])
        if self.kind == "ramp":
            return np.minimum(a[0] + a[1] * t, a[2])
        if self.kind == "step":
            F0, F1, ts, wn, zeta = a
            tau = np.maximum(t - ts, 0.0)
            wd = wn * math.sqrt(1.0 - zeta**2)
            resp = 1.0 - np.exp(-zeta * wn * tau) * (np.cos(wd * tau) + zeta / math.sqrt(1.0 - zeta**2) * np.sin(wd * tau))
            return F0 + (F1 - F0) * resp
        return np.interp(t, self.t_s, self.F_N)

    def as_arrays(self) -> tuple[int, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(code, params, t table, F table) as the compiled emulator takes them."""
        par = np.zeros(5)
        par[:len(self.params)] = self.params
        return self.code, par, np.ascontiguousarray(self.t_s, float), np.ascontiguousarray(self.F_N, float)

    def describe(self) -> dict:
        """JSON-serialisable description (for the recording's attributes)."""
        d = {"kind": self.kind, "params": list(self.params), "duration_s": None if math.isinf(self.duration_s)
             else self.duration_s, "source": self.source, "t_origin_s": self.t_origin_s}
        if self.kind == "table":
            d["rows"] = int(len(self.t_s))
        return d


def _finite(name: str, v: float, lo: float = -math.inf, hi: float = math.inf) -> float:
    if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
        raise ProfileError(f"profile '{name}': expected a finite number in [{lo}, {hi}], got {v!r}")
    return float(v)


def constant_profile(F0_N: float = RAMP_F0_N) -> LoadProfile:
    """A constant load F0 (N)."""
    return LoadProfile("constant", (_finite("F0_N", F0_N, 0.0, F_MAX_ACCEPTED_N),), source="constant")


def ramp_profile(F0_N: float = RAMP_F0_N, rate_N_per_s: float = RAMP_RATE_N_PER_S,
                 F_end_N: float = 5000.0) -> LoadProfile:
    """Ramp from F0 at ``rate`` (N/s) up to ``F_end`` (N), then held (paper: 337 N, 20 N/s, F_x,max)."""
    F0 = _finite("F0_N", F0_N, 0.0, F_MAX_ACCEPTED_N)
    rate = _finite("rate_N_per_s", rate_N_per_s, 1e-6, 1e6)
    F_end = _finite("F_end_N", F_end_N, F0, F_MAX_ACCEPTED_N)
    return LoadProfile("ramp", (F0, rate, F_end), duration_s=(F_end - F0) / rate, source="ramp")


def step_profile(F0_N: float = STEP_F0_N, F1_N: float = STEP_F1_N, t_step_s: float = STEP_T_S,
                 t_peak_s: float = STEP_T_PEAK_S, t_settled_s: float = STEP_T_SETTLED_S,
                 duration_s: float = 2.5, settle_s: float = 0.0) -> LoadProfile:
    """Second-order step from F0 to F1 (N) at ``t_step``, peak at ``t_peak``, inside SETTLE_BAND at ``t_settled``.

    Closed-form fit: the damped period gives ``omega_d = pi / (t_peak - t_step)``, the envelope
    ``exp(-zeta omega_n (t_settled - t_step)) = SETTLE_BAND`` gives ``zeta omega_n``. ``settle_s`` (s)
    of F0 come first: every time above is then ``settle_s`` later on the run's axis and
    ``t_origin_s = settle_s``.
    """
    settle = _finite("settle_s", settle_s, 0.0, 1e4)
    F0 = _finite("F0_N", F0_N, 0.0, F_MAX_ACCEPTED_N)
    F1 = _finite("F1_N", F1_N, 0.0, F_MAX_ACCEPTED_N)
    ts = _finite("t_step_s", t_step_s, 0.0, 1e4)
    tp = _finite("t_peak_s", t_peak_s, ts + 1e-6, 1e4)
    tset = _finite("t_settled_s", t_settled_s, tp + 1e-6, 1e4)
    wd = math.pi / (tp - ts)
    sigma = -math.log(SETTLE_BAND) / (tset - ts)
    wn = math.hypot(wd, sigma)
    return LoadProfile("step", (F0, F1, ts + settle, wn, sigma / wn),
                       duration_s=_finite("duration_s", duration_s, 0.0, 1e6) + settle, source="step", t_origin_s=settle)


def table_profile(path: str | Path) -> LoadProfile:
    """Read a CSV file of ``t, F_x`` rows (s, N); an optional header row of non-numbers is skipped.

    Raises
    ------
    ProfileError
        Unreadable file, fewer than two rows, a row without exactly two numbers, non-finite values,
        times not strictly increasing or not starting at >= 0, or negative loads; the message gives
        the line number and what was expected.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ProfileError(f"profile file {str(p)!r}: cannot read it ({exc})") from exc
    rows: list[tuple[float, float]] = []
    for lineno, rec in enumerate(csv.reader(text.splitlines()), start=1):
        if not rec or all(not c.strip() for c in rec) or rec[0].lstrip().startswith("#"):
            continue
        if len(rec) != 2:
            raise ProfileError(f"profile file {str(p)!r} line {lineno}: expected 2 columns (t_s, F_x_N), got {len(rec)}")
        try:
            t, F = float(rec[0]), float(rec[1])
        except ValueError:
            if not rows and lineno == 1:
                continue  # header
            raise ProfileError(f"profile file {str(p)!r} line {lineno}: expected two numbers, got {rec!r}") from None
        if not (math.isfinite(t) and math.isfinite(F)):
            raise ProfileError(f"profile file {str(p)!r} line {lineno}: expected finite numbers, got {rec!r}")
        if F < 0.0 or F > F_MAX_ACCEPTED_N:
            raise ProfileError(f"profile file {str(p)!r} line {lineno}: expected F_x in [0, {F_MAX_ACCEPTED_N}] N, got {F}")
        if rows and t <= rows[-1][0]:
            raise ProfileError(f"profile file {str(p)!r} line {lineno}: expected t > {rows[-1][0]} s "
                               f"(strictly increasing), got {t}")
        if not rows and t < 0.0:
            raise ProfileError(f"profile file {str(p)!r} line {lineno}: expected t >= 0 s, got {t}")
        rows.append((t, F))
    if len(rows) < 2:
        raise ProfileError(f"profile file {str(p)!r}: expected at least 2 rows of t_s, F_x_N, got {len(rows)}")
    arr = np.array(rows)
    return LoadProfile("table", (), t_s=arr[:, 0].copy(), F_N=arr[:, 1].copy(), duration_s=float(arr[-1, 0]),
                       source=str(p))


def parse_profile(spec: str | None, F_end_N: float = 5000.0) -> LoadProfile:
    """Profile from a command-line spec.

    ``None`` -> constant 337 N; ``constant[:F0]``, ``ramp[:F0[:rate[:F_end]]]``, ``step``, or a CSV path
    (anything with a ``.csv`` suffix or an existing file).
    """
    if spec is None:
        return constant_profile()
    head, *rest = spec.split(":")
    try:
        nums = [float(v) for v in rest]
    except ValueError:
        nums = None
    if head in ("constant", "ramp", "step") and nums is not None:
        if head == "constant":
            if len(nums) > 1:
                raise ProfileError(f"profile {spec!r}: expected constant[:F0_N], got {len(nums)} numbers")
            return constant_profile(*nums)
        if head == "ramp":
            if len(nums) > 3:
                raise ProfileError(f"profile {spec!r}: expected ramp[:F0_N[:rate_N_per_s[:F_end_N]]], got {len(nums)} numbers")
            defaults = [RAMP_F0_N, RAMP_RATE_N_PER_S, F_end_N]
            return ramp_profile(*(nums + defaults[len(nums):]))
        if nums:
            raise ProfileError(f"profile {spec!r}: the step profile takes no numbers (the paper's shape)")
        return step_profile(settle_s=STEP_SETTLE_S)
    if spec.endswith(".csv") or Path(spec).is_file():
        return table_profile(spec)
    raise ProfileError(f"profile {spec!r}: expected constant[:F0], ramp[:F0[:rate[:F_end]]], step or a CSV file")
