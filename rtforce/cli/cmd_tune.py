"""``rtforce tune --offline``: the paper's PSO against the offline simulator."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from rtforce.cli.common import (
    add_config_argument,
    announce_compile,
    check_plot_file,
    collection_paused,
    config_from_args,
    progress,
)
from rtforce.core.config import Config
from rtforce.core.errors import UsageError
from rtforce.core.node_io import check_output_file, write_json

if TYPE_CHECKING:
    from rtforce.tune import Certify, Screen

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("tune", help="tune (M, K, B) with PSO")
    parser.add_argument("--offline", action="store_true", help="tune against the offline simulator")
    parser.add_argument("--seed", type=int, help="random seed (default: [pso] seed)")
    add_config_argument(parser)
    parser.add_argument(
        "--no-gate", action="store_true", help="do not screen particles with the stability gate"
    )
    parser.add_argument("--json", metavar="OUT", help="write the result as JSON ('-' = stdout)")
    parser.add_argument("--plot", metavar="OUT.png", help="write the convergence plot")
    parser.set_defaults(handler=_run, exits_without_teardown=True)


def _progress(iteration: int, iterations: int, best: float) -> None:
    line = f"iteration {iteration:3d}/{iterations}  best fitness {best:.6g}"
    if not sys.stderr.isatty():  # a log: one line per iteration
        print(line, file=sys.stderr)
        return
    print(f"\r{line}", end="", file=sys.stderr)  # a terminal: one line, rewritten
    if iteration == iterations:
        print(file=sys.stderr)


def _run(args: argparse.Namespace) -> int:
    if not args.offline:
        raise UsageError("only --offline tuning runs here; online tuning is `rtforce hil --tune`")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    check_output_file(args.json, "--json")
    check_plot_file(args.plot)
    config = config_from_args(args)
    with collection_paused():  # the start: imports (cvxpy's the largest)
        screen, certify = (None, None) if args.no_gate else _swarm_gate(config)
        announce_compile("tune")
        from rtforce.system import build_system
        from rtforce.tune import score_repeated, tune_offline

        system = build_system(config)
    result = tune_offline(system, seed=args.seed, screen=screen, certify=certify, progress=_progress)
    score_repeated(system, result, certify)
    payload = result.to_json()
    if args.json:
        write_json(args.json, payload)
    if args.json != "-":
        best = payload["best"]
        print(
            f"best M={best['mass']:.6g} K={best['spring']:.6g} B={best['damper']:.6g}  "
            f"fitness {payload['best_fitness']:.6g}  ({payload['evaluations']} evaluations, "
            f"{payload['rejected']} rejected by the gate, {payload['wall_s']:.2f} s)"
        )
        print(f"  {payload['fitness_note']} ([pso] evaluation = {payload['evaluation']})")
        if certify is not None:
            print(f"  {_certificate_line(result)}")
        for line in _repeated_lines(payload):
            print(f"  {line}")
    if args.plot:
        from rtforce.plots import plot_convergence

        try:
            plot_convergence(result.history, args.plot)
        except OSError as err:
            raise UsageError(f"--plot: cannot write {args.plot}: {err.strerror}") from None
    return 0 if certify is None or result.certificate is not None else 1


def _certificate_line(result) -> str:
    if result.certificate is None:
        return "NOT CERTIFIED: no evaluated gains got a certificate (exit 1)"
    where = "the swarm's best" if result.certified_rank == 0 else f"runner-up {result.certified_rank}"
    gamma, reason = result.certificate["gamma"], result.certificate["reason"]
    return f"certified ({where}): ||S||inf <= {gamma:.4f}, {reason}; certificate {result.certificate_source}"


def _repeated_lines(payload: dict) -> list[str]:
    """What a loop running the tuned gains scores, one line each for ``best`` and ``best_repeated``."""
    lines = [
        f"repeated fitness {payload['repeated_fitness']:.6g}: these gains run window after window of "
        "their own, as a loop runs fixed gains (best_fitness scores them after another particle's window)"
    ]
    best = payload["best_repeated"]
    if best is None:
        return [*lines, "best repeated: none of the swarm's best particles was certified"]
    certified = "" if best["certificate"] is None else ", certified"
    return [
        *lines,
        f"best repeated M={best['mass']:.6g} K={best['spring']:.6g} B={best['damper']:.6g}  fitness "
        f"{best['repeated_fitness']:.6g}: the best of the swarm's best distinct particles run that way"
        f"{certified}, the fitness a loop running them reproduces",
    ]


def _swarm_gate(config: Config) -> tuple[Screen, Certify]:
    """The vectorised swarm screen now; the certificate (cvxpy) only for the gains returned."""
    progress(
        "tune",
        "stability gate: the swarm screened at once, the result certified "
        "(cvxpy, or a stored certificate re-checked)",
    )
    from rtforce.stability.screen import make_swarm_gate

    return make_swarm_gate(config)
