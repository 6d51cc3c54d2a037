"""The ``dgn-routing`` command line.

Bad input (a missing or malformed topology, a disconnected graph without
``--largest-component``, a non-positive count, an unknown policy, generator or config
key) ends with one line ``dgn-routing: error: ...`` and exit status 2, no traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .core.config import ConfigError, load_params
from .core.kernels import ENGINE_VARIABLE, ENGINES
from .core.policies import BASELINES
from .core.rollout import RunResult, run_policy
from .core.sim import ARRIVAL_RULES, Scenario, check_faults
from .core.topology import DEFAULT_LENGTH, Topology, TopologyError, load_topology
from .learn.registry import make_policy

__all__ = ["main"]


class UsageError(Exception):
    """Bad input from the user: reported in one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise UsageError(f"{self.prog}: {message}")


def _int_at_least(minimum: int, what: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be a {what} integer, got {value}")
        return value

    return parse


positive_int = _int_at_least(1, "positive")
non_negative_int = _int_at_least(0, "non-negative")


# Scenario and run options: (default, type). Config files may set exactly these keys.
RUN_OPTIONS: dict[str, tuple[Any, Any]] = {
    "topology": ("dgn20", str),
    "packets": (20, positive_int),
    "steps": (10000, positive_int),
    "warmup": (None, non_negative_int),  # default: steps // 10
    "batch": (8, positive_int),
    "seed": (0, int),
    "arrival": ("true", str),
    "ttl": (0, non_negative_int),
    "neighbours": (3, non_negative_int),
    "policy": ("shortest-bl", str),
    "largest_component": (False, bool),
    "km_per_step": (None, float),
    "default_length": (DEFAULT_LENGTH, positive_int),
}


def _add_run_options(p: argparse.ArgumentParser, policy: bool = True, faults: bool = False) -> None:
    p.add_argument("--config", help="parameter file (ros__parameters format); flags override it")
    p.add_argument("--topology", help="dgn20 (default), a .graphml file, or a generator spec "
                   "such as nearest:n=50,degree=4,seed=1 | regular:n=30,degree=3,seed=0 | "
                   "waxman:n=40,alpha=0.4,beta=0.2,seed=0")
    p.add_argument("--packets", type=positive_int, help="packets in each network (default 20)")
    p.add_argument("--steps", type=positive_int, help="steps to simulate (default 10000)")
    p.add_argument("--warmup", type=non_negative_int, help="steps not counted in the metrics (default steps/10)")
    p.add_argument("--batch", type=positive_int, help="independent networks simulated at once (default 8)")
    p.add_argument("--seed", type=int, help="seed of traffic and policy randomness (default 0)")
    p.add_argument("--arrival", choices=ARRIVAL_RULES, help="true: delivered when the last transit ends "
                   "(default); dispatch: credited when sent onto the last link (the original)")
    p.add_argument("--ttl", type=non_negative_int, help="drop packets older than this many steps (0: never)")
    p.add_argument("--neighbours", type=non_negative_int, help="K packets in each neighbourhood (default 3)")
    p.add_argument("--largest-component", dest="largest_component", action="store_const", const=True,
                   help="keep only the largest connected component of a disconnected graph")
    p.add_argument("--km-per-step", dest="km_per_step", type=float,
                   help="GraphML: link length = great-circle km / this (default: dgn20's rule on the "
                   "network scaled to the unit square)")
    p.add_argument("--default-length", dest="default_length", type=positive_int,
                   help=f"GraphML: length of links with an end without coordinates (default {DEFAULT_LENGTH})")
    if policy:
        p.add_argument("--policy", help=f"one of {', '.join(BASELINES)} (default shortest-bl)")
    if faults:
        p.add_argument("--fault", action="append", default=[], metavar="STEP:KIND:WHAT",
                       help="from STEP on, in every network: router_down:R, router_up:R, link_down:A-B or "
                       "link_up:A-B (repeatable; e.g. --fault 500:router_down:4 --fault 900:router_up:4)")


def fault_schedule(specs: list[str], topo: Topology) -> dict[int, tuple[set[int], set[int]]]:
    """``--fault`` options as the simulator's schedule ``{step: (down links, down routers)}``."""
    events = []
    for spec in specs:
        parts = spec.split(":")
        if len(parts) != 3 or not parts[0].isdigit() or parts[1] not in (
                "router_down", "router_up", "link_down", "link_up"):
            raise ValueError(f"--fault {spec!r}: expected STEP:router_down|router_up|link_down|link_up:WHAT")
        step, kind, what = int(parts[0]), parts[1], parts[2]
        try:
            if kind.startswith("router"):
                item = int(what)
            else:
                a, b = (int(x) for x in what.split("-"))
                item = topo.link_between(a, b)
        except ValueError as exc:
            raise ValueError(f"--fault {spec!r}: {exc}") from None
        events.append((step, kind, item))
    links, routers, schedule = set(), set(), {}
    for step, kind, item in sorted(events, key=lambda e: e[0]):
        target = links if kind.startswith("link") else routers
        (target.add if kind.endswith("down") else target.discard)(item)
        schedule[step] = (set(links), set(routers))
    check_faults(topo, schedule)
    return schedule


def _resolve(args: argparse.Namespace) -> dict[str, Any]:
    """Flags over config file over defaults."""
    values = {k: d for k, (d, _) in RUN_OPTIONS.items()}
    if getattr(args, "config", None):
        for key, value in load_params(args.config, RUN_OPTIONS).items():
            kind = RUN_OPTIONS[key][1]
            try:
                values[key] = value if kind in (str, bool) or value is None else kind(str(value))
            except (argparse.ArgumentTypeError, ValueError) as exc:
                raise ConfigError(f"{args.config}: {key}: {exc}") from None
    for key in RUN_OPTIONS:
        given = getattr(args, key, None)
        if given is not None:
            values[key] = given
    if values["warmup"] is None:
        values["warmup"] = values["steps"] // 10
    if values["warmup"] >= values["steps"]:
        raise UsageError(f"--warmup ({values['warmup']}) must be smaller than --steps ({values['steps']})")
    return values


def _topology(v: dict[str, Any]) -> Topology:
    topo = load_topology(v["topology"], v["largest_component"], v["km_per_step"], v["default_length"])
    for note in topo.notes:
        print(f"note: {topo.name}: {note}", file=sys.stderr)
    return topo


def _scenario(v: dict[str, Any]) -> Scenario:
    return Scenario(packets=v["packets"], arrival=str(v["arrival"]), ttl=v["ttl"], neighbours=v["neighbours"])


def _progress(total: int, label: str, enabled: bool):
    """A tqdm bar that only appears when the run lasts more than a couple of seconds."""
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=total, desc=label, unit="step", delay=2.0, leave=False, file=sys.stderr)

    def update(done: int) -> None:
        if done % 100 == 0 or done == total:
            bar.update(done - bar.n)

    return update, bar.close


