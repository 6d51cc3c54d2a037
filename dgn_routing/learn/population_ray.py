"""Population training on a Ray cluster (``train --backend ray``): one Ray actor a member.

Each actor owns its member: model, target, Adam, its parallel networks, its random stream
and its replay. The driver (:func:`~dgn_routing.learn.evolution.train_population`) keeps
the evolutionary step, its seeded draws, the evaluations and the logs; it is the same loop
as the local backend's, over :class:`RayMembers` instead of
:class:`~dgn_routing.learn.evolution.LocalMembers`. Weights move through the object store:
the best member's exported sub-modules go in once (through the driver, so that a best
member that dies on the way is restarted like any other) and each member that takes them
reads them from there (once per node). At every generation's end the driver also keeps each
member's weights, target and Adam: a member whose worker dies is restarted from them.

How the members step:

- ``evo-independent``, ``evo-mutation``, ``mapper-a2c``: a member's steps depend on nothing
  but itself, so each actor runs on its own up to the next generation's end or evaluation;
  one call a member per stretch.
- ``evo-shared``: the buffer every member writes to and samples from each step. Each actor
  keeps **its own copy** of it, and every step each member's new transitions (a few tens of
  kB) go through the object store to the others, which add them in member order
  (:func:`~dgn_routing.learn.evolution.record_step`). So every copy holds what the one
  shared object holds in a local run, sampling is local (no round trip per minibatch, as a
  buffer actor would need), and nothing but the step's new rows moves. The cost is memory:
  M copies of the buffer, one a member (``buffer_size`` steps each).

Same seed, same run: the members' draws are their own and the driver's are the local
loop's, so for a seed and a population the generations log (but its ``nodes`` and
``bytes_moved``), the chosen members and the final weights are those of ``--backend local
--workers 2`` (one PyTorch thread a member in both). A test checks it.

A population larger than the cluster's CPUs is time-shared: each actor asks for
``CPUs / M`` of a CPU, so Ray places them all (and says so).

``--resume``: :meth:`RayMembers.state` brings every member's whole state to the driver,
which writes it as a local run does, and :meth:`RayMembers.load_state` puts a saved state
(from either backend) into the actors.

The ROS trainer node's population (``trainer_backend: ray``) is :class:`RayOnlinePopulation`:
one :class:`OnlineMemberActor` a member, with the interface of
:class:`~dgn_routing.learn.online.OnlinePopulation`.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from .evolution import (
    EvoConfig,
    PopulationMember,
    build_member,
    member_config,
    new_member_model,
    population_setup,
    record_step,
)
from .dgn import RoutingQNet
from .online import OnlineLearners, fitness

__all__ = ["RayUnavailable", "RayMembers", "MemberActor", "RayOnlinePopulation", "OnlineMemberActor", "connect"]

CONNECT_TIMEOUT_S = 10.0
# the ROS trainer's rounds of updates in one call to its actors: a generation that falls due
# waits for at most one call (owed rounds past it go in the next calls)
ROUNDS_PER_CALL = 16


class RayUnavailable(RuntimeError):
    """Ray cannot be used here: not installed, or no cluster at the address."""


def nbytes(obj) -> int:
    """The array bytes in ``obj`` (tensors, arrays, nested in tuples, lists and dicts)."""
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, dict):
        return sum(nbytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(nbytes(v) for v in obj)
    return 0


def connect(address: str | None):
    """Ray, connected: to the cluster at ``address`` (HOST:PORT of its head; None:
    ``RAY_ADDRESS``, as Ray reads it), or to a new one on this machine. An address where
    nothing answers within ``CONNECT_TIMEOUT_S`` is an error that names it (Ray itself
    would wait on it for minutes)."""
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailable("--backend ray needs Ray, which is not installed: pip install 'dgn_routing[ray]'") \
            from exc
    if ray.is_initialized():
        return ray, False
    # ray.init installs its own SIGTERM handler (sys.exit wherever the process is): a host
    # with its own, the ROS trainer's clean stop, keeps it
    host_sigterm = signal.getsignal(signal.SIGTERM)
    try:
        _init(ray, address or os.environ.get("RAY_ADDRESS"))
    finally:
        if callable(host_sigterm):
            signal.signal(signal.SIGTERM, host_sigterm)
    return ray, True


def _init(ray, address: str | None) -> None:
    if address:
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit():
            raise RayUnavailable(f"--address {address!r}: expected HOST:PORT of the cluster's head")
        try:
            socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
        except OSError as exc:
            raise RayUnavailable(f"--address {address}: no Ray cluster answers there ({exc})") from exc
        ray.init(address=address, log_to_driver=False, logging_level="ERROR")
    else:
        ray.init(include_dashboard=False, log_to_driver=False, logging_level="ERROR")


def copy_weights(model: torch.nn.Module) -> dict:
    """``model``'s state dict as copies (what goes into the object store)."""
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


