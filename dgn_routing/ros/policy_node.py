"""Policy node: DGN inference for routers' local neighbourhood requests, live weight swaps.

- Requests that have arrived when a callback ends (each with one or more routers' tables,
  the ones still in the subscription taken too) are answered from
  one forward pass over all their tables joined as one network (each row attends only to
  its own table's rows, so nothing mixes and nothing is padded), run in NumPy on the
  weights copied out (:mod:`dgn_routing.learn.inference`: torch's values, less per-operation
  overhead; the node never imports torch). The node keeps no state between requests, so several instances give identical
  answers. With ``policy_colocated`` a router process holds one and calls :meth:`actions_for`.
- Weights: a :class:`WeightsBroadcast` on ``/dgn/weights`` (reliable, transient-local:
  a node that starts late gets the latest) or a ``/dgn/swap_policy`` service call with a
  checkpoint name. Each swap is validated (safetensors only, never pickle; content hash;
  observation spec and model sizes equal to the running ones; shapes; finite values) and
  logged with its version; a rejected one keeps the policy in force and says why. A swap
  happens between two batches (one executor thread), so no request is dropped or
  answered half by one policy and half by another. One node, the keeper (``--keeper``:
  the launcher's ``policy_0``, or the co-located policy of the process with router 0),
  serves the swap service and broadcasts (latched) what it swaps to, once; every policy
  node follows it from the weights topic. Only the keeper serves it because every server
  of a ROS service takes each request: with a server in each of 20 processes, one swap was
  20 broadcasts. The keeper also re-broadcasts what it takes from others (the trainer's
  generations) and what it restores after a restart, so the latest weights outlive the
  node that first had them; the others never re-broadcast.
- Authority (:mod:`dgn_routing.protocol.authority`): a broadcast is taken only if it is signed by a
  key the network trusts for weights (the trainer) or swaps (the operator), for this
  network, and newer than the running version; a swap request only if the operator
  signed its weights. The signature is checked before anything else; a rejection is
  counted, logged once per signer and reported on ``/dgn/faults``, and nothing changes.
- Restart: with ``--state DIR`` every accepted swap is also written there (atomically);
  a restarted node starts from it, validated (signature included) like any swap, and then takes anything newer
  from the latched topic. So a killed policy node comes back with the latest weights.

    python -m dgn_routing.ros.policy_node --config NET.yaml [--name policy_0] [--state DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
from dgn_routing_msgs.msg import FaultEvent, InferenceRequest, InferenceResponse, WeightsBroadcast
from dgn_routing_msgs.srv import SwapPolicy
from rclpy.node import Node

from ..core.files import CheckpointError, atomic_write_files, checkpoint_paths
from ..core.observation import ObsSpec, compatible, embed
from ..learn.inference import ServedPolicy, load_served_policy
from ..learn.registry import resolve_checkpoint
from ..learn.weights import weights_from_bytes
from ..protocol.authority import Signer, Trust, weights_payload
from .common import (
    ANSWERS,
    LATCHED,
    RELIABLE,
    SERVICE_SWAP,
    TOPIC_FAULTS,
    TOPIC_REQUEST,
    TOPIC_WEIGHTS,
    WEIGHTS_READER,
    BadMessageLog,
    declare_read_only,
    greeting_id,
    init_ros,
    response_topic,
    spin,
    subscribe,
)
from .convert import SCHEMA_VERSION, BadMessage, RequestRows, request_rows
from .params import config_from_args, guarded, load_network_params

__all__ = ["PolicyNode", "PolicyServer", "main", "weights_message"]


def weights_message(checkpoint: str, version: int, network: str = "", signer: Signer | None = None,
                    name: str | None = None) -> WeightsBroadcast:
    """A checkpoint (shipped name or path) as a weights broadcast for ``network``, signed by
    ``signer`` (unsigned without one); ``name`` defaults to ``dgn:<checkpoint>``."""
    weights, sidecar = checkpoint_paths(resolve_checkpoint(checkpoint))
    msg = WeightsBroadcast(schema_version=SCHEMA_VERSION, version=version, name=name or f"dgn:{checkpoint}",
                           sidecar_json=sidecar.read_text(), safetensors=weights.read_bytes(), network=network)
    return sign_weights(msg, signer) if signer is not None else msg


def sign_weights(msg: WeightsBroadcast, signer: Signer) -> WeightsBroadcast:
    """Set the content hash, the signer and the signature over what the message says."""
    data = bytes(msg.safetensors)
    msg.sha256 = hashlib.sha256(data).hexdigest()
    msg.signer = signer.key_id
    msg.signature = signer.sign(weights_payload(msg.network, msg.name, int(msg.version), data, msg.sidecar_json))
    return msg


def weights_authority(msg: WeightsBroadcast, trust: Trust, rights: tuple[str, ...], network: str) -> str:
    """'' if a key trusted for ``rights`` signed this broadcast, for this network; else why not."""
    payload = weights_payload(msg.network, msg.name, int(msg.version), bytes(msg.safetensors), msg.sidecar_json)
    why = trust.check(rights, msg.signer, bytes(msg.signature), payload)
    if not why and msg.network != network:
        why = f"signed for network {msg.network!r}, this is {network!r}"
    return why


def join_tables(requests: list[RequestRows]):
    """Requests' tables as one network: ``(features, neighbours, neighbour_mask,
    action_mask, rows)``, neighbour indices shifted to each table's place (so each row
    attends only to its own table's rows) and ``rows`` the routers' own packets, each
    table's first rows, where Q is asked for (the other rows are context)."""
    sizes = np.concatenate([r.rows for r in requests])
    starts = np.cumsum(sizes) - sizes
    local = np.concatenate([r.neighbours for r in requests])
    nmask = local >= 0
    nbrs = np.where(nmask, local + np.repeat(starts, sizes)[:, None], 0)
    own = np.concatenate([r.own for r in requests])
    ends = np.cumsum(own)
    rows = np.arange(int(ends[-1])) + np.repeat(starts - (ends - own), own)
    return (np.concatenate([r.features for r in requests]), nbrs, nmask,
            np.concatenate([r.action_mask for r in requests]), rows)


