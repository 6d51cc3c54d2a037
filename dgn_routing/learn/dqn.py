"""DQN training of the shared-weight routing models (DGN, DGN-R, DGN-M, DQN, CommNet).

One readable loop, CleanRL style: a dataclass of hyperparameters (:mod:`.hparams`), the
batched simulator filling a compact replay of network-steps, epsilon-greedy actions, one
:class:`~dgn_routing.learn.learner.DQNLearner` update (target network, soft updates), and
periodic greedy evaluation on held-out seeds against shortest-path-with-bandwidth-limit
through :class:`~dgn_routing.learn.eval_log.EvalLog` (CSV, TensorBoard, ``latest``/``best``
checkpoints, summary). ``out/state`` holds everything a resumed run needs to continue exactly.
"""

from __future__ import annotations

import functools
import json
import re
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from ..core.features import Own, Slot, slot_columns
from ..core.files import CheckpointError
from ..core.observation import NEIGHBOURHOODS, OBS_INFO, ObsSpec, observe
from ..core.sim import BatchedRoutingSim, Scenario
from ..core.topology import Topology, TopologyError, load_topology, nearest_neighbour, random_regular, waxman
from ..core.zoo_split import training as zoo_training
from .checkpoint import save_checkpoint
from .dgn import RoutingQNet
from .eval_log import EvalLog
from .hparams import ALGOS, PRESETS, DQNConfig
from .learner import DQNLearner
from .policy import QNetPolicy
from .replay import StepReplay
from .train_state import (config_differences, learner_tensors, load_learner_tensors, load_networks_state,
                          networks_state, prefixed, read_state, write_state)

__all__ = ["ALGOS", "PRESETS", "DQNConfig", "ParallelNetworks", "TopologyPool", "TrainResult", "ZooPool",
           "make_pool", "parse_mix", "parse_zoo",
           "select_actions", "train"]


