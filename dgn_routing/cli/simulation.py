"""The in-process commands: simulate, compare, draw, topology, bench (no ROS, no torch unless
a learned policy is asked for)."""

from __future__ import annotations

import argparse
import json
import sys

from ..core.policies import BASELINES
from .options import (
    UsageError,
    add_run_options,
    fault_schedule,
    format_table,
    named_policy,
    resolve_run_options,
    run_named_policy,
    run_scenario,
    run_topology,
)


def cmd_simulate(args: argparse.Namespace) -> int:
    v = resolve_run_options(args)
    topo = run_topology(v)
    v["faults"] = fault_schedule(args.fault, topo)
    result = run_named_policy(topo, v, v["policy"], show_progress=not args.json).as_dict()
    print(json.dumps(result) if args.json else format_table([result]))
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    v = resolve_run_options(args)
    topo = run_topology(v)
    v["faults"] = fault_schedule(args.fault, topo)
    if args.policies:
        policies = args.policies.split(",")
    else:
        from ..core.files import CheckpointError
        from ..learn.registry import shipped_checkpoints

        policies = list(BASELINES) + ["q-routing"]
        for name in shipped_checkpoints():
            try:
                named_policy(f"dgn:{name}", topo, v)
                policies.append(f"dgn:{name}")
            except (CheckpointError, UsageError) as exc:
                print(f"note: dgn:{name} left out: {exc}", file=sys.stderr)
    results = [run_named_policy(topo, v, name, show_progress=not args.json).as_dict() for name in policies]
    print(json.dumps(results) if args.json else format_table(results))
    return 0


def cmd_draw(args: argparse.Namespace) -> int:
    v = resolve_run_options(args)
    topo = run_topology(v)
    from ..tools.figures import draw_steps

    draw_steps(topo, run_scenario(v), named_policy(v["policy"], topo, v), v["steps"], v["seed"], args.out)
    print(f"wrote {args.out}")
    return 0


def cmd_topology(args: argparse.Namespace) -> int:
    v = resolve_run_options(args)
    topo = run_topology(v)
    info = {
        "name": topo.name,
        "routers": topo.n_routers,
        "links": topo.n_links,
        "degree_min": int(topo.degree.min()),
        "degree_max": topo.max_degree,
        "length_min": int(topo.lengths.min()),
        "length_max": topo.max_length,
        "diameter": topo.diameter,
        "notes": list(topo.notes),
    }
    print(json.dumps(info) if args.json else topo.describe())
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from ..tools.bench import bench_sim

    if args.what != "sim":
        raise UsageError(f"unknown benchmark {args.what!r}; available: sim")
    v = resolve_run_options(args)
    topo = run_topology(v)
    result = bench_sim(topo, run_scenario(v), batch=v["batch"], steps=v["steps"], seed=v["seed"],
                       reference=args.reference)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>28}: {value}")
    return 0


def add_commands(sub) -> None:
    """Register this group's subcommands on ``sub`` (the parser's subparsers)."""
    p = sub.add_parser("simulate", help="run one policy and print its metrics")
    add_run_options(p, faults=True)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("compare", help="run several policies on the same traffic and print a table")
    add_run_options(p, policy=False, faults=True)
    p.add_argument("--policies", help=f"comma-separated (default {','.join(BASELINES)},q-routing and the "
                   "shipped dgn: policies that fit the topology)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("draw", help="draw the network with its packets at step t and t+1")
    add_run_options(p)
    p.add_argument("--out", required=True, help="PNG file to write")
    p.set_defaults(func=cmd_draw)

    p = sub.add_parser("topology", help="describe a topology (and the import rules applied)")
    add_run_options(p, policy=False)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_topology)

    p = sub.add_parser("bench", help="speed benchmarks (results as JSON with --json)")
    p.add_argument("what", help="sim: observation + neighbourhoods + random actions + step")
    add_run_options(p, policy=False)
    p.add_argument("--reference", action="store_true", help="also time the per-packet Python loop")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