def one_row_per_packet(features, neighbours, neighbour_mask, action_mask, rows, packets, shared_columns: int):
    """Joined tables (:func:`join_tables`' arrays) with each packet's rows made
    one: the same values at every row, since a packet's row is its holder's wherever it is
    copied, and the pass at the distinct packets costs a fraction (20 routers of dgn20 hold
    about 290 rows of 40 packets). ``packets``: each row's packet and tick as one number;
    ``shared_columns``: the columns that every copy of a row holds alike (the relation codes
    after them are the receiver's, and a two-hop copy has none). The copy kept is one with
    the most neighbours (a two-hop copy has no neighbourhood). None where two copies of a
    packet disagree (features, action mask, or a neighbourhood where both have one): the
    tables are then joined as they are.

    Returns ``(features, neighbours, neighbour_mask, action_mask, rows)`` over the packets."""
    n = len(packets)
    has = neighbour_mask.sum(1)
    order = np.lexsort((-has, packets))
    sorted_keys = packets[order]
    first = np.ones(n, bool)
    first[1:] = sorted_keys[1:] != sorted_keys[:-1]
    kept = order[first]  # each packet's copy, in packet order
    packet_of = np.empty(n, np.int64)
    packet_of[order] = np.cumsum(first) - 1  # each row's packet (index into kept)
    copy = kept[packet_of]
    if not (np.array_equal(features[:, :shared_columns], features[copy, :shared_columns])
            and np.array_equal(action_mask, action_mask[copy])):
        return None
    neighbour_packets = np.where(neighbour_mask, packet_of[neighbours], -1)
    with_neighbours = has > 0
    if not np.array_equal(neighbour_packets[with_neighbours], neighbour_packets[copy[with_neighbours]]):
        return None
    return (features[kept], np.where(neighbour_mask[kept], neighbour_packets[kept], 0), neighbour_mask[kept],
            action_mask[kept], packet_of[rows])


