"""The ``beamctl`` command: one entry point, one subcommand per job.

Each subcommand imports its machinery lazily, so ``beamctl --help`` and the runtime
subcommands start without loading cvxpy or scipy.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Callable, Sequence

__all__ = ["main", "build_parser"]


class CLIError(Exception):
    """A user-facing error: printed as ``beamctl <cmd>: error: ...`` with exit status 2."""


def _parse_loads(text: str) -> list[float]:
    try:
        loads = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated loads in N, e.g. 337,2500,3000; got {text!r}")
    if not loads or any(not (F >= 0.0 and F < 1e7) for F in loads):
        raise argparse.ArgumentTypeError(f"expected loads in N in [0, 1e7), got {text!r}")
    return loads


def _print_json(obj: Any) -> None:
    json.dump(obj, sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


# --------------------------------------------------------------------------- model
def _add_model(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model", help="build the beam-column model; critical loads, resonances, Fig. 5",
                       description="Build the FE -> modal -> electrical -> LPV plant chain of the paper "
                                   "(section 3) and report critical loads and first resonance frequencies.")
    p.add_argument("--params", metavar="FILE.toml", help="parameter file (default: the paper's values)")
    p.add_argument("--loads", type=_parse_loads, default=[337.0, 2500.0, 3000.0], metavar="F1,F2,...",
                   help="axial loads in N for the resonance table (default 337,2500,3000)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--plot", metavar="DIR", help="write Fig. 5a and 5b as PNG into DIR")
    p.set_defaults(func=_cmd_model)


def _cmd_model(args: argparse.Namespace) -> int:
    from synthesis.model.report import PAPER_VALUES, model_report, write_model_figures
    from synthesis.params import load_params

    params = load_params(args.params).model
    report = model_report(params, args.loads)
    if args.plot:
        report["figures"] = [str(p) for p in write_model_figures(params, args.plot, args.loads)]
    if args.json:
        _print_json(report)
        return 0
    from rich.console import Console
    from rich.table import Table

    con = Console()
    t = Table(title="beam-column model")
    t.add_column("quantity")
    t.add_column("modal model", justify="right")
    t.add_column("full FE", justify="right")
    t.add_column("paper", justify="right")
    cl = report["critical_load_N"]
    t.add_row("critical load F_x,cr (N)", f"{cl['modal']:.0f}", f"{cl['fe']:.0f}",
              f"{PAPER_VALUES['critical_load_N']:.0f}")
    for row in report["first_resonance_hz"]:
        fmt = lambda v: "buckled" if v is None else f"{v:.1f}"  # noqa: E731
        t.add_row(f"first resonance at {row['load_N']:.0f} N (Hz)", fmt(row["modal"]), fmt(row["fe"]),
                  "" if row["paper"] is None else f"{row['paper']:.0f}")
    con.print(t)
    con.print(f"plant order (2 channels): {report['plant_order']}   FE DOFs: {report['fe_dofs']}")
    for fig in report.get("figures", []):
        con.print(f"wrote {fig}")
    return 0


# --------------------------------------------------------------------------- parser
_SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [_add_model]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``beamctl`` with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="beamctl",
        description="Gain-scheduled H-infinity buckling control of an axially loaded beam-column: "
                    "model, synthesis, real-time runtime and HIL emulation.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``beamctl``; returns the exit status (0 ok, 1 a check failed, 2 bad input)."""
    from synthesis.params import ParameterError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ParameterError, CLIError) as exc:
        print(f"beamctl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"beamctl {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