class _InWorker:
    """What every actor here answers about itself."""

    def node(self) -> str:
        import ray

        return ray.get_runtime_context().get_node_id()

    def weights(self) -> dict:
        return copy_weights(self.model)


class MemberActor(_InWorker):
    """One member in a Ray worker process (wrapped by ``ray.remote`` in :class:`RayMembers`)."""

    def __init__(self, evo: EvoConfig, index: int) -> None:
        torch.set_num_threads(1)
        spec, scenario, _ = population_setup(evo)
        self.member = build_member(evo, index, spec, scenario)  # evo-shared: its replay is this copy
        self.model = self.member.model
        self.shared = evo.algo == "evo-shared"
        self.sum = 0.0  # sum over this stretch's steps of the generation's reward so far
        self.received = 0  # bytes of other members' steps added to the copy of the shared buffer

    def pid(self) -> int:
        return os.getpid()

    def run(self, start: int, stop: int) -> float:
        mb, total = self.member, 0.0
        for step in range(start, stop):
            mb.act(step)
            mb.store()
            mb.update(step)
            total += mb.reward
        return total

    def act(self, step: int) -> tuple:
        self.member.act(step)
        pending, self.member.pending = self.member.pending, None
        return pending

    def store_update(self, step: int, *pendings: tuple) -> None:
        """evo-shared: every member's step, in member order, then this member's update."""
        mb = self.member
        for writer, pending in enumerate(pendings):
            record_step(mb.replay, mb.prev_idx, writer, pending)
            if writer != mb.index:
                self.received += nbytes(pending)
        mb.update(step)
        self.sum += mb.reward

    def take_sum(self) -> tuple[float, int]:
        out = (self.sum, self.received)
        self.sum, self.received = 0.0, 0
        return out

    def reward(self) -> float:
        return self.member.reward

    def end_generation(self) -> None:
        self.member.reward = 0.0

    def export_parts(self, names: list[str]) -> dict:
        return self.member.export_parts(names)

    def take_parts(self, parts: dict, names: list[str]) -> int:
        """Take ``names`` of another member's exported parts; the bytes taken."""
        if "model" in parts:  # DGN: sub-modules by name (a mutation takes some)
            parts = {k: {n: parts[k][n] for n in names} for k in ("model", "target")}
        self.member.take_parts(parts)
        return nbytes(parts)

    def losses(self) -> list[float]:
        out, self.member.losses = self.member.losses, []
        return out

    def replay_size(self) -> int:
        return self.member.replay.size

    def state(self, with_replay: bool) -> tuple:
        tensors, arrays, meta = self.member.state(with_replay)
        if self.shared:  # a copy links every writer's steps; saved, as in a local run, each its own
            meta["prev_idx"] = {w: idx for w, idx in meta["prev_idx"].items() if int(w) == self.member.index}
        return tensors, arrays, meta

    def load_state(self, tensors: dict, arrays: dict, meta: dict, replay: dict, links: dict) -> None:
        """``replay`` and ``links`` (every writer's newest step): evo-shared's buffer, for this copy."""
        self.member.load_state(tensors, {**arrays, **replay}, meta)
        if self.shared:
            self.member.prev_idx = {int(w): np.array(idx, np.int64) for w, idx in links.items()}