def _run(topo: Topology, v: dict[str, Any], policy_name: str, show_progress: bool) -> RunResult:
    policy = make_policy(policy_name, topo)
    on_step, close = _progress(v["steps"], policy_name, show_progress)
    try:
        return run_policy(topo, _scenario(v), policy, v["steps"], v["warmup"], v["batch"], v["seed"], on_step=on_step,
                          faults=v.get("faults"))
    finally:
        close()


def _fmt(mean: float, half: float | None, digits: int = 2) -> str:
    if mean is None or math.isnan(mean):
        return "-"
    if half is None or math.isnan(half):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {half:.{digits}f}"


def format_table(results: list[dict[str, Any]]) -> str:
    """A readable table of metrics JSON objects (95% CI over the batch's networks)."""
    head = ["policy", "mean delay", "throughput", "link util.", "blocked/step", "delivered", "in flight"]
    rows = []
    for r in results:
        ci = r["ci95"]
        rows.append([
            r["policy"],
            _fmt(r["mean_delay"], ci["mean_delay"]),
            _fmt(r["throughput"], ci["throughput"], 3),
            _fmt(r["link_utilisation"], ci["link_utilisation"], 3),
            _fmt(r["blocked_per_step"], ci["blocked_per_step"], 2),
            str(r["delivered"]),
            str(r["in_flight"]),
        ])
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    r0 = results[0]
    title = (
        f"{r0['topology']}, {r0['packets']} packets, arrival={r0['arrival']}, {r0['counted_steps']} counted steps "
        f"after {r0['warmup']} warm-up, {r0['batch']} networks (± = 95% CI), seed {r0['seed']}"
    )
    return "\n".join([title, line(head), line(["-" * w for w in widths]), *map(line, rows)])


# --------------------------------------------------------------------------- commands


