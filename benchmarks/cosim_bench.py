"""Co-simulation speed (the ``cosim`` section of ``beamctl bench``): in-process against ZeroMQ lock-step.

Both run the paper's active ramp with the same controller, plant and seed, side by side in this
process and its emulator process: the in-process co-simulation (:mod:`hil.cosim`, one compiled loop)
and the lock-step run over ipc (the emulator in its own process, the compiled controller loop here).
Each reports simulated seconds per wall second of the serving loop (start-up and compilation
excluded: the emulator's own serve time, the co-simulation's loop time). The co-simulation runs
before and after the lock-step run; the figure is their median.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["bench_cosim", "COUNTS"]

#: per bench mode: simulated seconds of the co-simulated ramp (None: the whole ramp, to its stop) and of
#: the lock-step ipc run
COUNTS: dict[str, dict[str, float | None]] = {
    "full": {"cosim_s": None, "lockstep_s": 30.0},
    "quick": {"cosim_s": None, "lockstep_s": 4.0},
    "smoke": {"cosim_s": 1.0, "lockstep_s": 0.3},
}


def _pct(values: list[float]) -> dict[str, float]:
    import numpy as np

    v = np.asarray(values, float)
    if v.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def bench_cosim(mode: str, controller: str | None = None, log=print) -> dict[str, Any]:
    """Measure the co-simulated ramp and the lock-step ipc ramp; returns the ``cosim`` section.

    ``controller``: artifact path (default: the shipped one). Keys: ``realtime_factor`` (median of the
    co-simulation runs), ``lockstep_ipc_realtime_factor``, ``ratio_cosim_over_lockstep``,
    ``cosim_runs`` (each: simulated s, wall s, factor, stop reason), ``us_per_sample`` (percentiles over
    the co-simulation's chunks), ``lockstep_ipc`` (simulated s, serve wall s, rows).
    """
    from hil.cosim import warm_up
    from hil.experiments import RunSpec, run_one

    c = COUNTS[mode]
    ctrl = Path(controller) if controller else None
    warm_up()
    runs: list[dict[str, Any]] = []
    chunks: list[float] = []
    with tempfile.TemporaryDirectory(prefix="beamctl-cosim-bench-") as tmp:
        def cosim() -> None:
            o = run_one(RunSpec(experiment="ramp", mode="active", out=Path(tmp) / "cosim", transport="cosim",
                                controller=ctrl, duration_s=c["cosim_s"], record=False))
            e = o.emulator
            runs.append({"simulated_s": e["rows"] / 5000.0, "wall_s": e["wall_s"],
                         "realtime_factor": e["realtime_factor"], "stop_reason": e["reason"], "rows": e["rows"]})
            chunks.extend(e["chunk_us_per_sample"])
            log(f"cosim ramp: {runs[-1]['simulated_s']:.1f} s simulated in {e['wall_s']:.2f} s "
                f"({e['realtime_factor']:.1f}x real time, {e['reason']})")

        cosim()
        t0 = time.monotonic()
        o = run_one(RunSpec(experiment="ramp", mode="active", out=Path(tmp) / "lockstep", transport="ipc",
                            controller=ctrl, duration_s=c["lockstep_s"]))
        e = o.emulator
        lock = {"simulated_s": e["rows"] / 5000.0, "serve_wall_s": e["wall_s"], "rows": e["rows"],
                "run_wall_s": time.monotonic() - t0, "stop_reason": e["reason"]}
        lock_factor = lock["simulated_s"] / lock["serve_wall_s"]
        log(f"lock-step ipc ramp: {lock['simulated_s']:.1f} s simulated in {lock['serve_wall_s']:.2f} s "
            f"({lock_factor:.2f}x real time)")
        cosim()
    factor = statistics.median(r["realtime_factor"] for r in runs)
    return {"realtime_factor": factor, "lockstep_ipc_realtime_factor": lock_factor,
            "ratio_cosim_over_lockstep": factor / lock_factor, "cosim_runs": runs,
            "us_per_sample": _pct(chunks), "lockstep_ipc": lock,
            "what": "active ramp, shipped plant and seed; simulated s per wall s of the serving loop"}
