"""Campaigns: spec validation, expansion, and runs on real Dask schedulers and workers (loopback only)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.campaign.spec import CampaignError, load_spec, parse_spec

#: a short step (0.6 s: the "before" window of Table 2 is in, the rest is not) keeps each case ~0.3 s
SHORT = {"experiment": "step", "duration_s": 0.6}
#: columns that differ between runs of the same case for reasons other than the case (timings, process)
VOLATILE = {"wall_s", "worker_pid", "realtime_factor"}
#: how long a test waits for a Dask scheduler or worker process to come up, s
START_TIMEOUT_S = 60.0


def _spec(tmp_path: Path, text: str, name: str = "c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return load_spec(p)


def _toml(grid: str = "", base: str = 'experiment = "step"\nduration_s = 0.6\n', extra: str = "") -> str:
    return f"[campaign]\nname = \"t\"\n{extra}\n[base]\n{base}\n[grid]\n{grid}\n"


# ------------------------------------------------------------------------------------------- validation

@pytest.mark.parametrize("text, match", [
    (_toml('"plant.bogus" = [1.0]\n'), r"grid.\"plant.bogus\": unknown parameter 'plant.bogus'; accepted: .*plant.k_r_e"),
    (_toml('"plant.zeta_3" = []\n'), r"grid.\"plant.zeta_3\": expected at least one value, got an empty axis"),
    (_toml('"plant.zeta_3" = [0.01, 2.0]\n'), r"grid.\"plant.zeta_3\"\[1\]: parameter 'plant.zeta_3' expects a finite "
                                               r"number in \(0.0, 1.0\].*got 2.0"),
    (_toml('"plant.delay_samples" = [1.5, 12.0]\n'), r"'plant.delay_samples' expects .*got 12.0"),
    (_toml('stack_limit_V = { start = 60, stop = 50, step = 5 }\n'), r"step: expected a step that goes from start"),
    (_toml('controller = ["default", "nope.npz"]\n'), r"grid.\"controller\"\[1\]: file '.*nope.npz' does not exist"),
    (_toml('"pade_order" = [1]\n'), r"unknown parameter 'pade_order'"),
    (_toml('"plant.pade_order" = [1]\n'), r"unknown parameter 'plant.pade_order'"),  # the emulator does not apply it
    (_toml("", base='experiment = "walk"\n'), r"base.experiment: expected one of ramp, step, constant or a CSV"),
    (_toml("", base='experiment = "constant"\n'), r"constant-load campaign needs a duration"),
    (_toml("", extra="bogus = 1\n"), r"unknown key\(s\) 'campaign.bogus'; accepted in \[campaign\]"),
    ("[campaign]\n[mc]\nn = 3\n", r"unknown key\(s\) 'mc'"),
    (_toml("") + '[monte_carlo]\nn = 5\n[monte_carlo.parameters]\n"plant.Theta" = { dist = "gauss", mean = 1 }\n',
     r"plant.Theta\".dist: expected one of normal, uniform, lognormal, loguniform, got 'gauss'"),
    (_toml("") + '[monte_carlo]\nn = 5\n[monte_carlo.parameters]\n"plant.Theta" = { dist = "uniform", low = 2, '
                 'high = 1 }\n', r"expected low < high, got low = 2.0, high = 1.0"),
    (_toml("") + '[monte_carlo]\nn = 5\n[monte_carlo.parameters]\n"plant.Theta" = { dist = "normal", mean = 1 }\n',
     r"normal needs mean, std; missing std"),
    (_toml("") + '[monte_carlo]\nn = 0\n[monte_carlo.parameters]\n"plant.Theta" = { dist = "normal", mean = 1, '
                 'std = 1 }\n', r"monte_carlo.n: expected an integer in \[1, "),
    (_toml('"plant.n_modes" = [4, 200]\n'), r"plant.n_modes = 200 exceeds the 36 modes of a plane"),
    (_toml('"plant.f_s" = [4000.0]\n'), r"controller 'default' runs at Ts = 0.0002 s, the plant samples at 1/f_s = 0.00025 s"),
    (_toml('"plant.seed" = [1, 2]\n', extra='noise_seeds = "per_case"\n'), r"plant.seed: per-case noise seeds replace it"),
    (_toml("").replace('name = "t"', 'name = "lab/run 1"'), r"campaign.name: expected letters, digits.*got 'lab/run 1'"),
    (_toml("", base='experiment = "step"\nplant_params = 5\n'), r"base.plant_params: expected a path"),
    (_toml("", base='experiment = "step"\nduration_s = 1e5\n'), r"base.duration_s: expected a finite number in \[0.001, 1000\]"),
    (_toml('stack_limit_V = [60.0]\n') + '[monte_carlo]\nn = 2\n[monte_carlo.parameters]\n'
     '"plant.V_p_limit_V" = { dist = "uniform", low = 80, high = 90 }\n', r"stack_limit_V sets u_limit_V and plant.V_p_limit_V"),
    (_toml("") + '[monte_carlo]\nn = 2\n[monte_carlo.parameters]\n"plant.n_modes" = { dist = "uniform", low = 3, '
                 'high = 6 }\n', r"'plant.n_modes' is an integer parameter"),
    (_toml("") + '[monte_carlo]\n[monte_carlo.parameters]\n"plant.Theta" = { dist = "uniform", low = 1, high = 2 }\n',
     r"monte_carlo.n: expected the number of samples.*got nothing"),
    (_toml("") + '[monte_carlo]\nn = 2\n[monte_carlo.parameters]\n"plant.Theta" = { dist = "uniform", low = -1e308, '
                 'high = 1e308 }\n', r"low: expected a finite number in \[-1e\+12, 1e\+12\]"),
    # a normal wide enough to draw negative damping ratios: refused before anything runs, naming the case
    (_toml("") + '[monte_carlo]\nn = 50\n[monte_carlo.parameters]\n"plant.zeta_1" = { dist = "normal", mean = 1.0, '
                 'std = 2.0, relative = true }\n',
     r"monte_carlo.parameters.\"plant.zeta_1\" \(case \d+, drawn value\): parameter 'plant.zeta_1' expects"),
])
def test_bad_specs_are_refused_naming_the_key(tmp_path, text, match):
    with pytest.raises(CampaignError, match=match):
        _spec(tmp_path, text)


def test_beamctl_campaign_exits_2_with_one_line_on_a_bad_spec(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(_toml('"plant.zeta_3" = []\n'))
    r = subprocess.run([sys.executable, "-m", "hil.cli", "campaign", str(p)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "empty axis" in r.stderr and "Traceback" not in r.stderr


def test_expansion_is_the_product_with_recorded_seeds_and_stable_ids(tmp_path):
    text = _toml('stack_limit_V = [60.0, 75.0]\ncontroller = ["default", "quadratic"]\n') + (
        '[monte_carlo]\nn = 3\n[monte_carlo.parameters]\n'
        '"plant.k_r_e" = { dist = "uniform", low = 0.9, high = 1.1, relative = true }\n')
    spec = _spec(tmp_path, text)
    cases = spec.cases()
    assert len(cases) == 2 * 2 * 3
    assert cases == _spec(tmp_path, text, "again.toml").cases()  # deterministic from the master seed
    assert len({c["id"] for c in cases}) == len(cases) and len({c["seed"] for c in cases}) == len(cases)
    base_k = 499.4e3
    for c in cases:
        f = c["mc_factors"]["plant.k_r_e"]
        assert 0.9 <= f <= 1.1 and c["params"]["plant.k_r_e"] == pytest.approx(f * base_k)
    other = _spec(tmp_path, text.replace('name = "t"', 'name = "t"\nseed = 5'), "seed5.toml").cases()
    assert [c["params"] for c in other] != [c["params"] for c in cases]


def test_a_bad_csv_profile_is_refused_when_the_spec_is_read(tmp_path):
    (tmp_path / "p.csv").write_text("t_s,F_x_N\n0,337\n1,1000\n0.5,2\n")
    with pytest.raises(CampaignError, match=r"base.experiment: .*line 4: expected t > 1.0 s"):
        _spec(tmp_path, _toml("", base='experiment = "p.csv"\n'))


def test_unquoted_dotted_names_are_the_quoted_ones(tmp_path):
    a = _spec(tmp_path, _toml('plant.zeta_3 = [0.005, 0.01]\n'), "a.toml")
    b = _spec(tmp_path, _toml('"plant.zeta_3" = [0.005, 0.01]\n'), "b.toml")
    assert a.grid == b.grid == {"plant.zeta_3": [0.005, 0.01]}


def test_ids_and_draws_do_not_depend_on_the_position_of_a_case(tmp_path):
    mc = ('[monte_carlo]\nn = {n}\n[monte_carlo.parameters]\n'
          '"plant.Theta" = {{ dist = "uniform", low = 0.9, high = 1.1, relative = true }}\n'
          '"plant.zeta_1" = {{ dist = "loguniform", low = 0.5, high = 2.0, relative = true }}\n')
    small = _spec(tmp_path, _toml("stack_limit_V = [60.0, 70.0]\n") + mc.format(n=3), "s.toml").cases()
    more = _spec(tmp_path, _toml("stack_limit_V = [55.0, 60.0, 70.0]\n") + mc.format(n=5), "m.toml").cases()
    by_id = {c["id"]: c for c in more}
    for c in small:  # a grid value added in front and n raised: every case of the smaller spec is still there
        assert c["id"] in by_id and by_id[c["id"]]["params"] == c["params"] and by_id[c["id"]]["seed"] == c["seed"]
    # the plant file's content is part of a case's identity: a changed file is a new case
    (tmp_path / "plant.toml").write_text("[plant]\nnoise_y_V = 0.001\n")
    one = _spec(tmp_path, _toml("", base='experiment = "step"\nplant_params = "plant.toml"\n'), "p1.toml").cases()
    (tmp_path / "plant.toml").write_text("[plant]\nnoise_y_V = 0.05\n")
    two = _spec(tmp_path, _toml("", base='experiment = "step"\nplant_params = "plant.toml"\n'), "p2.toml").cases()
    assert one[0]["id"] != two[0]["id"]


def test_shipped_example_specs_parse():
    root = Path(__file__).parents[1] / "examples" / "campaigns"
    stack = load_spec(root / "stack_limit.toml")
    assert stack.grid["stack_limit_V"] == [60.0 + 5 * i for i in range(11)] and stack.experiment == "ramp"
    rob = load_spec(root / "robustness.toml")
    assert len(rob.cases()) == 400 and rob.grid["controller"] == ["default", "quadratic"]


def test_one_case_in_process_gives_the_run_summary_metrics(tmp_path):
    from hil.campaign.case import run_case

    spec = parse_spec({"campaign": {"name": "one"}, "base": {"experiment": "step"},
                       "grid": {"plant.delay_samples": [2.0]}})
    case = spec.cases()[0]
    row = run_case(case, spec.assets())
    assert row["status"] == "done", row.get("traceback")
    from hil.profiles import STEP_SETTLE_S

    # the settle with the loop closed, then the paper's 2.5 s
    assert row["rows"] == round((STEP_SETTLE_S + 2.5) * 5000) and len(row["table2"]) == 3
    assert row["stable"] in (True, False)
    assert abs(row["effective_delay_samples"] - 2.0) <= 0.5 / 8 and row["spectral_radius"] > 0
    assert row["V_p_peak_V"] > 0 and row["misses"] == 0


# ------------------------------------------------------------------------------------------ on Dask

def _comparable(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in VOLATILE} for r in sorted(rows, key=lambda r: r["index"])]


def _start(cmd: list[str], env=None) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OPENBLAS_NUM_THREADS": "1", **(env or {})}, start_new_session=True)


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    """A real `dask scheduler` and two `dask worker` processes (with nannies) on loopback."""
    tmp_path = tmp_path_factory.mktemp("dask")
    sf = tmp_path / "scheduler.json"
    dask = str(Path(sys.executable).with_name("dask"))
    procs = [_start([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                     "--scheduler-file", str(sf)])]
    t_end = time.monotonic() + START_TIMEOUT_S
    while not sf.exists():
        assert time.monotonic() < t_end, "dask scheduler did not start"
        time.sleep(0.2)
    time.sleep(0.3)
    address = json.loads(sf.read_text())["address"]
    for i in range(2):
        procs.append(_start([dask, "worker", "--scheduler-file", str(sf), "--nthreads", "1", "--no-dashboard",
                             "--name", f"w{i}", "--local-directory", str(tmp_path / f"w{i}")]))
    from distributed import Client

    with Client(address, timeout=START_TIMEOUT_S) as c:
        c.wait_for_workers(2, timeout=START_TIMEOUT_S)
    yield address
    for p in reversed(procs):
        try:
            os.killpg(p.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    for p in procs:
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)


def _small(tmp_path: Path, n_grid: int = 4):
    limits = ", ".join(str(60.0 + 10 * i) for i in range(n_grid))
    return _spec(tmp_path, _toml(f"stack_limit_V = [{limits}]\n", extra="noise_seeds = \"per_case\"\n"), "small.toml")


@pytest.mark.slow
def test_separate_scheduler_gives_the_localcluster_table_failed_cases_are_kept_and_a_rerun_skips(tmp_path, dask_cluster):
    from hil.campaign.runner import run_campaign

    # a modal basis at 4000 N is above the FE critical load (3831 N): the truth model refuses it in the worker
    spec = _spec(tmp_path, _toml('stack_limit_V = [60.0, 80.0]\n"plant.F_x_m" = [2500.0, 4000.0]\n',
                                 extra='noise_seeds = "per_case"\n'), "small.toml")
    remote = run_campaign(spec, tmp_path / "remote", scheduler=dask_cluster)
    local = run_campaign(spec, tmp_path / "local", workers=2)
    assert remote["done"] == local["done"] == 2 and remote["failed"] == local["failed"] == 2
    assert _comparable(remote["rows"]) == _comparable(local["rows"])
    assert remote["scheduler"] == dask_cluster and local["scheduler"].startswith("LocalCluster")
    failed = [r for r in remote["rows"] if r["status"] == "failed"]
    assert {r["plant.F_x_m"] for r in failed} == {4000.0} and all("F_x_m" in r["error"] for r in failed)
    # the table is one line of pandas away (CSV), the same rows
    import csv

    with open(remote["table"], newline="") as f:
        table = list(csv.DictReader(f))
    assert [r["id"] for r in table] == [r["id"] for r in remote["rows"]]
    # a rerun skips the finished cases and runs the failed ones again
    again = run_campaign(spec, tmp_path / "remote", scheduler=dask_cluster)
    assert again["skipped"] == 2 and again["ran"] == 2 and again["failed"] == 2
    assert _comparable([r for r in again["rows"] if r["status"] == "done"]) == \
        _comparable([r for r in remote["rows"] if r["status"] == "done"])


@pytest.mark.slow
def test_a_worker_killed_mid_campaign_loses_no_case_and_duplicates_none(tmp_path, dask_cluster):
    from distributed import Client

    from hil.campaign.runner import run_campaign

    spec = _small(tmp_path, n_grid=8)
    with Client(dask_cluster) as c:
        pids = list(c.run(os.getpid).values())
    killed: list[int] = []

    def on_row(row, counts):
        if not killed:  # the first case is back: kill one worker process (its nanny starts a new one)
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])

    res = run_campaign(spec, tmp_path / "out", scheduler=dask_cluster, on_row=on_row)
    assert killed
    files = sorted((tmp_path / "out" / "cases").glob("*.json"))
    ids = [json.loads(p.read_text())["id"] for p in files]
    assert len(ids) == len(set(ids)) == 8 == res["done"]
    assert {r["id"] for r in res["rows"]} == {c["id"] for c in spec.cases()}


@pytest.mark.slow
def test_sigint_keeps_every_finished_case_and_the_rerun_prints_the_json(tmp_path, dask_cluster, capsys):
    # a CSV profile (0.4 s), a recording per case: what an interrupted campaign must not lose
    (tmp_path / "p.csv").write_text("t_s,F_x_N\n0,1500\n0.2,1800\n0.4,1800\n")
    spec_path = tmp_path / "long.toml"
    limits = ", ".join(str(60.0 + i) for i in range(16))
    spec_path.write_text(f'[campaign]\nname = "long"\nrecord = true\n[base]\nexperiment = "p.csv"\n'
                         f'[grid]\nstack_limit_V = [{limits}]\n')
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "hil.cli", "campaign", str(spec_path), "--out", str(out), "--workers", "1"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t_end = time.monotonic() + 180
    while len(list((out / "cases").glob("*.json"))) < 2:
        assert p.poll() is None and time.monotonic() < t_end, p.stderr.read() if p.poll() is not None else "timeout"
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    stored = {json.loads(f.read_text())["id"] for f in (out / "cases").glob("*.json")}
    assert 2 <= len(stored) < 16
    import csv

    with open(out / "table.csv", newline="") as f:
        assert {r["id"] for r in csv.DictReader(f)} == stored  # the table holds what finished
    # the rerun skips what is stored and runs the rest; its --json is the documented object. It runs in this
    # process (hil.cli.main, as the console script does) on the module's scheduler and workers, which are up
    # already: the interrupted run above is the console one, with a LocalCluster of its own
    from hil.cli import main as beamctl

    rc = beamctl(["campaign", str(spec_path), "--out", str(out), "--scheduler", dask_cluster, "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err[-3000:]
    res = json.loads(captured.out)
    for key in ("cases", "done", "failed", "skipped", "seconds", "table", "rows", "summary", "figures"):
        assert key in res, key
    assert (res["cases"], res["done"], res["failed"], res["skipped"]) == (16, 16, 0, len(stored))
    for row in res["rows"]:
        assert {"stack_limit_V", "stable", "status", "q_max_mm", "V_p_peak_V", "spectral_radius"} <= set(row)
        assert row["rows"] == 2000 and Path(row["recording"]).is_file()  # 0.4 s of the CSV profile, recorded
    assert [Path(f).suffix for f in res["figures"]] == [".png"] and Path(res["figures"][0]).stat().st_size > 0
    assert (out / "summary.json").is_file() and not (out / "interrupted.json").exists()
