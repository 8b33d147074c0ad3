"""``rtforce gateway``: the controller as a service on the configured CAN bus (docs/deployment.md).

    rtforce gateway --config FILE [--check] [--allow-unsafe] [--dbc PATH]

Exit codes: 0 stopped by SIGTERM/SIGINT in the safe state (``--check``: every check passed);
1 the controller stopped on a fault, in the safe state; 2 refused to start (one line on stderr:
invalid configuration, an unsafe one without ``--allow-unsafe`` (a protection off, a limit
beyond the drive's rating: :mod:`rtforce.gateway.unsafe`), missing or down bus, wrong bit rate,
uncertified gains or gains certified for another configuration, outputs not writable, real time
refused under ``require_rt``).
"""

from __future__ import annotations

import argparse

from rtforce.cli.common import config_from_args
from rtforce.core.errors import UsageError

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "gateway",
        help="run the controller as a service on a CAN bus (with certified gains)",
        description="The controller (and, with [gateway] supervisor, the supervisor) as a long-running "
        "service on the [gateway] bus: start-up checks, heartbeat, rotating bus log, status file, "
        "safe state on SIGTERM. Exit 0 stopped, 1 fault (safe state), 2 refused to start.",
    )
    parser.add_argument("--config", metavar="FILE", required=True, help="TOML configuration with [gateway]")
    parser.add_argument("--check", action="store_true", help="run the start-up checks only, then exit")
    parser.add_argument(
        "--allow-unsafe",
        action="store_true",
        help="run a configuration with a protection off or a limit beyond the drive's rating "
        "(listed in the status file as 'unsafe') instead of refusing it",
    )
    parser.add_argument("--dbc", metavar="PATH", help="frame definitions (default: bus/rtforce.dbc)")
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from bus.errors import BusError
    from rtforce.gateway.service import Gateway

    config = config_from_args(args)
    if args.dbc:
        from bus.codec import FrameCodec

        try:
            FrameCodec(args.dbc)
        except BusError as err:
            raise UsageError(f"--dbc: {err}") from err
    gateway = Gateway(config, args.config, dbc=args.dbc, allow_unsafe=args.allow_unsafe)
    if not args.check:
        return gateway.run()
    try:
        gateway.check(probe_rt=True)
    finally:
        if gateway.bus is not None:
            gateway.bus.shutdown()
    print("rtforce gateway: all start-up checks passed")
    return 0
