"""Trainer node: online evolutionary training from the routers' transitions.

Every router publishes its own packets' rows of a tick (features, neighbourhoods as slots,
actions, rewards, ended flags). Once every router's rows of a tick are in, the trainer
joins them into one network-step record of the shared :class:`StepReplay` (a record is
indexed by slot, so neighbourhoods stay indices, as in-process) and links it to the
tick before. A population of ``trainer_population`` DGN members, all starting from the
deployed checkpoint (fine-tuning), makes one DQN update each per tick from that one
buffer (``evo-shared``). Every ``trainer_interval`` episodes of ``trainer_episode_ticks``
ticks each member is evaluated greedily in-process (its fitness: reward over
``trainer_eval_steps`` steps of the core simulator, the same seeds for all), the
evolutionary step runs, the best member is checkpointed and broadcast on ``/dgn/weights``
with the next version, and the policy nodes swap it in.

The members live in this process (``trainer_backend: local``) or each in a Ray actor on
the cluster at ``trainer_address`` (``trainer_backend: ray``; empty: ``RAY_ADDRESS``, else
a Ray of this machine), which holds its own copy of the buffer and computes its own
fitness: see :mod:`dgn_routing.learn.online`. The node only records, and never waits on
the members' updates.

Restarted (killed, or ``respawn``), it resumes from its newest whole checkpoint: the
weights, generation and broadcast version; the replay buffer starts empty and refills
from the routers' transitions.

    python -m dgn_routing.ros.trainer_node --config NET.yaml [--out FOLDER]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
from dgn_routing_msgs.msg import Transition, WeightsBroadcast
from rclpy.node import Node

from ..core.observation import embed
from ..learn.checkpoint import resume_generation, save_generation
from ..learn.evolution import select
from ..learn.hparams import config_from
from ..learn.online import OnlinePopulation
from ..learn.policy import QNetPolicy, load_policy
from ..protocol.authority import Signer
from .common import (
    LATCHED,
    RELIABLE,
    TOPIC_TRANSITIONS,
    TOPIC_WEIGHTS,
    WEIGHTS_READER,
    BadMessageLog,
    declare_read_only,
    init_ros,
    spin,
    subscribe,
)
from .convert import BadMessage
from .params import NetworkParams, config_from_args, guarded, load_network_params
from .policy_node import weights_authority, weights_message

__all__ = ["TrainerNode", "main"]


class TrainerNode(Node):
    def __init__(self, params: NetworkParams, topology, out: Path) -> None:
        super().__init__("dgn_trainer")
        declare_read_only(self, params)  # the network's, read-only
        self.params, self.topology, self.out = params, topology, out
        out.mkdir(parents=True, exist_ok=True)
        self.net_spec = params.obs_spec(topology)
        base = load_policy(params.policy[4:], topology)
        self.generation, self.version = 0, 1
        # a restarted trainer resumes from its newest whole checkpoint (latest, or the
        # generation before it when it was killed between the two files of a write)
        resumed = resume_generation(out)
        if resumed is not None:
            path, model, spec, sidecar = resumed
            if spec == base.spec and model.config == base.model.config:
                base = QNetPolicy(model, spec, path.name, sidecar)
                self.generation = int(sidecar.get("generation", 0))
                self.version = int(sidecar.get("version", 1))
                self.get_logger().info(f"resuming from {path} (generation {self.generation}, version {self.version}); "
                                       "the replay buffer starts empty")
            else:
                self.get_logger().warning(f"not resuming from {path}: another model or observation spec")
        self.spec = base.spec
        self.cfg = config_from(packets=params.packets, minibatch=8, learning_starts=20, eps_start=0.0)
        seed = [params.seed, 21]
        if params.trainer_backend == "ray":  # the members on a Ray cluster: the routers' machine only records
            from ..learn.population_ray import RayOnlinePopulation

            self.population = RayOnlinePopulation(base.model, self.spec, self.cfg, params.trainer_population, seed,
                                                  params.trainer_address or None, self.get_logger().info)
            self.get_logger().info(f"{params.trainer_population} members on Ray nodes {self.population.nodes}")
        else:
            self.population = OnlinePopulation(base.model, self.spec, self.cfg, params.trainer_population, seed)
        self.rng = np.random.default_rng([params.seed, 22])  # the evolutionary step's draws
        self.bad = BadMessageLog(self.get_logger())
        self.pending: dict[int, dict[int, Transition]] = {}
        self.link = False  # whether the next record follows the one before
        self.last_tick = 0
        self.started_at_tick: int | None = None
        self.generation_due = False
        self.updates = 0
        self.updates_at_generation = 0
        self.gaps = 0
        self.log_path = out / "generations.jsonl"
        self.signer = Signer.from_file(params.trainer_key)  # every broadcast is signed (dgn_routing.protocol.authority)
        self.trust = params.trust()
        self.pub = self.create_publisher(WeightsBroadcast, TOPIC_WEIGHTS, LATCHED)
        subscribe(self, WeightsBroadcast, TOPIC_WEIGHTS, self._on_weights, WEIGHTS_READER, self.bad)
        subscribe(self, Transition, TOPIC_TRANSITIONS, self._on_transition, RELIABLE, self.bad)
        self.create_timer(0.005, self._work)

    def _on_weights(self, msg: WeightsBroadcast) -> None:
        why = weights_authority(msg, self.trust, ("weights", "swaps"), self.topology.name)
        if why:  # a stranger's version must not push ours (to 2**32 - 1, say)
            raise BadMessage(f"{msg.name} v{msg.version} refused: {why}")
        self.version = max(self.version, int(msg.version))  # ours go out as the next version

    def _heard_by_policy_nodes(self) -> bool:
        """Whether the weights writer has matched every weights reader the graph lists, a
        policy node's among them. A restarted trainer's first broadcast once went out before
        the policy node's reader had matched it: the latched history kept only the newer one,
        and that generation never went into use."""
        readers = self.get_subscriptions_info_by_topic(TOPIC_WEIGHTS)
        return (any(i.node_name.startswith("dgn_policy") for i in readers)
                and self.pub.get_subscription_count() >= len(readers))

    def _on_transition(self, msg: Transition) -> None:
        if msg.router >= self.topology.n_routers or msg.n_features != self.net_spec.n_features:
            raise BadMessage(f"router {msg.router} / {msg.n_features} features do not fit the network")  # (dropped)
        n, k = msg.n_rows, self.net_spec.neighbours
        if (len(msg.slots) != n or len(msg.features) != n * msg.n_features or len(msg.neighbours) != n * k
                or len(msg.actions) != n or len(msg.rewards) != n or len(msg.done) != n):
            raise BadMessage("array lengths do not match n_rows")
        if n and (max(msg.slots) >= self.params.packets or max(msg.neighbours) >= self.params.packets):
            raise BadMessage(f"a slot or neighbour beyond the network's {self.params.packets} packets")
        if self.started_at_tick is None:  # started (or restarted) mid-run: record from here ...
            if not self._heard_by_policy_nodes():
                return  # ... once a generation would reach them
            self.started_at_tick = self.last_tick = int(msg.tick) - 1
            self.get_logger().info(f"recording from tick {msg.tick}")
        self.pending.setdefault(int(msg.tick), {})[int(msg.router)] = msg
        n = self.topology.n_routers
        while True:
            nxt = self.last_tick + 1
            if len(self.pending.get(nxt, {})) == n:
                self.last_tick = nxt
                self._record(self.pending.pop(nxt))
                if self.last_tick % (self.params.trainer_episode_ticks * self.params.trainer_interval) == 0:
                    self.generation_due = True
                continue
            # a tick whose rows will not all come (lost while we were busy): skip it, and do
            # not link across the gap
            newest = max(self.pending, default=0)
            if self.pending and newest - nxt > 50:
                self.pending.pop(nxt, None)
                self.last_tick, self.link, self.gaps = nxt, False, self.gaps + 1
                continue
            break

    def _work(self) -> None:
        """Timer: updates as time allows (at most one per member per recorded tick), and
        the evolutionary step when a generation is due. Recording never waits for this."""
        if self.population.busy():  # (Ray: the last call's updates still run)
            return
        # a generation that fell due while the last one ran waits for the members to train
        # first: run at once, it would select among the members the last one left
        if self.generation_due and self.updates > self.updates_at_generation:
            self.generation_due = False
            self._generation()
            self.updates_at_generation = self.updates
            return
        self.updates += self.population.train(self.last_tick - self.updates)

    def _record(self, parts: dict[int, Transition]) -> None:
        p, k = self.params.packets, self.net_spec.neighbours
        feats = np.zeros((1, p, self.net_spec.n_features), np.float32)
        nbrs = np.full((1, p, k), -1, np.int64)
        actions = np.zeros((1, p), np.int64)
        rewards = np.zeros((1, p), np.float32)
        done = np.zeros((1, p), bool)
        for msg in parts.values():
            slots = np.asarray(msg.slots, np.int64)
            feats[0, slots] = np.asarray(msg.features, np.float32).reshape(-1, msg.n_features)
            nbrs[0, slots] = np.asarray(msg.neighbours, np.int64).reshape(-1, k)
            actions[0, slots] = np.frombuffer(bytes(msg.actions), np.uint8)
            rewards[0, slots] = msg.rewards
            done[0, slots] = msg.done
        feats, _ = embed(feats, np.ones((1, p, self.net_spec.n_actions), bool), self.net_spec, self.spec)
        mask = nbrs >= 0
        self.population.add((feats, np.where(mask, nbrs, 0), mask, actions, rewards, done), self.link)
        self.link = True

    def _generation(self) -> None:
        self.generation += 1
        pop = self.population
        rewards = pop.fitness(self.topology, self.params.scenario(), self.params.trainer_eval_steps,
                              1_000_003 + self.generation)
        g = select(rewards, self.params.trainer_eta, self.rng)
        pop.evolve(g.best, [i for i, row in enumerate(g.copies) if row[0]])
        best = pop.model(g.best)
        self.version += 1
        name = f"trainer:gen{self.generation}"
        meta = {"algo": "evo-shared (online, ROS trainer)", "generation": self.generation, "tick": self.last_tick,
                "version": self.version,
                "fitness": rewards, "topology": self.topology.name,
                "scenario": {"packets": self.params.packets, "arrival": self.params.arrival,
                             "neighbours": self.params.neighbours}}
        path = save_generation(self.out, self.generation, best, self.spec, meta)
        # logged before it is broadcast: a kill right after the broadcast must not leave a
        # generation in use that its log never recorded
        losses = pop.take_losses()
        entry = {"generation": self.generation, "tick": self.last_tick, "version": self.version, **g.as_dict(),
                 "td_loss": float(np.mean(losses)) if losses else None, "replay_records": pop.records,
                 "updates_per_member": self.updates, "skipped_ticks": self.gaps, "nodes": list(pop.nodes),
                 "bytes_moved": pop.bytes_moved}
        with self.log_path.open("a") as f:
            f.write(json.dumps(entry) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.pub.publish(weights_message(str(path), self.version, self.topology.name, self.signer, name=name))
        self.get_logger().info(f"generation {self.generation} at tick {self.last_tick}: best member {g.best}, "
                               f"broadcast as {name} v{self.version}")


@guarded
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="dgn_routing trainer node")
    ap.add_argument("--config", help="the network parameters file (or --ros-args --params-file FILE)")
    ap.add_argument("--out", help="checkpoint folder (default: the config's trainer_out)")
    args, ros_args = ap.parse_known_args(argv)
    params = load_network_params(config_from_args(args.config, ros_args))
    topo = params.validate()
    if not params.trainer_key:
        print("trainer_node: error: no trainer_key: its broadcasts must be signed (dgn-routing keygen)",
              file=sys.stderr)
        return 2
    if not params.policy.startswith("dgn:") or params.mode != "lockstep":
        print("the trainer fine-tunes a dgn: policy in lockstep mode", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    init_ros(ros_args)
    from ..learn.population_ray import RayUnavailable

    try:
        node = TrainerNode(params, topo, Path(args.out or params.trainer_out or "trainer_out"))
    except RayUnavailable as exc:
        print(f"trainer_node: error: {exc}", file=sys.stderr)
        return 2
    try:
        spin([node])
    finally:
        node.population.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
