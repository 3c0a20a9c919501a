"""``beamctl campaign SPEC.toml [--out DIR] [--scheduler ADDRESS] [--workers N] [--json]``."""

from __future__ import annotations

import argparse
import json
import time
from datetime import datetime
from pathlib import Path
from typing import Any

__all__ = ["add_subcommand"]


def add_subcommand(sub: argparse._SubParsersAction) -> None:
    """Register ``beamctl campaign``."""
    p = sub.add_parser("campaign", help="parameter sweeps and Monte-Carlo studies of the experiments on Dask",
                       description="Expand a campaign spec (TOML, docs/campaigns.md) into co-simulated runs of the "
                                   "paper's experiments, run them on a Dask LocalCluster (one worker per core) or an "
                                   "existing scheduler, store each case as it ends (a rerun skips finished cases), "
                                   "and write table.csv, summary.json and figures.")
    p.add_argument("spec", type=Path, metavar="SPEC.toml", help="the campaign spec (examples/campaigns/*.toml)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="results folder (default ./beamctl-campaigns/<name>); an existing one is resumed")
    p.add_argument("--scheduler", metavar="ADDRESS", help="tcp://HOST:PORT of a running Dask scheduler "
                                                          "(default: a LocalCluster on this machine)")
    p.add_argument("--workers", type=int, metavar="N", help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--json", action="store_true", help="print one JSON object (cases, done, failed, skipped, "
                                                       "seconds, table, rows, summary)")
    p.set_defaults(func=_cmd_campaign)


def _label(row: dict[str, Any], axes: list[str]) -> str:
    return ", ".join(f"{a}={row.get(a)}" for a in axes)


def _cmd_campaign(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from hil.campaign.report import summarise, write_figures
    from hil.campaign.runner import run_campaign
    from hil.campaign.spec import load_spec
    from hil.cli import CLIError

    if args.workers is not None and args.workers < 1:
        raise CLIError(f"--workers: expected an integer >= 1, got {args.workers}")
    spec = load_spec(args.spec)
    out = args.out or Path("beamctl-campaigns") / spec.name
    con = Console(stderr=True)
    prog = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("failed {task.fields[failed]}"), TimeElapsedColumn(), TextColumn("ETA"),
                    TimeRemainingColumn(), TextColumn("{task.fields[last]}"), console=con)
    task = {"id": None}
    axes = list(spec.grid)

    def on_start(n: int, skipped: int) -> None:
        con.print(f"campaign {spec.name!r}: {n + skipped} cases, {skipped} finished before (skipped), {n} to run "
                  f"-> {out}")
        prog.start()
        task["id"] = prog.add_task(spec.name, total=n, failed=0, last="")

    def on_row(row: dict[str, Any], counts: dict[str, int]) -> None:
        last = f"{row['id']} {row['status']}" + (f" ({_label(row, axes)})" if axes else "")
        prog.update(task["id"], completed=counts["done"] + counts["failed"], failed=counts["failed"], last=last)

    t0 = time.monotonic()
    try:
        res = run_campaign(spec, out, scheduler=args.scheduler, workers=args.workers, on_row=on_row, on_start=on_start)
    except ConnectionError as exc:
        raise CLIError(str(exc)) from None
    finally:
        prog.stop()
    summary = summarise(spec, res["rows"])
    figs = write_figures(spec, res["rows"], summary, Path(res["out"]) / "figures")
    result = {k: v for k, v in res.items() if k != "rows"}
    result.update({"name": spec.name, "summary": summary, "figures": [str(p) for p in figs],
                   "wall_s": time.monotonic() - t0, "finished_utc": datetime.now().astimezone().isoformat()})
    from hil.campaign.store import CampaignStore, _clean

    CampaignStore(res["out"]).write_text("summary.json", json.dumps(_clean(result), indent=1, default=str))
    if args.json:
        from synthesis.commands import print_json

        print_json(_clean({**result, "rows": [{k: v for k, v in r.items() if k != "traceback"} for r in res["rows"]]}))
    else:
        _print(con, spec, res, summary, figs)
    return 0


def _fmt(v: Any) -> str:
    if isinstance(v, dict):
        return " / ".join(f"{x:.4g}" for x in v.values())
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


def _print(con, spec, res: dict[str, Any], summary: dict[str, Any], figs: list[Path]) -> None:
    from rich.console import Console
    from rich.table import Table

    out = Console()
    t = Table(title=f"campaign {spec.name}: {summary['metric_label']}"
                    + (" (p5 / p50 / p95)" if spec.monte_carlo_n else ""))
    axes = list(spec.grid)
    for a in axes:
        t.add_column(a)
    t.add_column("cases", justify="right")
    t.add_column("stable", justify="right")
    t.add_column(summary["metric"], justify="right")
    extra = "table2_after_mm" if spec.experiment == "step" and spec.monte_carlo_n else "V_p_peak_V"
    t.add_column(extra, justify="right")
    for g in summary["groups"]:
        t.add_row(*[Path(str(g[a])).stem if a == "controller" else _fmt(g[a]) for a in axes], str(g["cases"]),
                  f"{100 * g['stable_fraction']:.0f} %", _fmt(g.get(summary["metric"])), _fmt(g.get(extra)))
    out.print(t)
    cr = summary.get("crossing")
    if cr is not None:
        out.print(f"{cr['meaning']}: " + ("never in the range" if cr["value"] is None else f"{cr['value']:.1f}"))
    failed = [r for r in res["rows"] if r.get("status") != "done"]
    for r in failed[:5]:
        out.print(f"[red]failed[/red] {r['id']}: {r.get('error')}")
    out.print(f"{res['cases']} cases: {res['done']} done, {res['failed']} failed, {res['skipped']} skipped; "
              f"{res['seconds']:.0f} s on {res['scheduler']}; table {res['table']}"
              + (f"; figures {', '.join(str(p) for p in figs)}" if figs else ""))
