"""Run a campaign on Dask: a LocalCluster by default, an existing scheduler with ``scheduler=``.

The client (this process) expands the spec, skips finished cases, scatters the assets (controller
artifacts as bytes, the base plant file's text) to every worker, submits one task per case
(:func:`hil.campaign.case.run_case`) and stores each row the moment its task ends
(:class:`hil.campaign.store.CampaignStore`). Workers hold no state the campaign needs: a worker that
dies takes no result with it; Dask runs its tasks again elsewhere, and a row is stored once, by id.
SIGINT (Ctrl-C) cancels what has not finished and keeps every stored case. Not real-time safe.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import shutil
import time
import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from hil.campaign.case import SHIPPED, run_case, shipped_path  # noqa: F401 (SHIPPED: provenance)
from hil.campaign.spec import CampaignSpec
from hil.campaign.store import CampaignStore

__all__ = ["run_campaign", "CampaignResult", "SINGLE_THREAD_BLAS", "CONNECT_TIMEOUT_S"]

#: one BLAS thread per worker process: the cases' small matrix exponentials are 15-40x slower with
#: multi-threaded BLAS on a loaded 2-core machine (hil.experiments.SINGLE_THREAD_BLAS)
SINGLE_THREAD_BLAS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: how long to wait for a scheduler given by address, s
CONNECT_TIMEOUT_S = 30.0
#: a task is tried again on another worker this many times when its worker dies (Dask's retries)
TASK_RETRIES = 2


class CampaignResult(dict):
    """The campaign's summary: ``cases``, ``done``, ``failed``, ``skipped``, ``seconds``, ``table``, ``rows``, ..."""


def _provenance(spec: CampaignSpec, controllers: dict[str, bytes], scheduler: str) -> dict[str, Any]:
    import hashlib
    from importlib.metadata import PackageNotFoundError, version

    def ver(pkg: str) -> str:
        try:
            return version(pkg)
        except PackageNotFoundError:
            return "unknown"

    return {"beamctl_version": ver("beamctl"), "created_utc": datetime.now(timezone.utc).isoformat(),
            "host": platform.node(), "python": platform.python_version(),
            "versions": {p: ver(p) for p in ("numpy", "scipy", "numba", "dask", "distributed", "h5py")},
            "scheduler": scheduler, "spec": spec.describe(),
            "controllers": {n: {"sha256": hashlib.sha256(b).hexdigest(), "bytes": len(b),
                                "path": str(shipped_path(n)) if n in SHIPPED else n}
                            for n, b in controllers.items()},
            "plant_params": str(spec.plant_params) if spec.plant_params else None,
            "plant_params_sha256": hashlib.sha256(spec.plant_params.read_bytes()).hexdigest()
            if spec.plant_params else None}


def _append_provenance(store: CampaignStore, entry: dict[str, Any]) -> None:
    """provenance.json holds one entry per run into the folder (a resumed table mixes runs)."""
    p = store.out / "provenance.json"
    runs: list[dict[str, Any]] = []
    if p.exists():
        try:
            old = json.loads(p.read_text(encoding="utf-8"))
            runs = old.get("runs", []) if isinstance(old, dict) else []
        except (OSError, ValueError):
            runs = []
    runs.append(entry)
    store.write_text("provenance.json", json.dumps({"runs": runs}, indent=1))


def _client(scheduler: str | None, workers: int | None):
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout=CONNECT_TIMEOUT_S), None, scheduler
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConnectionError(f"--scheduler {scheduler!r}: expected a reachable Dask scheduler "
                                  f"(tcp://HOST:PORT), could not connect within {CONNECT_TIMEOUT_S:g} s: {exc}") from None
    n = workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",  # closed by the caller
                           silence_logs=logging.ERROR, env=SINGLE_THREAD_BLAS)
    return Client(cluster), cluster, f"LocalCluster({n} workers)"


