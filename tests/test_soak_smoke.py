"""The rig soak (``beamctl soak``, benchmarks/rig_soak.py) runs for 6 s and writes sane JSON.

Asserted: what is stable on a noisy machine (it ran, the daemon stayed active, no false watchdog
trip, swaps happened, the keys are there, the numbers are sane), never a latency or a miss rate.
The figures of the pure helpers (histogram percentiles, the RSS slope) are checked exactly.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from benchmarks.rig_soak import hist_diff, hist_percentiles_us, rss_slope_mib_per_h

#: the smoke soak's length after activate, s (``--minutes`` SMOKE_SOAK_S / 60): a swap every
#: SMOKE_SWAP_EVERY_S, a sample every SMOKE_SAMPLE_EVERY_S. The figures below scale with it; the long
#: soak is the benchmark's own job (docs/benchmarks.md)
SMOKE_SOAK_S = 6.0
SMOKE_SWAP_EVERY_S = 2.0  # swaps at 2 and 4 s (>= 2 asserted), 6 s when the loop gets there first
SMOKE_SAMPLE_EVERY_S = 0.5  # 12-13 samples (>= 10 asserted)
#: the smoke soak takes ~20 s on the 2-core machine (daemon JIT, emulator start, teardown); the bound
#: only keeps a hang from stalling the suite
SOAK_TIMEOUT_S = 300
#: the smoke run's watchdog, periods of 200 us: 100 ms (as tests/test_daemon_process.py). With the rig
#: default (25 periods, 5 ms) a 30 s run on the shared 2-core machine, other tests running beside it,
#: tripped once in two tries (the emulator's own longest gap was 150 periods): what the real soak is
#: for, not what a smoke test can assert
SMOKE_WATCHDOG_PERIODS = 500
#: loop rate of the rig (5 kHz) and telemetry rate of the daemon (the rig default, 100 Hz)
LOOP_HZ = 5000.0
TELEMETRY_HZ = 100.0
#: keys the report must have (dotted)
KEYS = ("duration_s", "passed", "failures", "interrupted", "ended_early",
        "loop.cycles", "loop.misses", "loop.miss_rate", "loop.stale",
        "latency.p50_us", "latency.p99_us", "latency.p999_us", "latency.bin_ns",
        "watchdog.trips", "watchdog.false_trips",
        "swaps.requested", "swaps.done", "swaps.swap_us.p50", "swaps.swap_us.max", "swaps.request_s.max",
        "memory.first_rss_mib", "memory.last_rss_mib", "memory.growth_mib_per_h", "memory.warmup_s",
        "daemon.state_end", "emulator.failsafe_events", "emulator.done.counters", "incidents", "machine.load_1m_max",
        "telemetry.live_subscriber.telemetry_frames", "drift.first.p999_us", "drift.last.p999_us", "samples")


def _get(d: dict, dotted: str):
    for part in dotted.split("."):
        d = d[part]
    return d


def test_import_is_cheap():
    code = ("import sys, benchmarks.rig_soak\n"
            "heavy = [m for m in ('numpy', 'zmq', 'numba', 'scipy', 'hil.rig.daemon') if m in sys.modules]\n"
            "assert not heavy, heavy\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_histogram_percentiles_and_difference():
    # 1000 counts: 900 in bin 3, 90 in bin 10, 9 in bin 40, 1 in bin 400 (250 ns bins)
    h = {3: 900, 10: 90, 40: 9, 400: 1}
    assert hist_percentiles_us(h, 250, (50.0, 99.0, 99.9, 100.0)) == [1.0, 2.75, 10.25, 100.25]
    assert hist_percentiles_us({}, 250) == [None, None, None]
    assert hist_diff({3: 5, 4: 2}, {3: 5, 1: 0}) == {4: 2}


def test_rss_slope_is_least_squares():
    t = [0.0, 600.0, 1200.0, 1800.0]
    r = [1024.0 * (100 + 2.0 * x / 3600) for x in t]  # 100 MiB + 2 MiB/h, exactly
    fit = rss_slope_mib_per_h(t, r)
    assert math.isclose(fit["slope_mib_per_h"], 2.0, rel_tol=1e-12) and fit["slope_stderr_mib_per_h"] < 1e-9
    assert rss_slope_mib_per_h([0.0, 1.0], [1.0, 2.0])["slope_mib_per_h"] is None


@pytest.mark.slow
def test_soak_smoke(tmp_path):
    out = tmp_path / "soak.json"
    r = subprocess.run([sys.executable, "-m", "benchmarks.rig_soak", "--minutes", str(SMOKE_SOAK_S / 60.0),
                        "--swap-every-s", str(SMOKE_SWAP_EVERY_S), "--sample-every-s", str(SMOKE_SAMPLE_EVERY_S),
                        "--watchdog-periods", str(SMOKE_WATCHDOG_PERIODS), "--json", str(out),
                        "--out", str(tmp_path / "run"), "--no-progress"],
                       capture_output=True, text=True, timeout=SOAK_TIMEOUT_S)
    assert out.exists(), r.stdout + r.stderr
    res = json.loads(out.read_text())
    for k in KEYS:
        _get(res, k)  # KeyError names the missing key
    assert r.returncode == 0 and res["passed"], (res["failures"], r.stdout, r.stderr)
    assert res["daemon"]["state_end"] == "active" and res["watchdog"]["false_trips"] == 0
    # the soak's length, to 20 % below (the samples' scheduling) and 10 s above (a slow last sample)
    assert 0.8 * SMOKE_SOAK_S <= res["duration_s"] <= SMOKE_SOAK_S + 10.0
    # 5 kHz for the soak; generous: a loaded machine delays frames, it does not lose a third of them
    assert res["loop"]["cycles"] > 2 / 3 * LOOP_HZ * SMOKE_SOAK_S and res["loop"]["dropped"] == 0
    assert res["swaps"]["done"] >= 2 and res["swaps"]["failed"] == 0 and res["swaps"]["all_bumpless"]
    assert 0 < res["latency"]["p50_us"] <= res["latency"]["p99_us"] <= res["latency"]["p999_us"]
    assert res["memory"]["first_rss_mib"] > 10 and len(res["samples"]) >= 10
    assert res["emulator"]["done"]["reason"] == "stopped"
    # ~100 Hz beside the stalled one; like the loop's cycles, a third may be late, not more
    assert res["telemetry"]["live_subscriber"]["telemetry_frames"] > TELEMETRY_HZ * SMOKE_SOAK_S / 3