def cmd_simulate(args: argparse.Namespace) -> int:
    v = _resolve(args)
    topo = _topology(v)
    v["faults"] = fault_schedule(args.fault, topo)
    result = _run(topo, v, v["policy"], show_progress=not args.json).as_dict()
    print(json.dumps(result) if args.json else format_table([result]))
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    v = _resolve(args)
    topo = _topology(v)
    v["faults"] = fault_schedule(args.fault, topo)
    if args.policies:
        policies = args.policies.split(",")
    else:
        from .core.files import CheckpointError
        from .learn.registry import shipped_checkpoints

        policies = list(BASELINES) + ["q-routing"]
        for name in shipped_checkpoints():
            try:
                make_policy(f"dgn:{name}", topo)
                policies.append(f"dgn:{name}")
            except CheckpointError as exc:
                print(f"note: dgn:{name} left out: {exc}", file=sys.stderr)
    results = [_run(topo, v, name, show_progress=not args.json).as_dict() for name in policies]
    print(json.dumps(results) if args.json else format_table(results))
    return 0


def cmd_draw(args: argparse.Namespace) -> int:
    v = _resolve(args)
    topo = _topology(v)
    from .tools.figures import draw_steps

    draw_steps(topo, _scenario(v), make_policy(v["policy"], topo), v["steps"], v["seed"], args.out)
    print(f"wrote {args.out}")
    return 0


def cmd_topology(args: argparse.Namespace) -> int:
    v = _resolve(args)
    topo = _topology(v)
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
    from .tools.bench import bench_sim

    if args.what != "sim":
        raise UsageError(f"unknown benchmark {args.what!r}; available: sim")
    v = _resolve(args)
    topo = _topology(v)
    result = bench_sim(topo, _scenario(v), batch=v["batch"], steps=v["steps"], seed=v["seed"],
                       reference=args.reference)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>28}: {value}")
    return 0


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not a boolean (true/false)")


def _add_config_flags(p: argparse.ArgumentParser) -> None:
    """One flag per training hyperparameter (``--eps-start``, ...), typed from the dataclass."""
    from dataclasses import fields

    from .learn.hparams import DQNConfig

    counts = {"packets", "steps", "envs", "minibatch", "buffer_size", "eval_every", "eval_steps", "eval_envs",
              "threads", "hidden", "heads", "topology_every"}
    for f in fields(DQNConfig):
        if f.name == "algo":
            continue
        kind = {int: int, float: float, bool: _parse_bool, str: str}[type(f.default)]
        if f.name in counts:
            kind = positive_int
        p.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=kind,
                       help=f"default {f.default!r} (tuned preset)")


def cmd_train(args: argparse.Namespace) -> int:
    from .learn.dqn import ALGOS, DQNConfig, train
    from .learn.hparams import config_from

    overrides = {}
    for key in DQNConfig.keys():
        value = getattr(args, key, None)
        if value is not None:
            overrides[key] = value
    if args.config:
        extra = load_params(args.config, DQNConfig.keys())
        overrides = {**extra, **overrides}
    if args.algo == "q-routing":
        from .core.q_routing import train_q_routing

        cfg = config_from(args.preset, **overrides)
        summary = train_q_routing(load_topology(cfg.topology), cfg.packets, cfg.steps, cfg.envs, cfg.seed, args.out)
        print(json.dumps(summary, indent=2))
        return 0
    from .learn.evolution import EVO_ALGOS, EvoConfig, train_population

    evo_flags = {k: getattr(args, k) for k in ("population", "interval", "episode_steps", "eta", "workers")
                 if getattr(args, k, None) is not None}
    if args.algo in EVO_ALGOS:
        if args.resume:
            raise UsageError("--resume is for the single-model algorithms; the evolution experiment resumes per run")
        if args.config:  # one file may hold both sets of keys
            evo_keys = [k for k in EvoConfig.keys() if k != "algo"]
            both = load_params(args.config, DQNConfig.keys() + tuple(evo_keys))
            overrides = {**{k: v for k, v in both.items() if k in DQNConfig.keys()}, **overrides}
            evo_flags = {**{k: v for k, v in both.items() if k in evo_keys}, **evo_flags}
        overrides.pop("algo", None)
        evo = EvoConfig(algo=args.algo, dqn=config_from(args.preset, **overrides), **evo_flags)
        result = train_population(evo, args.out, progress=not args.quiet)
        print(json.dumps({"checkpoint": str(result.final_checkpoint), "generations": len(result.generations),
                          "baseline_shortest_bl": {"mean_delay": result.baseline["mean_delay"],
                                                   "throughput": result.baseline["throughput"]},
                          "final": result.history[-1] if result.history else None,
                          "matched_baseline_at": result.matched_at}, indent=2))
        return 0
    if evo_flags:
        raise UsageError(f"--{next(iter(evo_flags)).replace('_', '-')} applies only to {', '.join(EVO_ALGOS)}")
    if args.algo not in ALGOS:
        raise UsageError(f"--algo {args.algo!r} is not a training algorithm; choose one of {', '.join(ALGOS)}, "
                         f"q-routing, {', '.join(EVO_ALGOS)}")
    cfg = config_from(args.preset, **overrides)
    result = train(cfg, args.out, resume=args.resume, progress=not args.quiet,
                   command="dgn-routing " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["train"] else None)
    summary = {
        "checkpoint": str(result.final_checkpoint),
        "baseline_shortest_bl": {k: result.baseline[k] for k in ("mean_delay", "throughput")},
        "final": result.history[-1] if result.history else None,
        "matched_baseline_at": result.matched_at,
    }
    print(json.dumps(summary, indent=2))
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    if args.which != "evolution":
        raise UsageError(f"unknown experiment {args.which!r}; there is: evolution")
    from .tools.experiment import run_evolution_experiment

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    report = run_evolution_experiment(variants, args.seeds, args.population, args.steps, args.packets,
                                      Path(args.runs), Path(args.results), progress=not args.quiet)
    print(report)
    return 0


