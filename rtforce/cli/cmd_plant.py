"""``rtforce plant``: the plant-emulator node (same as ``python -m firmware_model``)."""

from __future__ import annotations

import argparse

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    from firmware_model.cli import add_arguments, run

    parser = subparsers.add_parser("plant", help="run the plant emulator (drive firmware + physics) on a bus")
    add_arguments(parser)
    parser.set_defaults(handler=run)
