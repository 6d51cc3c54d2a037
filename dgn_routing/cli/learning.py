"""The learning commands: train, evaluate, figure, experiment."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..core.config import load_params
from ..core.topology import load_topology
from ..learn.registry import make_policy
from .options import (
    UsageError,
    add_run_options,
    named_policy,
    non_negative_int,
    positive_int,
    resolve_run_options,
    run_scenario,
    run_topology,
)


def parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not a boolean (true/false)")


def add_config_flags(p: argparse.ArgumentParser) -> None:
    """One flag per training hyperparameter (``--eps-start``, ...), typed from the dataclass."""
    from dataclasses import fields

    from ..learn.hparams import DQNConfig

    counts = {"packets", "steps", "envs", "minibatch", "buffer_size", "eval_every", "eval_steps", "eval_envs",
              "threads", "hidden", "heads", "topology_every"}
    for f in fields(DQNConfig):
        if f.name == "algo":
            continue
        kind = {int: int, float: float, bool: parse_bool, str: str}[type(f.default)]
        if f.name in counts:
            kind = positive_int
        p.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=kind,
                       help=f"default {f.default!r} (tuned preset)")


def cmd_train(args: argparse.Namespace) -> int:
    from ..learn.dqn import ALGOS, DQNConfig, train
    from ..learn.hparams import config_from

    overrides = {}
    for key in DQNConfig.keys():
        value = getattr(args, key, None)
        if value is not None:
            overrides[key] = value
    if args.config:
        extra = load_params(args.config, DQNConfig.keys())
        overrides = {**extra, **overrides}
    if args.algo == "q-routing":
        from ..core.q_routing import train_q_routing

        cfg = config_from(args.preset, **overrides)
        summary = train_q_routing(load_topology(cfg.topology), cfg.packets, cfg.steps, cfg.envs, cfg.seed, args.out)
        print(json.dumps(summary, indent=2))
        return 0
    from ..learn.evolution import EVO_ALGOS, EvoConfig, train_population

    evo_flags = {k: getattr(args, k) for k in ("population", "interval", "episode_steps", "eta", "workers",
                                               "state_every")
                 if getattr(args, k, None) is not None}
    if args.address and args.backend != "ray":
        raise UsageError("--address names a Ray cluster: it goes with --backend ray")
    if args.algo in EVO_ALGOS:
        if args.config:  # one file may hold both sets of keys
            evo_keys = [k for k in EvoConfig.keys() if k != "algo"]
            both = load_params(args.config, DQNConfig.keys() + tuple(evo_keys))
            overrides = {**{k: v for k, v in both.items() if k in DQNConfig.keys()}, **overrides}
            evo_flags = {**{k: v for k, v in both.items() if k in evo_keys}, **evo_flags}
        overrides.pop("algo", None)
        evo = EvoConfig(algo=args.algo, dqn=config_from(args.preset, **overrides), **evo_flags)
        if args.backend == "ray":
            from ..learn.population_ray import RayUnavailable

            try:
                result = train_population(evo, args.out, progress=not args.quiet, backend="ray", address=args.address,
                                          resume=args.resume)
            except RayUnavailable as exc:
                raise UsageError(str(exc)) from None
        else:
            result = train_population(evo, args.out, progress=not args.quiet, resume=args.resume)
        print(json.dumps({"checkpoint": str(result.final_checkpoint), "generations": len(result.generations),
                          "baseline_shortest_bl": {"mean_delay": result.baseline["mean_delay"],
                                                   "throughput": result.baseline["throughput"]},
                          "final": result.history[-1] if result.history else None,
                          "matched_baseline_at": result.matched_at}, indent=2))
        return 0
    if evo_flags or args.backend != "local":
        flag = "backend" if args.backend != "local" else next(iter(evo_flags)).replace("_", "-")
        raise UsageError(f"--{flag} applies only to {', '.join(EVO_ALGOS)}")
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


def cmd_evaluate(args: argparse.Namespace) -> int:
    from ..tools.evaluate import evaluate, parse_scenarios, write_report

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
    from ..tools import figures

    if args.kind == "curves":
        runs = {}
        for item in (args.runs or "").split(","):
            label, sep, folder = item.partition("=")
            if not sep or not (Path(folder) / "log.csv").is_file():
                raise UsageError(f"--runs item {item!r}: expected LABEL=RUN_FOLDER with a log.csv")
            runs[label] = folder
        out = figures.draw_learning_curves(runs, args.out)
    elif args.kind == "attention":
        v = resolve_run_options(args)
        topo = run_topology(v)
        policy = named_policy(v["policy"], topo, v)
        out = figures.draw_attention(topo, run_scenario(v), policy, v["steps"], v["seed"], args.out)
    else:
        raise UsageError(f"unknown figure {args.kind!r}; available: curves, attention")
    print(f"wrote {out}")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    if args.which != "evolution":
        raise UsageError(f"unknown experiment {args.which!r}; there is: evolution")
    from ..tools.experiment import run_evolution_experiment

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    report = run_evolution_experiment(variants, args.seeds, args.population, args.steps, args.packets,
                                      Path(args.runs), Path(args.results), progress=not args.quiet)
    print(report)
    return 0


def add_commands(sub) -> None:
    """Register this group's subcommands on ``sub`` (the parser's subparsers)."""
    p = sub.add_parser("train", help="train a learned router (DQN family); writes checkpoints and logs")
    p.add_argument("--algo", required=True, help="dgn, dgn-r, dgn-m, dqn, commnet, q-routing, "
                   "evo-independent, evo-shared, evo-mutation or mapper-a2c")
    p.add_argument("--population", type=positive_int, help="evolution: members M (default 4)")
    p.add_argument("--interval", type=positive_int, help="evolution: episodes K per generation (default 2)")
    p.add_argument("--episode-steps", dest="episode_steps", type=positive_int,
                   help="evolution: steps T in an episode of the continuing task (default 100)")
    p.add_argument("--eta", type=float, help="evolution rate (default 1.0)")
    p.add_argument("--workers", type=positive_int, help="evolution: threads stepping members (default 2)")
    p.add_argument("--state-every", type=non_negative_int,
                   help="evolution: generations between saved states that --resume goes on from (default 0: "
                        "at the first generation's end at or past each evaluation, and the last)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="evolution: members in this process (local, default) or one Ray actor each (ray)")
    p.add_argument("--address", help="evolution, --backend ray: HOST:PORT of a running Ray cluster's head "
                   "(default: start one on this machine)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, log.csv, tb/, state/)")
    p.add_argument("--preset", default="tuned", help="hyperparameters: tuned (default) or original")
    p.add_argument("--config", help="ros__parameters file of training keys")
    p.add_argument("--resume", action="store_true", help="continue the run saved in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_flags(p)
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
    add_run_options(p)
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