class TopologyPool:
    """Seeded random graphs of varying size and degree for training models that generalise:
    nearest-neighbour (degree cap 2..4), random regular (degree 3..4) and Waxman graphs of
    ``lo``..``hi`` routers, largest component kept, max degree at most ``max_degree``."""

    def __init__(self, lo: int, hi: int, max_degree: int, seed: int) -> None:
        self.lo, self.hi, self.max_degree = lo, hi, max_degree
        self.rng = np.random.default_rng([seed, 7])

    def draw(self) -> Topology:
        for _ in range(200):
            n = int(self.rng.integers(self.lo, self.hi + 1))
            kind = int(self.rng.integers(3))
            s = int(self.rng.integers(2**31))
            try:
                if kind == 0:
                    t = nearest_neighbour(n, int(self.rng.integers(2, 5)), s, largest_component=True)
                elif kind == 1:
                    d = int(self.rng.integers(3, 5))
                    t = random_regular(n + (n * d) % 2, d, s, largest_component=True)
                else:
                    t = waxman(n, float(self.rng.uniform(0.3, 0.6)), float(self.rng.uniform(0.3, 0.6)), s,
                               largest_component=True)
            except TopologyError:
                continue
            if t.max_degree <= self.max_degree and t.n_routers >= max(4, self.lo // 2):
                return t
        raise TopologyError(f"could not draw a graph of {self.lo}..{self.hi} routers with degree <= {self.max_degree}")


class ZooPool:
    """Seeded draws from the Topology Zoo networks that may be trained on
    (:func:`dgn_routing.core.zoo_split.training`: ``lo``..``hi`` routers, no operator of the
    held-out or validation sets), largest component kept, max degree at most ``max_degree``."""

    def __init__(self, lo: int, hi: int, zoo: str, max_degree: int, seed: int) -> None:
        self.networks = [t for t in zoo_networks(lo, hi, zoo) if t.max_degree <= max_degree]
        if not self.networks:
            raise TopologyError(f"zoo:{lo}-{hi}:{zoo}: no trainable network of {lo}..{hi} routers and degree "
                                f"<= {max_degree}")
        self.rng = np.random.default_rng([seed, 7])

    def draw(self) -> Topology:
        return self.networks[int(self.rng.integers(len(self.networks)))]


@functools.lru_cache(maxsize=4)
def zoo_networks(lo: int, hi: int, zoo: str) -> tuple[Topology, ...]:
    return tuple(load_topology(c["path"], largest_component=True) for c in zoo_training(Path(zoo), lo, hi))


def parse_zoo(spec: str) -> tuple[int, int, str] | None:
    """``zoo:LO-HI:DIR``: (LO, HI, DIR), or None for another kind of spec."""
    if not spec.startswith("zoo:"):
        return None
    m = re.fullmatch(r"zoo:(\d+)-(\d+):(.+)", spec)
    if m is None or not 4 <= int(m[1]) <= int(m[2]):
        raise TopologyError(f"{spec!r}: expected zoo:LO-HI:DIR with 4 <= LO <= HI, e.g. "
                            "zoo:20-60:../shared/topologies/topology-zoo")
    if not Path(m[3]).is_dir():
        raise TopologyError(f"{spec!r}: {m[3]} is not a folder of Topology Zoo GraphML files")
    return int(m[1]), int(m[2]), m[3]


def make_pool(topology: str, max_degree: int, seed: int) -> TopologyPool | ZooPool | None:
    """The graph pool a ``mix:`` or ``zoo:`` spec names, or None for one fixed topology."""
    mix = parse_mix(topology)
    if mix:
        return TopologyPool(mix[0], mix[1], max_degree, seed)
    zoo = parse_zoo(topology)
    return ZooPool(*zoo, max_degree, seed) if zoo else None


def parse_mix(spec: str) -> tuple[int, int] | None:
    if not spec.startswith("mix:"):
        return None
    try:
        lo, hi = (int(x) for x in spec[4:].split("-"))
    except ValueError:
        raise TopologyError(f"{spec!r}: expected mix:LO-HI, e.g. mix:12-40") from None
    if not 4 <= lo <= hi:
        raise TopologyError(f"{spec!r}: need 4 <= LO <= HI")
    return lo, hi


@dataclass
class TrainResult:
    out: Path
    final_checkpoint: Path
    history: list[dict] = field(default_factory=list)
    baseline: dict = field(default_factory=dict)
    matched_at: dict | None = None


class ParallelNetworks:
    """The parallel networks: one batched sim on a fixed topology, or one sim per network
    on graphs drawn from a pool (replaced every ``topology_every`` steps)."""

    def __init__(self, cfg: DQNConfig, scenario: Scenario, spec: ObsSpec, fixed: Topology | None,
                 pool: TopologyPool | ZooPool | None):
        self.cfg, self.scenario, self.spec, self.pool = cfg, scenario, spec, pool
        if fixed is not None:
            self.sims = [BatchedRoutingSim(fixed, scenario, batch=cfg.envs, seed=cfg.seed)]
        else:
            self.sims = [BatchedRoutingSim(pool.draw(), scenario, batch=1, seed=cfg.seed * 1000 + i)
                         for i in range(cfg.envs)]
        self.generation = 0

    def maybe_redraw(self, step: int) -> list[int]:
        """Replace pool graphs on schedule; returns the env indices whose stream restarted."""
        if self.pool is None or step == 0 or step % self.cfg.topology_every:
            return []
        self.generation += 1
        seed = self.cfg.seed * 1000 + self.generation * self.cfg.envs
        self.sims = [BatchedRoutingSim(self.pool.draw(), self.scenario, batch=1, seed=seed + i)
                     for i in range(self.cfg.envs)]
        return list(range(self.cfg.envs))

    def observe(self):
        obs = [observe(sim, self.spec) for sim in self.sims]
        cat = lambda name: np.concatenate([getattr(o, name) for o in obs], axis=0)
        return cat("features"), cat("neighbours"), cat("neighbour_mask"), cat("action_mask"), cat("degree")

    def step(self, actions: np.ndarray):
        out, start = [], 0
        for sim in self.sims:
            out.append(sim.step(actions[start : start + sim.batch]))
            start += sim.batch
        return (np.concatenate([r.rewards for r in out]), np.concatenate([r.done for r in out]),
                np.concatenate([r.delivered for r in out]), np.concatenate([r.delays for r in out]))


def _epsilon(cfg: DQNConfig, step: int) -> float:
    return max(cfg.eps_min, cfg.eps_start * cfg.eps_decay ** (step // cfg.eps_decay_every))


def select_actions(cfg: DQNConfig, model: RoutingQNet, obs: tuple, rng: np.random.Generator, step: int,
                   spec: ObsSpec) -> np.ndarray:
    """Epsilon-greedy actions (plus the decaying shortest-path guide, if set) for the
    observation arrays ``(features, neighbours, neighbour_mask, action_mask, degree)``."""
    feats, nbrs, nmask, amask, degree = obs
    eps = _epsilon(cfg, step)
    with torch.no_grad():
        q, _ = model(torch.from_numpy(feats), torch.from_numpy(nbrs), torch.from_numpy(nmask), torch.from_numpy(amask))
    greedy = q.argmax(-1).numpy()
    u = rng.random(greedy.shape)
    if cfg.allow_stay:
        random_a = (rng.random(greedy.shape) * (degree + 1)).astype(np.int64)
    else:
        random_a = 1 + (rng.random(greedy.shape) * degree).astype(np.int64)
    actions = np.where(u < eps, random_a, greedy)
    p_guide = cfg.guide * max(0.0, 1.0 - step / cfg.guide_steps) if cfg.guide_steps else 0.0
    if p_guide:
        guided = (u >= eps) & (u < eps + p_guide)
        actions = np.where(guided, guide_actions(feats, spec, wait_when_full=cfg.allow_stay), actions)
    return actions


def train(
    cfg: DQNConfig,
    out: str | Path,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    command: str | None = None,
) -> TrainResult:
    """Train ``cfg.algo`` and write checkpoints, logs and the learning curve under ``out``.

    ``resume=True`` continues the run saved in ``out/state`` (the same config) exactly
    where it stopped: weights, target, optimiser, replay, simulators and generators.
    """
    if cfg.algo not in ALGOS:
        raise ValueError(f"unknown algo {cfg.algo!r}; DQN trains one of {ALGOS}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = log or (lambda msg: print(msg, file=sys.stderr))
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)

    spec, fixed, max_degree, eval_topo = training_spec(cfg)
    scenario = Scenario(cfg.packets, arrival=cfg.arrival, neighbours=cfg.neighbours)

    learner = DQNLearner(cfg, spec)
    envs = ParallelNetworks(cfg, scenario, spec, fixed, make_pool(cfg.topology, max_degree, cfg.seed))
    n_envs = cfg.envs
    replay = StepReplay(cfg.buffer_size, cfg.packets, spec.n_features, cfg.neighbours, spec.max_degree)
    rng = np.random.default_rng([cfg.seed, 3])
    state_dir = out / "state"
    start_step, wall_before, history, prev_idx, matched_at = 0, 0.0, [], None, None
    if resume:
        (start_step, wall_before, history, prev_idx, matched_at) = _load_state(state_dir, cfg, learner, replay, envs,
                                                                               rng)
        log(f"resumed {out} at step {start_step}")
    else:
        (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
    evals = EvalLog(out, cfg, eval_topo, scenario, "epsilon", history, matched_at,
                    purge_step=start_step * n_envs + 1 if resume else None)  # (keeps the saved step)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start_step, desc=cfg.algo, unit="step", file=sys.stderr, leave=False)
    t0 = time.perf_counter()
    reward_acc, loss_acc, n_loss, rate_t, rate_step = 0.0, 0.0, 0, time.perf_counter(), start_step
    last_eval: dict = history[-1] if history else {}

    def wall() -> float:
        return wall_before + time.perf_counter() - t0

    step = start_step
    while step < cfg.steps:
        if envs.maybe_redraw(step):
            prev_idx = None
        feats, nbrs, nmask, amask, degree = envs.observe()
        eps = _epsilon(cfg, step)
        actions = select_actions(cfg, learner.model, (feats, nbrs, nmask, amask, degree), rng, step, spec)
        rewards, done, delivered, delays = envs.step(actions)
        idx = replay.add(feats, nbrs, nmask, actions, rewards, done)
        if prev_idx is not None:
            replay.link(prev_idx, idx)
        prev_idx = idx
        reward_acc += float(rewards.mean())
        step += 1

        if step >= cfg.learning_starts and step % cfg.train_every == 0 and replay.valid().size:
            loss_acc += learner.update(replay, rng)
            n_loss += 1

        if bar is not None:
            bar.update(1)
        if step % cfg.eval_every == 0 or step == cfg.steps:
            now = time.perf_counter()
            rate = (step - rate_step) * n_envs / max(now - rate_t, 1e-9)
            rate_t, rate_step = now, step
            learner.model.eval()
            row = evals.evaluate(QNetPolicy(learner.model, spec, cfg.algo), step=step, env_steps=step * n_envs,
                                 wall_s=round(wall(), 2), epsilon=eps, reward=reward_acc / cfg.eval_every,
                                 td_loss=loss_acc / max(n_loss, 1), steps_per_s=rate)
            learner.model.train()
            last_eval = row
            reward_acc, loss_acc, n_loss = 0.0, 0.0, 0
            if bar is not None:
                bar.set_postfix(delay=f"{row['delay']:.2f}", thr=f"{row['throughput']:.2f}",
                                bl=f"{evals.baseline['mean_delay']:.2f}")
            meta = _meta(cfg, eval_topo, scenario, step, n_envs, wall(), evals.metrics(row), command)
            evals.checkpoint(lambda path: save_checkpoint(path, learner.model, spec, meta))
            _save_state(state_dir, cfg, step, wall(), evals.history, prev_idx, evals.matched_at, learner, replay,
                        envs, rng)
    if bar is not None:
        bar.close()
    meta = _meta(cfg, eval_topo, scenario, step, n_envs, wall(), evals.metrics(last_eval), command)
    final = save_checkpoint(out / "final", learner.model, spec, meta)
    evals.close()
    return TrainResult(out, final, evals.history, evals.baseline, evals.matched_at)


def _meta(cfg, eval_topo, scenario, step, n_envs, wall_s, metrics: dict, command=None) -> dict:
    return {
        "algo": cfg.algo,
        "command": command or equivalent_command(cfg),
        "topology": cfg.topology,
        "eval_topology": eval_topo.name,
        "scenario": {"packets": scenario.packets, "arrival": scenario.arrival, "neighbours": scenario.neighbours},
        "training": {"steps": step, "env_steps": step * n_envs, "wall_s": round(wall_s, 2), "seed": cfg.seed,
                     "config": asdict(cfg)},
        "metrics": metrics,
    }


def training_spec(cfg: DQNConfig) -> tuple[ObsSpec, Topology | None, int, Topology]:
    """The observation spec a model trained by ``cfg`` is built for, with what it comes from:
    (spec, the fixed topology or None for a pool, the training degree, the evaluation
    topology). Raises ValueError naming an option that cannot be met."""
    zoo = parse_zoo(cfg.topology)
    pooled = parse_mix(cfg.topology) or zoo  # (a graph pool, mix: or zoo:, rather than one topology)
    fixed = None if pooled else load_topology(cfg.topology)
    if cfg.max_degree:
        max_degree = cfg.max_degree
    elif zoo:  # its networks' largest degree
        max_degree = max(t.max_degree for t in zoo_networks(*zoo))
    else:
        max_degree = 6 if pooled else fixed.max_degree
    eval_topo = load_topology(cfg.eval_topology or ("dgn20" if pooled else cfg.topology))
    if cfg.observation not in OBS_INFO:
        raise ValueError(f"--observation {cfg.observation!r}: choose one of {', '.join(OBS_INFO)}")
    if cfg.neighbourhood not in NEIGHBOURHOODS:
        raise ValueError(f"--neighbourhood {cfg.neighbourhood!r}: choose one of {', '.join(NEIGHBOURHOODS)}")
    if cfg.relations and cfg.algo not in ("dgn", "dgn-r", "dgn-m"):
        raise ValueError(f"--relations feed attention: --algo {cfg.algo} has none (use dgn, dgn-r or dgn-m)")
    router_ids = cfg.router_ids or cfg.observation == "original"  # the original names routers by id
    if router_ids and (pooled or eval_topo.n_routers != fixed.n_routers):
        raise ValueError("router_ids (and --observation original) need one fixed topology "
                         "(they one-hot encode that topology's routers)")
    if cfg.encoder == "slots" and (router_ids or cfg.competitors):
        raise ValueError("encoder 'slots' reads link slots only; router_ids, --observation original and "
                         "competitors need the flat encoder")
    spec = ObsSpec(max_degree=max(max_degree, eval_topo.max_degree), neighbours=cfg.neighbours,
                   router_ids=eval_topo.n_routers if router_ids else 0, any_degree=cfg.encoder == "slots",
                   competitors=cfg.competitors, info=cfg.observation, neighbourhood=cfg.neighbourhood,
                   relations=cfg.relations)
    spec.check(eval_topo, cfg.neighbours)
    return spec, fixed, max_degree, eval_topo


def guide_actions(features: np.ndarray, spec: ObsSpec, wait_when_full: bool = True) -> np.ndarray:
    """Shortest path (waiting while its link looks full, if asked): read from the features
    alone (the on-shortest-path flag and the load of each slot), so it works on any graph."""
    on_path = features[..., slot_columns(spec.max_degree, Slot.ON_PATH)] > 0.5
    a = np.where(on_path.any(-1), 1 + on_path.argmax(-1), 0)
    if not wait_when_full:
        return a
    loads = features[..., slot_columns(spec.max_degree, Slot.LOAD)]
    load = np.take_along_axis(loads, np.maximum(a - 1, 0)[..., None], -1)[..., 0]
    full = load + features[..., Own.SIZE] > 1.0
    return np.where((a > 0) & ~full, a, 0)


def equivalent_command(cfg: DQNConfig) -> str:
    """The ``dgn-routing train`` line that reproduces this config (non-default keys)."""
    default = DQNConfig()
    parts = ["dgn-routing", "train", "--algo", cfg.algo]
    for f in fields(cfg):
        if f.name != "algo" and getattr(cfg, f.name) != getattr(default, f.name):
            parts += [f"--{f.name.replace('_', '-')}", str(getattr(cfg, f.name))]
    return " ".join(parts + ["--out", "RUN_FOLDER"])


def _save_state(state_dir: Path, cfg, step, wall_s, history, prev_idx, matched_at, learner: DQNLearner, replay,
                envs, rng):
    """Everything a resumed run needs (:func:`~dgn_routing.learn.train_state.write_state`)."""
    net_arrays, net_meta = networks_state(envs)
    arrays = {**{f"replay.{k}": v for k, v in replay.state_arrays().items()}, **net_arrays}
    meta = {
        "config": asdict(cfg), "step": step, "wall_s": wall_s, "history": history,
        "prev_idx": None if prev_idx is None else [int(x) for x in prev_idx],
        "matched_at": matched_at, "rng": rng.bit_generator.state, **net_meta,
    }
    write_state(state_dir, learner_tensors(learner.model, learner.opt, learner.target), arrays, meta)


def _load_state(state_dir: Path, cfg, learner: DQNLearner, replay, envs, rng):
    tensors, arrays, meta = read_state(state_dir)
    saved = meta["config"]
    differs = config_differences(saved, asdict(cfg), {"steps"})
    if differs:
        raise CheckpointError(f"cannot resume with a different config: {differs}")
    load_learner_tensors(tensors, learner.model, learner.opt, learner.target)
    replay.load_state_arrays(prefixed(arrays, "replay."))
    load_networks_state(envs, arrays, meta)
    rng.bit_generator.state = meta["rng"]
    prev = None if meta["prev_idx"] is None else np.array(meta["prev_idx"], np.int64)
    return meta["step"], meta["wall_s"], meta["history"], prev, meta["matched_at"]