def run_campaign(spec: CampaignSpec, out: str | Path, *, scheduler: str | None = None, workers: int | None = None,
                 on_row: Callable[[dict[str, Any], dict[str, int]], None] | None = None,
                 on_start: Callable[[int, int], None] | None = None) -> CampaignResult:
    """Run every unfinished case of ``spec`` into the folder ``out``; returns the summary.

    Parameters
    ----------
    spec
        The campaign (:func:`hil.campaign.spec.load_spec`).
    out
        Results folder (see :mod:`hil.campaign.store`); an existing one is resumed.
    scheduler
        ``tcp://HOST:PORT`` of a running Dask scheduler; None starts a LocalCluster.
    workers
        LocalCluster worker processes (default: one per core). Ignored with ``scheduler``.
    on_row
        Called with each stored row and the counts so far (``done``, ``failed``, ``total``).
    on_start
        Called with (cases to run, cases skipped) before the first task.

    Raises
    ------
    KeyboardInterrupt
        After cancelling the unfinished tasks and writing the table of what finished.
    ConnectionError
        The scheduler address does not answer.
    """
    from distributed import as_completed

    t0 = time.monotonic()
    store = CampaignStore(out)
    cases = spec.cases()
    previous = store.finished()
    todo = [c for c in cases if previous.get(c["id"], {}).get("status") != "done"]
    skipped = len(cases) - len(todo)
    if spec.source is not None and spec.source.is_file():
        dest = store.out / "spec.toml"
        if dest.resolve() != spec.source.resolve():
            shutil.copyfile(spec.source, dest)
    assets = spec.assets()
    controllers = assets["controllers"]
    rec_dir = str((store.out / "recordings").resolve()) if spec.record else None
    rows: dict[str, dict[str, Any]] = {c["id"]: previous[c["id"]] for c in cases if c["id"] in previous}
    counts = {"done": 0, "failed": 0, "total": len(todo)}
    if on_start is not None:
        on_start(len(todo), skipped)
    client = cluster = None
    sched_name = "none (nothing to run)"
    interrupted = False
    try:
        if todo:
            client, cluster, sched_name = _client(scheduler, workers)
            _append_provenance(store, _provenance(spec, controllers, sched_name))
            # a list: the scattered key is a hash of the content, so two campaigns on one cluster keep theirs
            assets_f = client.scatter([assets], broadcast=True)[0]
            token = uuid.uuid4().hex[:8]
            futures = {client.submit(run_case, c, assets_f, rec_dir, key=f"beamctl-case-{c['id']}-{token}",
                                     pure=False, retries=TASK_RETRIES): c for c in todo}
            try:
                for fut in as_completed(futures):
                    c = futures[fut]
                    try:
                        row = fut.result()
                    except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker after the retries
                        row = {"id": c["id"], "index": c["index"], **c["params"], "seed": c["seed"],
                               "status": "failed", "error": f"{type(exc).__name__}: {exc}"}
                    rows[row["id"]] = row
                    store.write_case(row)
                    counts["done" if row["status"] == "done" else "failed"] += 1
                    if on_row is not None:
                        on_row(row, counts)
            except KeyboardInterrupt:
                interrupted = True
                client.cancel(list(futures))
                raise
    finally:
        # the table first (a second Ctrl-C during the shutdown below must not cost it), from what is stored
        stored = store.finished()
        current = [stored[c["id"]] for c in cases if c["id"] in stored]
        table = store.write_table(current, list(spec.grid) + sorted(spec.distributions))
        marker = store.out / "interrupted.json"
        if interrupted:
            store.write_text("interrupted.json", json.dumps({"at_utc": datetime.now(timezone.utc).isoformat(),
                                                             "stored": len(current), "cases": len(cases)}))
        elif marker.exists():
            marker.unlink()
        for closable in (client, cluster):
            if closable is not None:
                try:
                    closable.close(timeout=10)
                except BaseException:  # noqa: BLE001 - shutting down; a second Ctrl-C here loses nothing
                    pass
    res = CampaignResult(cases=len(cases), done=sum(1 for r in current if r.get("status") == "done"),
                         failed=sum(1 for r in current if r.get("status") != "done"), skipped=skipped,
                         ran=len(todo), seconds=time.monotonic() - t0, table=str(table), out=str(store.out),
                         scheduler=sched_name, rows=current)
    return res
