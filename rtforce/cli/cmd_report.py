"""``rtforce report``: regenerate docs/reproduction.md and its figures."""

from __future__ import annotations

import argparse

from rtforce.cli.common import add_config_argument, config_from_args
from rtforce.core.node_io import check_output_folder

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("report", help="regenerate the paper reproduction report")
    parser.add_argument("--out", default="docs", metavar="DIR", help="output folder (default: docs)")
    add_config_argument(parser)
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from rtforce.report import write_reproduction

    config = config_from_args(args)
    check_output_folder(args.out, "--out")
    check_output_folder(f"{args.out}/figures", "--out")
    path = write_reproduction(args.out, config)
    print(f"wrote {path}")
    return 0
