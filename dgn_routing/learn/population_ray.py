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
"""

from __future__ import annotations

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

__all__ = ["RayUnavailable", "RayMembers", "MemberActor", "connect"]

CONNECT_TIMEOUT_S = 10.0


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
    """Ray, connected: to the cluster at ``address`` (HOST:PORT of its head), or to a new
    one on this machine. An address where nothing answers within ``CONNECT_TIMEOUT_S`` is
    an error that names it (Ray itself would wait on it for minutes)."""
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailable("--backend ray needs Ray, which is not installed: pip install 'dgn_routing[ray]'") \
            from exc
    if ray.is_initialized():
        return ray, False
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
    return ray, True


class MemberActor:
    """One member in a Ray worker process (wrapped by ``ray.remote`` in :class:`RayMembers`)."""

    def __init__(self, evo: EvoConfig, index: int) -> None:
        torch.set_num_threads(1)
        spec, scenario, _ = population_setup(evo)
        self.member = build_member(evo, index, spec, scenario)  # evo-shared: its replay is this copy
        self.sum = 0.0  # sum over this stretch's steps of the generation's reward so far
        self.received = 0  # bytes of other members' steps added to the copy of the shared buffer

    def node(self) -> str:
        import ray

        return ray.get_runtime_context().get_node_id()

    def pid(self) -> int:
        import os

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

    def weights(self) -> dict:
        return {k: v.detach().clone() for k, v in self.member.model.state_dict().items()}


class _RemoteMember(PopulationMember):
    """The driver's copy of a remote member's model, for evaluations and checkpoints."""

    def __init__(self, evo: EvoConfig, i: int, spec) -> None:
        self.cfg, self.spec = member_config(evo, i), spec
        self.model = new_member_model(evo, self.cfg, spec)


class RayMembers:
    """The population as Ray actors (the interface of :class:`~dgn_routing.learn.evolution.LocalMembers`)."""

    def __init__(self, evo: EvoConfig, address: str | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        log = log or (lambda msg: print(msg, file=sys.stderr))
        self.ray, self.started = connect(address)
        ray, m = self.ray, evo.population
        self.evo = evo
        self.spec, self.scenario, self.eval_topo = population_setup(evo)
        self.part_names = ["agents"] if evo.algo == "mapper-a2c" else \
            list(new_member_model(evo, member_config(evo, 0), self.spec).submodules())
        cpus = float(ray.cluster_resources().get("CPU", 0.0))
        if cpus <= 0:
            self.close()
            raise RayUnavailable(f"the Ray cluster at {address or 'this machine'} has no CPUs to place members on")
        share = min(1.0, cpus / m)
        alive = [n for n in ray.nodes() if n.get("Alive")]
        if share < 1.0:
            log(f"dgn-routing train: {m} members on {cpus:g} CPUs of {len(alive)} Ray node(s): time-shared, "
                f"{share:.2f} CPU each")
        self.log = log
        self.actor = ray.remote(num_cpus=share, max_restarts=0, scheduling_strategy="SPREAD")(MemberActor)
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

    def close(self) -> None:
        for a in getattr(self, "actors", []):
            self.ray.kill(a)
        self.actors = []
        if self.started:
            self.ray.shutdown()
            self.started = False