def cmd_build_interfaces(args: argparse.Namespace) -> int:
    from .ros.interfaces import build_interfaces

    stamp = build_interfaces(force=args.force)
    print(f"dgn_routing_msgs installed under {stamp.parents[2]}")
    # the other one-off build: the compiled engine's kernels, cached, so that the first ROS
    # process that simulates (the trainer's evaluation) does not spend seconds compiling
    from .core.kernels import compiled_unavailable, warm

    if compiled_unavailable() is None:
        print(f"simulator kernels compiled and cached ({warm():.1f} s)")
    return 0


def cmd_launch(args: argparse.Namespace) -> int:
    from .ros.launch import launch
    from .ros.params import load_network_params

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
    from .protocol.authority import keygen

    for name, (private, public) in keygen(Path(args.out)).items():
        print(f"{name}: private {private} (mode 0600), public {public}")
    print("trust them in the network's parameters: trust_weights: [trainer.pub], trust_swaps and trust_faults: "
          "[operator.pub]; trainer_key: trainer.key")
    return 0


def cmd_swap(args: argparse.Namespace) -> int:
    from .ros.swap import swap_policy

    ok, message, version = swap_policy(args.policy, _operator_key(args), args.timeout)
    print(f"{'swapped' if ok else 'refused'}: {message} (policy version {version})")
    return 0 if ok else 1