class _RemoteMember(PopulationMember):
    """The driver's copy of a remote member's model, for evaluations and checkpoints."""

    def __init__(self, evo: EvoConfig, i: int, spec) -> None:
        self.cfg, self.spec = member_config(evo, i), spec
        self.model = new_member_model(evo, self.cfg, spec)


class _RayActors:
    """Actors of one class on a cluster, one a member, spread over its nodes; a population
    larger than its CPUs is time-shared (``CPUs / M`` of a CPU each) and says so."""

    def __init__(self, actor_class: type, members: int, address: str | None, log: Callable[[str], None]) -> None:
        self.actors: list = []
        self.ray, self.started = connect(address)
        ray = self.ray
        cpus = float(ray.cluster_resources().get("CPU", 0.0))
        if cpus <= 0:
            self.close()
            raise RayUnavailable(f"the Ray cluster at {address or 'this machine'} has no CPUs to place members on")
        share = min(1.0, cpus / members)
        alive = [n for n in ray.nodes() if n.get("Alive")]
        if share < 1.0:
            log(f"dgn-routing: {members} members on {cpus:g} CPUs of {len(alive)} Ray node(s): time-shared, "
                f"{share:.2f} CPU each")
        self.actor = ray.remote(num_cpus=share, max_restarts=0, scheduling_strategy="SPREAD")(actor_class)

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)
        self.actors = []
        if self.started:
            self.ray.shutdown()
            self.started = False


