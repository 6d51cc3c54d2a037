"""The ``dgn-routing`` command line, one module per command group: :mod:`.simulation`,
:mod:`.learning`, :mod:`.network` (shared options in :mod:`.options`).

Bad input (a missing or malformed topology, a disconnected graph without
``--largest-component``, a non-positive count, an unknown policy, generator or config
key) ends with one line ``dgn-routing: error: ...`` and exit status 2, no traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from ..core.config import ConfigError
from ..core.kernels import ENGINE_VARIABLE, ENGINES
from ..core.topology import TopologyError
from . import learning, network, simulation
from .options import Parser, UsageError

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="dgn-routing", description="Decentralized packet routing with DGN.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for group in (simulation, learning, network):
        group.add_commands(sub)
    for name, command in sub.choices.items():
        if name not in ("build-interfaces", "keygen", "swap", "fault", "topology"):
            command.add_argument("--engine", choices=ENGINES,
                                 help="simulator engine: compiled (Numba kernels, the default) or numpy (the "
                                 "readable array code); the same results. Processes this starts follow it")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if getattr(args, "engine", None):
            os.environ[ENGINE_VARIABLE] = args.engine  # read by every simulator, here and in child processes
        return args.func(args)
    except UsageError as exc:
        print(f"dgn-routing: error: {str(exc).removeprefix('dgn-routing: ')}", file=sys.stderr)
    except (TopologyError, ConfigError, ValueError) as exc:  # CheckpointError is a ValueError
        print(f"dgn-routing: error: {exc}", file=sys.stderr)
    except KeyboardInterrupt:
        print("dgn-routing: interrupted", file=sys.stderr)
        return 130
    return 2
