"""``beamctl daemon``: the test-rig daemon as a process (registered like ``hil.commands``).

The handler imports its machinery lazily and returns an exit status; configuration errors are raised
as ``hil.cli.CLIError`` and printed with exit status 2.
"""

from __future__ import annotations

import argparse

__all__ = ["add_subcommands"]


def _cmd_daemon(args: argparse.Namespace) -> int:
    from hil.cli import CLIError
    from hil.daemon import daemon_main
    from hil.daemon_config import DaemonConfigError
    from rt_core.artifact import ArtifactError

    try:
        return daemon_main(args)
    except (DaemonConfigError, ArtifactError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from exc


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """Register ``beamctl daemon --config rig.toml``."""
    from hil.daemon import add_daemon_arguments

    p = sub.add_parser("daemon", help="the test-rig daemon: lifecycle, JSON commands, telemetry, watchdog, recording",
                       description="Run the controller in a rig daemon (docs/daemon.md): connects to the plant at "
                                   "endpoints.data, binds the command (REP, JSON) and telemetry (PUB) sockets, and "
                                   "waits for commands. Logs JSON lines; SIGTERM/SIGINT stop it gracefully.")
    add_daemon_arguments(p)
    p.set_defaults(func=_cmd_daemon)
