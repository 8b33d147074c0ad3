"""``rtforce report``: the paper reproduction (reproduction.md and its figures) into a folder.

The folder is the user's (default ``./report``); ``--out docs`` regenerates the repository's
docs/reproduction.md.
"""

from __future__ import annotations

import argparse

from rtforce.cli.common import add_config_argument, announce_compile, config_from_args, progress
from rtforce.core.node_io import check_output_folder

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("report", help="write the paper reproduction report into a folder")
    parser.add_argument(
        "--out",
        default="report",
        metavar="DIR",
        help="folder for reproduction.md and figures/ (default: ./report; --out docs regenerates docs/)",
    )
    add_config_argument(parser)
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    check_output_folder(args.out, "--out")
    check_output_folder(f"{args.out}/figures", "--out")
    announce_compile("report")
    from rtforce.report import write_reproduction

    path = write_reproduction(args.out, config, progress=lambda step: progress("report", step))
    print(f"wrote {path}")
    return 0
