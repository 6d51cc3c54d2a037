"""What every command shares: one-line usage errors, the scenario and run options (flags
over a config file over defaults), ``--fault`` schedules, and the metrics table."""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from ..core.config import ConfigError, load_params
from ..core.policies import BASELINES, Policy
from ..core.rollout import RunResult, run_policy
from ..core.sim import ARRIVAL_RULES, Scenario, check_faults
from ..core.topology import DEFAULT_LENGTH, Topology, load_topology
from ..learn.registry import make_policy

__all__ = ["RUN_OPTIONS", "Parser", "UsageError", "add_run_options", "fault_schedule", "format_table",
           "non_negative_int", "positive_int", "progress_bar", "resolve_run_options", "named_policy",
           "run_named_policy", "run_scenario", "run_topology"]


class UsageError(Exception):
    """Bad input from the user: reported in one line, exit status 2."""


class Parser(argparse.ArgumentParser):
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
    "neighbours": (None, non_negative_int),  # default: a learned policy's own K, else 3
    "policy": ("shortest-bl", str),
    "largest_component": (False, bool),
    "km_per_step": (None, float),
    "default_length": (DEFAULT_LENGTH, positive_int),
}


def add_run_options(p: argparse.ArgumentParser, policy: bool = True, faults: bool = False) -> None:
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
    p.add_argument("--neighbours", type=non_negative_int, help="K packets in each neighbourhood (default: a "
                   "learned policy's own, else 3; a learned policy built for another K is refused)")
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


def resolve_run_options(args: argparse.Namespace) -> dict[str, Any]:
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


def run_topology(v: dict[str, Any]) -> Topology:
    topo = load_topology(v["topology"], v["largest_component"], v["km_per_step"], v["default_length"])
    for note in topo.notes:
        print(f"note: {topo.name}: {note}", file=sys.stderr)
    return topo


def run_scenario(v: dict[str, Any]) -> Scenario:
    k = {} if v["neighbours"] is None else {"neighbours": v["neighbours"]}
    return Scenario(packets=v["packets"], arrival=str(v["arrival"]), ttl=v["ttl"], **k)


def named_policy(name: str, topo: Topology, v: dict[str, Any]) -> Policy:
    """The policy ``name`` for this run. A learned policy observes with its own K; a
    ``--neighbours`` (flag or config) that differs is refused, never silently replaced."""
    policy = make_policy(name, topo)
    spec = getattr(policy, "spec", None) if name.startswith("dgn:") else None  # (adaptive reads no neighbours)
    if spec is not None and v["neighbours"] is not None and v["neighbours"] != spec.neighbours:
        raise UsageError(f"--neighbours {v['neighbours']}: {name} was built for {spec.neighbours} neighbours "
                         f"(leave --neighbours out, or set it to {spec.neighbours})")
    return policy


def progress_bar(total: int, label: str, enabled: bool):
    """A tqdm bar that only appears when the run lasts more than a couple of seconds."""
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=total, desc=label, unit="step", delay=2.0, leave=False, file=sys.stderr)

    def update(done: int) -> None:
        if done % 100 == 0 or done == total:
            bar.update(done - bar.n)

    return update, bar.close


def run_named_policy(topo: Topology, v: dict[str, Any], policy_name: str, show_progress: bool) -> RunResult:
    policy = named_policy(policy_name, topo, v)
    on_step, close = progress_bar(v["steps"], policy_name, show_progress)
    try:
        return run_policy(topo, run_scenario(v), policy, v["steps"], v["warmup"], v["batch"], v["seed"],
                          on_step=on_step, faults=v.get("faults"))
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