class PolicyServer:
    """A policy node's work on the node it is given: its own :class:`PolicyNode`, or a
    router process's one node (``policy_colocated``), so that process keeps one node."""

    def __init__(self, node: Node, policy: str, topology, request_spec: ObsSpec, state: Path | None = None,
                 serve_requests: bool = True, trust: Trust | None = None, keeper: bool = False) -> None:
        """``request_spec``: what the routers send (``NetworkParams.obs_spec``: the topology's
        degree; a model built for a higher degree gets the same observations with zero extra
        slots, observation.embed). ``serve_requests=False``: a policy in the routers' own
        process (``policy_colocated``), asked by direct calls of :meth:`actions_for`: no
        request topic, no answer topics; its weights and swap service are those of any policy
        node. ``trust``: the keys whose
        weights and swaps it takes (none: it takes none). ``keeper``: this node serves swaps
        and re-broadcasts the weights it takes from others and restores (see the module's
        docstring)."""
        self.node = node
        self.topology = topology
        self.request_spec = request_spec
        self.policy = load_served_policy(policy[4:] if policy.startswith("dgn:") else policy, topology)
        problem = compatible(self.request_spec, self.policy.spec)
        if problem:
            raise CheckpointError(f"{policy}: {problem}")
        self.policy_name = policy
        self.sha = self.policy.sidecar.get("sha256", "")
        self.version = 1
        self.bad = BadMessageLog(self.node.get_logger())
        self.trust = trust or Trust()
        self.rejected = 0  # broadcasts and swap requests refused for their authority
        self.fault_pub = self.node.create_publisher(FaultEvent, TOPIC_FAULTS, RELIABLE)
        self.queue: list[InferenceRequest] = []
        self.pubs: list = []
        if serve_requests:  # one answers topic per router (created now: matched before the first request)
            from rclpy.event_handler import PublisherEventCallbacks

            self.greeting = greeting_id(self.node.get_fully_qualified_name())
            self.pubs = [self.node.create_publisher(
                InferenceResponse, response_topic(r), ANSWERS,
                event_callbacks=PublisherEventCallbacks(matched=lambda e, r=r: self._greet(r, e)))
                for r in range(topology.n_routers)]
            self.request_sub = subscribe(node, InferenceRequest, TOPIC_REQUEST, self._on_request, RELIABLE, self.bad,
                                         versioned=False)  # request_rows checks, and the answer says why
        self.weights_pub = self.node.create_publisher(WeightsBroadcast, TOPIC_WEIGHTS, LATCHED)
        subscribe(node, WeightsBroadcast, TOPIC_WEIGHTS, self._on_weights, WEIGHTS_READER, self.bad,
                  sender=lambda m: m.name)
        if keeper:  # one server: every server of a service takes each request, and each would broadcast it
            self.node.create_service(SwapPolicy, SERVICE_SWAP, self._on_swap)
        self.swaps: list[dict] = []  # every swap tried: version, name, accepted, reason
        self.answered = 0
        self.batches = 0
        self.unmerged = 0  # co-located batches whose packets' copies disagreed: joined as they were
        self.state = state
        self.keeper = keeper
        if state is not None and (state / "swap.json").is_file():
            self._restore(state)
        self._warm_up()
        self.node.get_logger().info(f"serving {self.policy_name} (version {self.version}, sha256 {self.sha[:12]})")

    def _restore(self, state: Path) -> None:
        try:
            swap = json.loads((state / "swap.json").read_text())
            msg = WeightsBroadcast(schema_version=SCHEMA_VERSION, version=int(swap["version"]), name=str(swap["name"]),
                                   sha256=str(swap["sha256"]), sidecar_json=(state / "weights.json").read_text(),
                                   safetensors=(state / "weights.safetensors").read_bytes(),
                                   network=str(swap["network"]), signer=str(swap["signer"]),
                                   signature=bytes.fromhex(swap["signature"]))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self.node.get_logger().warning(f"not restoring {state}: {type(exc).__name__}: {exc}")
            return
        why = weights_authority(msg, self.trust, ("weights", "swaps"), self.topology.name)
        if why:  # a state folder is no more trusted than the wire
            self.node.get_logger().warning(f"not restoring {state}: {why}")
            return
        name, version = msg.name, int(msg.version)
        if self.try_swap(bytes(msg.safetensors), msg.sidecar_json, msg.sha256, name, version, persist=None)[0]:
            self.node.get_logger().info(f"restored {name} v{version} from {state}")
            if self.keeper:  # latched again: its first publisher may be gone
                self.weights_pub.publish(msg)

    def _persist(self, msg: WeightsBroadcast) -> None:
        if self.state is None:
            return
        swap = json.dumps({"name": msg.name, "version": int(msg.version), "sha256": msg.sha256, "network": msg.network,
                           "signer": msg.signer, "signature": bytes(msg.signature).hex()}).encode()
        atomic_write_files({self.state / "weights.safetensors": bytes(msg.safetensors),
                            self.state / "weights.json": msg.sidecar_json.encode(), self.state / "swap.json": swap})

    def _warm_up(self) -> None:
        """One forward pass before the first request: a first call is slower (BLAS's first
        product), and the routers' first decisions must not miss the deadline."""
        spec = self.policy.spec
        self._actions(np.zeros((8, spec.n_features), np.float32), np.zeros((8, spec.neighbours), np.int64),
                      np.zeros((8, spec.neighbours), bool), np.ones((8, spec.n_actions), bool), np.arange(8))

    # ------------------------------------------------------------------ inference

    def _on_request(self, msg: InferenceRequest) -> None:
        self.queue.append(msg)

    def flush(self) -> None:
        """(After each turn of the spin loop, which has taken every message that was ready)
        answer every request that has arrived, in one batch: requests that came together
        share a forward pass, and none waits for a timer (a 0.5 ms flush timer cost about
        1 ms a request here)."""
        if not self.queue:
            return
        batch, self.queue = self.queue, []
        spec = self.request_spec
        requests = []  # (msg, its tables' rows)
        for msg in batch:
            try:
                requests.append((msg, request_rows(msg, spec.n_features, spec.neighbours, spec.n_actions,
                                                   self.topology.n_routers,
                                                   spec.relations_start if spec.relations else None)))
            except BadMessage as exc:
                self.bad.drop(getattr(msg, "router", "?"), TOPIC_REQUEST, str(exc))
                self._respond(msg, b"", error=str(exc))
        if not requests:
            return
        # the requests passed request_rows: a forward pass that fails is a bug, and ends the
        # process (the routers fall back meanwhile; respawn restarts it)
        answers = self.actions_for([r for _, r in requests])
        for (msg, _), actions in zip(requests, answers):  # its routers' own packets' actions, in its order
            self._respond(msg, actions.tobytes())

    def actions_for(self, requests: list[RequestRows]) -> list[np.ndarray]:
        """Greedy actions (uint8) of each request's own packets, from one forward pass over
        all their tables joined as one network (neighbour indices shifted to each table's
        place): the same attention as table by table, with no padding rows."""
        spec, model_spec = self.request_spec, self.policy.spec
        joined = join_tables(requests)
        if all(r.packets is not None for r in requests):
            merged = one_row_per_packet(*joined, np.concatenate([r.packets for r in requests]),
                                        spec.relations_start if spec.relations else spec.n_features)
            if merged is None:
                self.unmerged += 1
            else:
                joined = merged
        feats, nbrs, nmask, amask, rows = joined
        feats, amask = embed(feats[None], amask[None], spec, model_spec)
        actions = self._actions(feats[0], nbrs, nmask, amask[0], rows)
        self.batches += 1
        bounds = np.cumsum([int(r.own.sum()) for r in requests])[:-1]
        return np.split(actions, bounds)

    def _actions(self, features, neighbours, neighbour_mask, action_mask, rows) -> np.ndarray:
        """Greedy actions of the packets ``rows`` of one joined network."""
        if len(rows) == 0:  # no own packet asked about (a router sends none; a stranger might)
            return np.zeros(0, np.uint8)
        q = self.policy.numpy_net.q_rows(features, neighbours, neighbour_mask, action_mask, rows)
        return q.argmax(-1).astype(np.uint8)

    def _greet(self, router: int, event) -> None:
        """This node's writer of ``router``'s answers has matched a reader (a router process
        that starts, or starts again): an answer about nothing, with this node's greeting id,
        tells that process its answers reach it (matched as seen from here, which its own
        view of the graph cannot tell). Latched, so a reader that matches later gets it too.
        Any event while a reader is matched greets: the EventsExecutor reports a match made
        before this node was spun (a process that started first) with a change of 0."""
        if event.current_count > 0:
            self.pubs[router].publish(InferenceResponse(
                schema_version=SCHEMA_VERSION, request_id=self.greeting, router=router, tick=0, actions=b"",
                policy_name=self.policy_name, policy_version=self.version, policy_sha256=self.sha, error=""))

    def _respond(self, msg: InferenceRequest, actions: bytes, error: str = "") -> None:
        router = getattr(msg, "router", -1)
        if not 0 <= router < len(self.pubs):  # no such router: nobody to answer (counted as bad already)
            return
        self.answered += 1
        self.pubs[router].publish(InferenceResponse(schema_version=SCHEMA_VERSION, request_id=msg.request_id,
                                                    router=msg.router, tick=msg.tick, actions=actions,
                                                    policy_name=self.policy_name, policy_version=self.version,
                                                    policy_sha256=self.sha, error=error))

    # ------------------------------------------------------------------ swaps

    def try_swap(self, data: bytes, sidecar_json: str, sha256: str, name: str, version: int,
                 persist: WeightsBroadcast | None = None) -> tuple[bool, str]:
        """Validate and swap in; (accepted, reason). The old policy stays on any problem.
        ``persist``: the (signed) message, kept in the state folder once accepted."""
        try:
            if hashlib.sha256(data).hexdigest() != sha256:
                raise CheckpointError("content hash does not match the announced sha256")
            try:
                sidecar = json.loads(sidecar_json)
            except json.JSONDecodeError as exc:
                raise CheckpointError(f"sidecar is not JSON ({exc.msg})") from None
            config, spec, sidecar, weights = weights_from_bytes(data, sidecar, name, require_hash=True)
            problem = compatible(self.request_spec, spec)
            if problem:
                raise CheckpointError(f"observation spec does not fit the network: {problem}")
        except CheckpointError as exc:
            reason = str(exc)
            self.swaps.append({"version": version, "name": name, "accepted": False, "reason": reason})
            self.node.get_logger().warning(f"rejected weights {name} v{version}: {reason}; keeping {self.policy_name} "
                                      f"v{self.version}")
            return False, reason
        self.policy = ServedPolicy(config, spec.fitted(self.request_spec.max_degree), name, sidecar, weights)
        self.policy_name, self.version, self.sha = name, version, sha256
        self.swaps.append({"version": version, "name": name, "accepted": True, "reason": ""})
        self.node.get_logger().info(f"swapped to {name} v{version} (sha256 {sha256[:12]})")
        if persist is not None:
            self._persist(persist)
        return True, f"swapped to {name} v{version}"

    def _refuse(self, msg: WeightsBroadcast, topic: str, why: str) -> str:
        """Count, log once per signer, report on /dgn/faults; nothing else changes."""
        self.rejected += 1
        self.bad.drop(msg.signer or "(unsigned)", topic, f"{msg.name} v{msg.version} refused: {why}")
        self.fault_pub.publish(FaultEvent(schema_version=SCHEMA_VERSION, kind="unauthorized", router=-1, link=-1,
                                          reason=f"{self.node.get_name()}: {topic}: {msg.name} v{msg.version}: {why}",
                                          count=self.rejected))
        return why

    def _on_weights(self, msg: WeightsBroadcast) -> None:
        why = weights_authority(msg, self.trust, ("weights", "swaps"), self.topology.name)
        if why:
            self._refuse(msg, TOPIC_WEIGHTS, why)
            return
        if msg.version == self.version and msg.sha256 == self.sha:
            return  # our own broadcast, or the one we run (an older version is a replay, whatever its bytes)
        if msg.version <= self.version:  # a replay, or one overtaken by a newer one
            self.node.get_logger().warning(f"ignored weights {msg.name} v{msg.version}: not newer than v{self.version}")
            return
        accepted = self.try_swap(bytes(msg.safetensors), msg.sidecar_json, msg.sha256, msg.name, int(msg.version),
                                 msg)[0]
        if accepted and self.keeper:
            self.weights_pub.publish(msg)  # latched here too: it outlives its first publisher

    def _on_swap(self, request, response):
        msg = request.weights
        response.network = self.topology.name
        if not msg.name:  # a question: what to sign next
            response.ok, response.message, response.version = True, "running version", self.version
            return response
        why = weights_authority(msg, self.trust, ("swaps",), self.topology.name)
        if not why and msg.version <= self.version:
            why = f"version {msg.version} is not newer than the running v{self.version}"
        if why:
            response.ok, response.message, response.version = False, self._refuse(msg, SERVICE_SWAP, why), self.version
            return response
        ok, reason = self.try_swap(bytes(msg.safetensors), msg.sidecar_json, msg.sha256, msg.name, int(msg.version),
                                   msg)
        if ok:
            self.weights_pub.publish(msg)  # every other policy node follows
        response.ok, response.message, response.version = ok, reason, self.version
        return response


