"""The ROS network's commands: build-interfaces, launch, swap, keygen, fault, and the
recordings' analyze and reindex; demo, the main job."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from .options import (
    UsageError,
    non_negative_int,
    positive_int,
)


def cmd_build_interfaces(args: argparse.Namespace) -> int:
    from ..ros.interfaces import build_interfaces

    stamp = build_interfaces(force=args.force)
    print(f"dgn_routing_msgs installed under {stamp.parents[2]}")
    # the other one-off build: the compiled engine's kernels, cached, so that the first ROS
    # process that simulates (the trainer's evaluation) does not spend seconds compiling
    from ..core.kernels import compiled_unavailable, warm

    if compiled_unavailable() is None:
        print(f"simulator kernels compiled and cached ({warm():.1f} s)")
    return 0


def cmd_launch(args: argparse.Namespace) -> int:
    from ..ros.launch import launch
    from ..ros.params import load_network_params

    params = load_network_params(args.config, ticks=args.ticks, policy=args.policy, record=args.record)
    run = launch(params, duration=args.duration, workdir=Path(args.workdir) if args.workdir else None,
                 routers=args.routers, routers_only=args.routers_only)
    failed = {n: p.returncode for n, p in run.procs.items() if p.returncode not in (0, -15)}
    print(f"stopped {len(run.procs)} processes; logs in {run.workdir}" + (f"; exit codes {failed}" if failed else ""))
    return 0


def _operator_key(args: argparse.Namespace) -> str:
    key = args.key or os.environ.get("DGN_OPERATOR_KEY", "")
    if not key:
        raise UsageError("no operator key: pass --key FILE or set DGN_OPERATOR_KEY (launch prints where its keys are)")
    return key


def cmd_keygen(args: argparse.Namespace) -> int:
    from ..protocol.authority import keygen

    for name, (private, public) in keygen(Path(args.out)).items():
        print(f"{name}: private {private} (mode 0600), public {public}")
    print("trust them in the network's parameters: trust_weights: [trainer.pub], trust_swaps and trust_faults: "
          "[operator.pub]; trainer_key: trainer.key")
    return 0


def cmd_swap(args: argparse.Namespace) -> int:
    from ..ros.swap import swap_policy

    ok, message, version = swap_policy(args.policy, _operator_key(args), args.timeout)
    print(f"{'swapped' if ok else 'refused'}: {message} (policy version {version})")
    return 0 if ok else 1


def cmd_fault(args: argparse.Namespace) -> int:
    if args.what != "link":
        raise UsageError(f"fault {args.what!r}: only link faults are requested this way (fault link A B down|up)")
    from ..ros.swap import request_link_fault

    ok, message = request_link_fault(args.a, args.b, args.state, _operator_key(args), args.topology)
    print(message)
    if not ok:
        raise UsageError(message)
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from ..tools.analyze import analyze_recording, write_analysis

    result = analyze_recording(args.bag)
    if args.out:
        write_analysis(result, Path(args.out), title=f"Recording {args.bag}")
    if args.json:
        print(json.dumps(result["totals"], indent=2))
    else:
        t = result["totals"]
        rec = t["record"]
        if rec["partial"]:
            print(f"{args.bag}: partial record, ticks {rec['ticks'][0]}-{rec['ticks'][1]}: " + "; ".join(rec["why"])
                  + (f" ({rec['repaired']})" if rec["repaired"] else ""))
        print(f"{args.bag}: {t['ticks']} ticks, injected {t['injected']}, delivered {t['delivered']}, in flight "
              f"{t['in_flight']}, lost {t['lost'] or 0}; mean delay {t['mean_delay']:.2f}, throughput "
              f"{t['throughput']:.3f}/tick; fallback decisions {t['fallback_decisions']}; policies "
              f"{t['decisions_by_policy']}")
    return 0


def cmd_reindex(args: argparse.Namespace) -> int:
    from ..tools.bag import reindex

    files = reindex(Path(args.bag))
    for f in files:
        state = "complete" if f.complete else (f"rebuilt from its complete chunks: {f.problem}; "
                                               f"the original is kept as {Path(f.path).name}.broken")
        print(f"{f.path}: {f.messages} messages, {state}")
    print(f"wrote {Path(args.bag) / 'metadata.yaml'}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from ..ros.demo import run_demo

    print(run_demo(args.ticks, Path(args.out), args.routers_per_process))
    return 0


def add_commands(sub) -> None:
    """Register this group's subcommands on ``sub`` (the parser's subparsers)."""
    p = sub.add_parser("build-interfaces", help="build msg_schemas/ into the ROS interface package dgn_routing_msgs")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=cmd_build_interfaces)

    p = sub.add_parser("launch", help="start a whole ROS network from a parameters file (ros__parameters)")
    p.add_argument("config", help="e.g. config/dgn20_lockstep.yaml")
    p.add_argument("--duration", type=float, help="stop everything after this many seconds")
    p.add_argument("--ticks", type=non_negative_int, help="override the file's ticks (lockstep)")
    p.add_argument("--policy", help="override the file's policy")
    p.add_argument("--record", help="override the file's record folder")
    p.add_argument("--workdir", help="where logs and the effective parameters go (default: a temporary folder)")
    p.add_argument("--routers", help="several hosts: the routers this host runs, e.g. 0-9,15 (default: all)")
    p.add_argument("--routers-only", action="store_true",
                   help="a worker host: start only --routers (clock, policy, recorder run on the main host)")
    p.set_defaults(func=cmd_launch)

    p = sub.add_parser("swap", help="swap the running network's policy live")
    p.add_argument("--policy", required=True, help="dgn:<shipped name or checkpoint>")
    p.add_argument("--timeout", type=float, default=10.0)
    p.add_argument("--key", help="the operator's private key (default: $DGN_OPERATOR_KEY)")
    p.set_defaults(func=cmd_swap)

    p = sub.add_parser("keygen", help="write an operator and a trainer Ed25519 key pair (private files mode 0600)")
    p.add_argument("out", help="folder for operator.key/.pub and trainer.key/.pub")
    p.set_defaults(func=cmd_keygen)

    p = sub.add_parser("fault", help="cut or restore a link of the running network: fault link A B down|up")
    p.add_argument("what", help="link")
    p.add_argument("a", type=int)
    p.add_argument("b", type=int)
    p.add_argument("state", help="down | up")
    p.add_argument("--topology", default="dgn20", help="the running network's topology (to find the link)")
    p.add_argument("--key", help="the operator's private key (default: $DGN_OPERATOR_KEY)")
    p.set_defaults(func=cmd_fault)

    p = sub.add_parser("analyze", help="analyse a recorded run (rosbag2 folder)")
    p.add_argument("bag")
    p.add_argument("--json", action="store_true", help="print the totals as JSON")
    p.add_argument("--out", help="path stem for the markdown report, PNG plot and JSON")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("reindex", help="make a recording whose recorder died complete again: files rebuilt "
                       "from their complete chunks, metadata.yaml from the files (as ros2 bag reindex)")
    p.add_argument("bag")
    p.set_defaults(func=cmd_reindex)

    p = sub.add_parser("demo", help="the main job: dgn20 as ROS processes, a live policy swap, recorded and analysed")
    p.add_argument("--ticks", type=positive_int, default=600)
    p.add_argument("--out", default="demo_run", help="folder for the recordings and the analysis")
    p.add_argument("--routers-per-process", dest="routers_per_process", type=positive_int, default=5)
    p.set_defaults(func=cmd_demo)