def cmd_fault(args: argparse.Namespace) -> int:
    if args.what != "link":
        raise UsageError(f"fault {args.what!r}: only link faults are requested this way (fault link A B down|up)")
    from .ros.swap import request_link_fault

    ok, message = request_link_fault(args.a, args.b, args.state, _operator_key(args), args.topology)
    print(message)
    if not ok:
        raise UsageError(message)
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from .tools.analyze import analyze_recording, write_analysis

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
    from .tools.bag import reindex

    files = reindex(Path(args.bag))
    for f in files:
        state = "complete" if f.complete else (f"rebuilt from its complete chunks: {f.problem}; "
                                               f"the original is kept as {Path(f.path).name}.broken")
        print(f"{f.path}: {f.messages} messages, {state}")
    print(f"wrote {Path(args.bag) / 'metadata.yaml'}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .ros.demo import run_demo

    print(run_demo(args.ticks, Path(args.out), args.routers_per_process))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .tools.evaluate import evaluate, parse_scenarios, write_report

    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    scenarios = parse_scenarios(args.scenarios)
    for sc in scenarios:  # resolve everything before the long part starts
        topo = load_topology(sc.topology, largest_component=True)
        for p in policies:
            make_policy(p, topo)
    total = len(policies) * len(scenarios) * args.seeds
    from tqdm import tqdm

    with tqdm(total=total, desc="evaluate", unit="run", file=sys.stderr, delay=2.0, leave=False) as bar:
        rows = evaluate(policies, scenarios, args.seeds, args.steps, args.warmup, args.batch,
                        on_run=lambda _: bar.update(1))
    paths = write_report(rows, args.out, title=args.title)
    print(paths["md"].read_text())
    print(f"wrote {paths['md']}, {paths['json']}, {paths['png']}", file=sys.stderr)
    return 0


def cmd_figure(args: argparse.Namespace) -> int:
    from .tools import figures

    if args.kind == "curves":
        runs = {}
        for item in (args.runs or "").split(","):
            label, sep, folder = item.partition("=")
            if not sep or not (Path(folder) / "log.csv").is_file():
                raise UsageError(f"--runs item {item!r}: expected LABEL=RUN_FOLDER with a log.csv")
            runs[label] = folder
        out = figures.draw_learning_curves(runs, args.out)
    elif args.kind == "attention":
        v = _resolve(args)
        topo = _topology(v)
        policy = make_policy(v["policy"], topo)
        out = figures.draw_attention(topo, _scenario(v), policy, v["steps"], v["seed"], args.out)
    else:
        raise UsageError(f"unknown figure {args.kind!r}; available: curves, attention")
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="dgn-routing", description="Decentralized packet routing with DGN.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="run one policy and print its metrics")
    _add_run_options(p, faults=True)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("compare", help="run several policies on the same traffic and print a table")
    _add_run_options(p, policy=False, faults=True)
    p.add_argument("--policies", help=f"comma-separated (default {','.join(BASELINES)},q-routing and the "
                   "shipped dgn: policies that fit the topology)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("draw", help="draw the network with its packets at step t and t+1")
    _add_run_options(p)
    p.add_argument("--out", required=True, help="PNG file to write")
    p.set_defaults(func=cmd_draw)

    p = sub.add_parser("topology", help="describe a topology (and the import rules applied)")
    _add_run_options(p, policy=False)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_topology)

    p = sub.add_parser("train", help="train a learned router (DQN family); writes checkpoints and logs")
    p.add_argument("--algo", required=True, help="dgn, dgn-r, dgn-m, dqn, commnet, q-routing, "
                   "evo-independent, evo-shared, evo-mutation or mapper-a2c")
    p.add_argument("--population", type=positive_int, help="evolution: members M (default 4)")
    p.add_argument("--interval", type=positive_int, help="evolution: episodes K per generation (default 2)")
    p.add_argument("--episode-steps", dest="episode_steps", type=positive_int,
                   help="evolution: steps T in an episode of the continuing task (default 100)")
    p.add_argument("--eta", type=float, help="evolution rate (default 1.0)")
    p.add_argument("--workers", type=positive_int, help="evolution: threads stepping members (default 2)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, log.csv, tb/, state/)")
    p.add_argument("--preset", default="tuned", help="hyperparameters: tuned (default) or original")
    p.add_argument("--config", help="ros__parameters file of training keys")
    p.add_argument("--resume", action="store_true", help="continue the run saved in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_config_flags(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="policies x scenarios x seeds: markdown table, JSON, bar plot")
    p.add_argument("--policies", required=True, help="comma-separated, e.g. shortest-bl,dgn:dgn20")
    p.add_argument("--scenarios", default="dgn20@20,dgn20@40,dgn20@60", help="TOPOLOGY@PACKETS, comma-separated")
    p.add_argument("--seeds", type=positive_int, default=5)
    p.add_argument("--steps", type=positive_int, default=3000)
    p.add_argument("--warmup", type=non_negative_int, default=500)
    p.add_argument("--batch", type=positive_int, default=2, help="networks per seed")
    p.add_argument("--out", required=True, help="path stem: writes .md, .json and .png")
    p.add_argument("--title", default="Evaluation")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("figure", help="curves: learning curves of runs; attention: one step of a DGN's attention")
    p.add_argument("kind", help="curves | attention")
    p.add_argument("--runs", help="curves: LABEL=RUN_FOLDER,... (folders written by train)")
    p.add_argument("--out", required=True)
    _add_run_options(p)
    p.set_defaults(func=cmd_figure)

    p = sub.add_parser("experiment", help="evolution: single DGN vs the evolutionary variants (resumable)")
    p.add_argument("which", help="evolution")
    p.add_argument("--seeds", type=positive_int, default=3)
    p.add_argument("--population", type=positive_int, default=4)
    p.add_argument("--steps", type=positive_int, default=2000, help="simulator steps per member (the single DGN "
                   "gets population x this, the same environment steps in total)")
    p.add_argument("--packets", type=positive_int, default=40)
    p.add_argument("--variants", default="dgn,evo-independent,evo-shared,evo-mutation,mapper-a2c")
    p.add_argument("--runs", default="runs/evolution", help="run folders (finished runs are reused)")
    p.add_argument("--results", default="benchmarks/results", help="where evolution.md/.json/.png go")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_experiment)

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

    p = sub.add_parser("bench", help="speed benchmarks (results as JSON with --json)")
    p.add_argument("what", help="sim: observation + neighbourhoods + random actions + step")
    _add_run_options(p, policy=False)
    p.add_argument("--reference", action="store_true", help="also time the per-packet Python loop")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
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


if __name__ == "__main__":
    sys.exit(main())
