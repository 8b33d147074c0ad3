"""``rtforce report``: regenerate docs/reproduction.md and its figures."""

from __future__ import annotations

import argparse

from rtforce.cli.common import (
    add_config_argument,
    announce_compile,
    check_output_folder,
    config_from_args,
    progress,
)

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("report", help="regenerate the paper reproduction report")
    parser.add_argument("--out", default="docs", metavar="DIR", help="output folder (default: docs)")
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