class PolicyNode(Node, PolicyServer):
    """A policy node of its own (``parameters``: the network's, declared read-only)."""

    def __init__(self, name: str, policy: str, topology, request_spec: ObsSpec, state: Path | None = None,
                 serve_requests: bool = True, trust: Trust | None = None, keeper: bool = False,
                 parameters=None) -> None:
        Node.__init__(self, name, start_parameter_services=parameters is not None)
        if parameters is not None:
            declare_read_only(self, parameters)
        PolicyServer.__init__(self, self, policy, topology, request_spec, state, serve_requests, trust, keeper)


@guarded
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="dgn_routing policy node")
    ap.add_argument("--config", help="the network parameters file (or --ros-args --params-file FILE)")
    ap.add_argument("--name", default="dgn_policy")
    ap.add_argument("--state", help="folder that keeps the latest accepted weights across a restart")
    ap.add_argument("--keeper", action="store_true",
                    help="serve swaps and keep the latest weights latched (one node of a network)")
    args, ros_args = ap.parse_known_args(argv)
    params = load_network_params(config_from_args(args.config, ros_args))
    topo = params.validate()
    if not params.policy.startswith("dgn:"):
        print(f"policy {params.policy!r} needs no policy node", file=sys.stderr)
        return 2
    init_ros(ros_args)
    node = PolicyNode(args.name, params.policy, topo, params.obs_spec(topo), Path(args.state) if args.state else None,
                      trust=params.trust(), keeper=args.keeper, parameters=params)
    spin([node], after_callback=node.flush)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