class RayMembers(_RayActors):
    """The population as Ray actors (the interface of :class:`~dgn_routing.learn.evolution.LocalMembers`)."""

    def __init__(self, evo: EvoConfig, address: str | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        log = log or (lambda msg: print(msg, file=sys.stderr))
        super().__init__(MemberActor, evo.population, address, log)
        ray, m = self.ray, evo.population
        self.evo = evo
        self.spec, self.scenario, self.eval_topo = population_setup(evo)
        self.part_names = ["agents"] if evo.algo == "mapper-a2c" else \
            list(new_member_model(evo, member_config(evo, 0), self.spec).submodules())
        self.log = log
        self.restarts_all: list[dict] = []
        self.actors = [self._new_actor(i) for i in range(m)]
        t0 = time.perf_counter()
        self.nodes = ray.get([a.node.remote() for a in self.actors])
        self.startup_s = time.perf_counter() - t0
        self.bytes_moved = 0
        self.views = {}
        self.generation, self.generation_start, self.stop = 0, 0, 0
        self.snapshots: list[dict | None] = [None] * m  # each member at the last generation's end (driver memory)
        self.restarts: list[dict] = []  # since the last generation row

    def _new_actor(self, i: int):
        # named in the driver's own namespace; a dead actor's name is not free at once
        again = sum(r["member"] == i for r in self.restarts_all)  # incarnations before this one
        return self.actor.options(name=f"dgn-member-{i}" + (f"-{again}" if again else "")).remote(self.evo, i)

    def _restart(self, i: int, step: int) -> None:
        """Member i's actor died: a new one, with the member's weights, target and Adam of the
        last generation's end (its replay, traffic and random stream start afresh)."""
        ray = self.ray
        self.restarts.append({"member": i, "step": step, "from_generation": self.generation})
        self.restarts_all.append(self.restarts[-1])
        self.actors[i] = self._new_actor(i)
        if self.snapshots[i] is not None:
            ray.get(self.actors[i].take_parts.remote(self.snapshots[i], self.parts()))
        self.nodes[i] = ray.get(self.actors[i].node.remote())
        self.log(f"dgn-routing train: member {i}'s actor died at step {step}; restarted from generation "
                 f"{self.generation}")

    def _each(self, call, again=None, which=None) -> list:
        """``call(actor, i)`` (a remote call) for each member (``which``: these), and their values.
        A member whose actor died is restarted, and ``again(actor, i)`` (default: ``call``) asked of the new one."""
        which = list(range(len(self.actors))) if which is None else list(which)
        refs = [call(self.actors[i], i) for i in which]
        out = []
        for i, ref in zip(which, refs):
            try:
                out.append(self.ray.get(ref))
            except self.ray.exceptions.RayActorError:
                self._restart(i, self.stop)
                out.append(self.ray.get((again or call)(self.actors[i], i)))
        return out

    def take_restarts(self) -> list[dict]:
        out, self.restarts = self.restarts, []
        return out

    def parts(self) -> list[str]:
        return self.part_names

    def run(self, start: int, stop: int) -> list[float]:
        self.stop = stop
        if self.evo.algo != "evo-shared":  # a restarted member catches up from the generation's start
            return self._each(lambda a, i: a.run.remote(start, stop),
                              again=lambda a, i: a.run.remote(self.generation_start, stop))
        for step in range(start, stop):  # actors run their calls in order: the driver never waits here
            steps = [a.act.remote(step) for a in self.actors]
            for a in self.actors:
                a.store_update.remote(step, *steps)
        # a member that died: the others skip the steps it never made; it restarts with a fresh copy
        out = self._each(lambda a, i: a.take_sum.remote())
        self.bytes_moved += sum(b for _, b in out)
        return [s for s, _ in out]

    def rewards(self) -> list[float]:
        return self._each(lambda a, i: a.reward.remote())

    def evolve(self, best: int, takes: dict[int, list[str]]) -> None:
        if takes:
            union = sorted({n for names in takes.values() for n in names})
            parts = self._each(lambda a, i: a.export_parts.remote(union), which=[best])[0]
            self.bytes_moved += nbytes(parts)
            parts = self.ray.put(parts)  # into the object store once, read by each taker
            self.bytes_moved += sum(self._each(lambda a, i: a.take_parts.remote(parts, takes[i]), which=takes))
        self._each(lambda a, i: a.end_generation.remote())
        self.snapshots = self._each(lambda a, i: a.export_parts.remote(self.parts()))
        self.bytes_moved += nbytes(self.snapshots)
        self.generation, self.generation_start = self.generation + 1, self.stop

    def losses(self) -> list[float]:
        return [x for part in self._each(lambda a, i: a.losses.remote()) for x in part]

    def member(self, i: int) -> _RemoteMember:
        view = self.views.get(i) or self.views.setdefault(i, _RemoteMember(self.evo, i, self.spec))
        weights = self._each(lambda a, i: a.weights.remote(), which=[i])[0]
        self.bytes_moved += nbytes(weights)
        view.model.load_state_dict(weights)
        return view

    def state(self) -> list[tuple]:
        """Each member's state, as :meth:`LocalMembers.state` gives it (evo-shared: the fullest
        copy of the buffer, in member 0's: a restarted member's copy began afresh)."""
        shared = self.evo.algo == "evo-shared"
        keep = int(np.argmax(self._each(lambda a, i: a.replay_size.remote()))) if shared else 0
        states = self._each(lambda a, i: a.state.remote(not shared or i == keep))
        if keep:
            replay = {k: v for k, v in states[keep][1].items() if k.startswith("replay.")}
            states[0][1].update(replay)
            for k in replay:
                del states[keep][1][k]
        self.bytes_moved += nbytes(states)
        return states

    def load_state(self, states: list[tuple], generation: int, step: int) -> None:
        """Every actor as :meth:`state` (or a local run) saved it at the end of ``generation``."""
        replay, links = {}, {}
        if self.evo.algo == "evo-shared":
            replay = {k: v for k, v in states[0][1].items() if k.startswith("replay.")}
            links = {w: idx for st in states for w, idx in st[2]["prev_idx"].items()}
        replay_ref = self.ray.put(replay)  # into the object store once, read by each actor
        self._each(lambda a, i: a.load_state.remote(states[i][0], {k: v for k, v in states[i][1].items()
                                                                   if not k.startswith("replay.") or not replay},
                                                    states[i][2], replay_ref, links))
        self.bytes_moved += nbytes(states)
        self.snapshots = self._each(lambda a, i: a.export_parts.remote(self.parts()))
        self.generation, self.generation_start, self.stop = generation, step, step


class OnlineMemberActor(_InWorker):
    """One member of the ROS trainer's population (``trainer_backend: ray``) in a Ray worker:
    a learner that starts from the deployed model, and its own copy of the shared buffer."""

    def __init__(self, base: dict, model_config, spec, cfg, seed) -> None:
        torch.set_num_threads(1)
        model = RoutingQNet(model_config)
        model.load_state_dict(base)
        self.spec = spec
        self.here = OnlineLearners(model, spec, cfg, 1, seed)
        self.learner = self.here.learners[0]
        self.model = self.learner.model

    def train(self, records: list[tuple], rounds: int) -> list[float]:
        """Add the ticks recorded since the last call (each with its link flag), then ``rounds`` rounds."""
        for record, link in records:
            self.here.add(record, link)
        self.here.rounds(rounds)
        return self.here.take_losses()

    def fitness(self, topology, scenario, steps: int, seed: int) -> float:
        return fitness(self.model, self.spec, topology, scenario, steps, seed)

    def export_parts(self) -> dict:
        return self.learner.export_parts()

    def take_parts(self, parts: dict) -> int:
        self.learner.take_parts(parts)
        return nbytes(parts)


class RayOnlinePopulation(_RayActors):
    """The ROS trainer's members as Ray actors (the interface of
    :class:`~dgn_routing.learn.online.OnlinePopulation`). Each tick's record goes to every
    actor's copy of the buffer, batched: one call an actor per ``train``, through the object
    store once. An actor that dies ends the trainer with the error (``respawn`` restarts it
    from its last checkpoint, as any trainer)."""

    def __init__(self, base: RoutingQNet, spec, cfg, members: int, seed, address: str | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        super().__init__(OnlineMemberActor, members, address, log or (lambda msg: print(msg, file=sys.stderr)))
        ray = self.ray
        base_ref = ray.put(copy_weights(base))
        self.actors = [self.actor.remote(base_ref, base.config, spec, cfg, [*seed, i]) for i in range(members)]
        self.nodes = ray.get([a.node.remote() for a in self.actors])
        self.spec, self.capacity = spec, cfg.buffer_size
        self.view = RoutingQNet(base.config)
        self.batch: list[tuple] = []
        self.inflight: list = []
        self.losses: list[float] = []
        self.added, self.bytes_moved = 0, 0

    @property
    def records(self) -> int:
        return min(self.added, self.capacity)

    def add(self, record: tuple, link: bool) -> None:
        self.batch.append((record, link))
        self.added += 1

    def busy(self) -> bool:
        if not self.inflight:
            return False
        ready, _ = self.ray.wait(self.inflight, num_returns=len(self.inflight), timeout=0)
        if len(ready) < len(self.inflight):
            return True
        for losses in self.ray.get(self.inflight):  # (an actor's death is raised here)
            self.losses.extend(losses)
        self.inflight = []
        return False

    def train(self, owed: int) -> int:
        if owed <= 0 or self.busy():
            return 0
        rounds = min(owed, ROUNDS_PER_CALL)
        self.bytes_moved += nbytes(self.batch) * len(self.actors)
        batch, self.batch = self.ray.put(self.batch), []
        self.inflight = [a.train.remote(batch, rounds) for a in self.actors]
        return rounds

    def _settle(self) -> None:
        while self.busy():
            self.ray.wait(self.inflight, num_returns=len(self.inflight))

    def take_losses(self) -> list[float]:
        out, self.losses = self.losses, []
        return out

    def fitness(self, topology, scenario, steps: int, seed: int) -> list[float]:
        self._settle()
        return self.ray.get([a.fitness.remote(topology, scenario, steps, seed) for a in self.actors])

    def evolve(self, best: int, copies: list[int]) -> None:
        if copies:
            parts = self.actors[best].export_parts.remote()  # stays in the object store; each taker reads it
            self.bytes_moved += sum(self.ray.get([self.actors[i].take_parts.remote(parts) for i in copies]))

    def model(self, i: int) -> RoutingQNet:
        weights = self.ray.get(self.actors[i].weights.remote())
        self.bytes_moved += nbytes(weights)
        self.view.load_state_dict(weights)
        return self.view
