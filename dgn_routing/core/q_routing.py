"""Q-routing (Boyan & Littman, NIPS 1993/1994): the classic decentralized, router-level,
tabular learner, on the same simulator.

Router x keeps ``Q[x, d, k]``: its estimate of the steps a packet for d still needs if x
sends it on link slot k. A packet at x picks ``argmin_k Q[x, d, k]``. When x sends a packet
to neighbour y over a link of length L, after it waited q steps at x, x updates

    Q[x, d, k] += eta * (q + (L + 1) + t - Q[x, d, k]),  t = min_z Q[y, d, z] (0 if y == d)

(L + 1: the hop's cost in this simulator). The estimate t is y's own, which a router
would send back to x; nothing else is shared. Tables start from the shortest-path
estimates (a standard warm start; with zeros Q-routing takes long to leave its first
routes). Learning is online, as in the paper: the policy keeps learning while it routes.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from .files import CheckpointError, atomic_write_bytes, checkpoint_paths
from .observation import Observation
from .rollout import run_policy
from .sim import BatchedRoutingSim, Scenario, StepResult
from .topology import Topology, all_pairs_shortest

__all__ = ["QRoutingPolicy", "load_q_policy", "save_q_table", "topology_fingerprint"]

BIG = 1e6


def topology_fingerprint(topology: Topology) -> str:
    h = hashlib.sha256(topology.edges.tobytes() + topology.lengths.tobytes())
    return h.hexdigest()[:16]


class QRoutingPolicy:
    ignores_capacity = False

    def __init__(self, topology: Topology, q: np.ndarray | None = None, eta: float = 0.5, learn: bool = True,
                 epsilon: float = 0.0, name: str = "q-routing") -> None:
        self.topology, self.eta, self.learn, self.epsilon, self.name = topology, eta, learn, epsilon, name
        t = topology
        valid = t.link_of >= 0
        if q is None:
            hop = np.where(valid, t.lengths[np.maximum(t.link_of, 0)] + 1, 0)  # (R, D)
            # steps via slot k: hop cost, then the far end's shortest estimate (hops cost +1 each)
            q = hop[:, None, :] + _steps_estimate(t)[np.maximum(t.nbr_of, 0)].transpose(0, 2, 1)
        self.q = np.where(valid[:, None, :], q, BIG).astype(np.float64)
        self._ready_since: np.ndarray | None = None
        self._was_at_router: np.ndarray | None = None
        self._before: tuple | None = None

    def act(self, obs: Observation, rng: np.random.Generator) -> np.ndarray:
        node, target = obs.node, obs.target
        a = 1 + np.argmin(self.q[node, target], axis=-1)
        if self.epsilon:
            explore = rng.random(a.shape) < self.epsilon
            a = np.where(explore, 1 + (rng.random(a.shape) * obs.degree).astype(np.int64), a)
        a = np.where(node == target, 0, a)
        return a

    def before_step(self, sim: BatchedRoutingSim) -> None:
        """Remember where each packet is before the step (the learner's local view)."""
        if self._ready_since is None or self._ready_since.shape != sim.node.shape:
            self._ready_since = np.full(sim.node.shape, sim.t + 1)
        self._before = (sim.node.copy(), sim.remaining.copy(), sim.target.copy(), sim.packet_id.copy())

    def after_step(self, sim: BatchedRoutingSim, result: StepResult) -> None:
        if not self.learn or self._before is None:
            return
        node0, rem0, target0, pid0 = self._before
        t = sim.t
        topo = self.topology
        same = sim.packet_id == pid0
        # sent this step: was ready at a router, is now on a link (under the dispatch rule a
        # packet credited on its last hop is replaced at once and teaches nothing here)
        sent = same & (rem0 == 0) & (sim.remaining > 0)
        bi, pi = np.nonzero(sent)
        if bi.size:
            x, d, y = node0[bi, pi], target0[bi, pi], sim.node[bi, pi]
            link = sim.link[bi, pi]
            k = np.argmax(topo.link_of[x] == link[:, None], axis=1)
            wait = t - self._ready_since[bi, pi]
            est = np.where(y == d, 0.0, self.q[y, d].min(axis=-1))
            sample = wait + topo.lengths[link] + 1 + est
            np.add.at(self.q, (x, d, k), self.eta * (sample - self.q[x, d, k]))
        # packets that arrived this step are ready from the next one; new packets too
        arrived = same & (rem0 > 0) & (sim.remaining == 0)
        self._ready_since[arrived] = t + 1
        self._ready_since[~same] = t + 1


def _steps_estimate(topo: Topology) -> np.ndarray:
    """Shortest delivery time in steps counting each hop as length + 1."""
    return all_pairs_shortest(topo.n_routers, topo.edges, (topo.lengths + 1).astype(np.float64), BIG)


def save_q_table(path: str | Path, policy: QRoutingPolicy, meta: dict) -> Path:
    weights, sidecar = checkpoint_paths(path)
    data = st_save({"q": np.ascontiguousarray(policy.q, dtype=np.float32)})
    atomic_write_bytes(weights, data)
    side = {"format": "dgn_routing.q_routing", "format_version": 1, "topology": policy.topology.name,
            "topology_fingerprint": topology_fingerprint(policy.topology), "eta": policy.eta,
            "sha256": hashlib.sha256(data).hexdigest(), **meta}
    atomic_write_bytes(sidecar, (json.dumps(side, indent=2) + "\n").encode())
    return weights


def load_q_policy(name: str, topology: Topology) -> QRoutingPolicy:
    """``q-routing`` (shortest-path warm start) or ``q-routing:<checkpoint>``; both keep
    learning online."""
    if not name:
        return QRoutingPolicy(topology)
    weights, sidecar = checkpoint_paths(name)
    if not weights.is_file():
        raise CheckpointError(f"checkpoint not found: {weights}")
    if not sidecar.is_file():
        raise CheckpointError(f"{weights.name}: its sidecar {sidecar.name} is missing")
    meta = json.loads(sidecar.read_text())
    data = weights.read_bytes()
    if meta.get("sha256") != hashlib.sha256(data).hexdigest():
        raise CheckpointError(f"{weights.name}: content does not match the hash in its sidecar")
    if meta.get("topology_fingerprint") != topology_fingerprint(topology):
        raise CheckpointError(f"{weights.name}: a Q table for {meta.get('topology')}, not for {topology.name}")
    try:  # (never pickle)
        q = st_load(data)["q"].astype(np.float64)
    except (SafetensorError, Exception) as exc:  # the parser raises several types on garbage
        raise CheckpointError(f"{weights.name}: not a safetensors file ({type(exc).__name__})") from None
    shape = (topology.n_routers, topology.n_routers, topology.max_degree)
    if q.shape != shape:
        raise CheckpointError(f"{weights.name}: Q table of shape {q.shape}, the topology needs {shape}")
    if not np.isfinite(q).all():
        raise CheckpointError(f"{weights.name}: Q table contains NaN or infinite values")
    return QRoutingPolicy(topology, q=q, eta=float(meta.get("eta", 0.5)), name=f"q-routing:{name}")


def train_q_routing(topology: Topology, packets: int, steps: int, envs: int, seed: int, out: str | Path,
                    eta: float = 0.5, epsilon: float = 0.05, eval_steps: int = 800, eval_seed: int = 1_000_003) -> dict:
    """Route (and learn) for ``steps`` steps on ``envs`` networks with a little exploration,
    then evaluate the table on held-out seeds (still learning online, as Q-routing does)
    and save it as ``out/final``."""
    out = Path(out)
    policy = QRoutingPolicy(topology, eta=eta, epsilon=epsilon)
    run_policy(topology, Scenario(packets), policy, steps, 0, envs, seed)
    trained = QRoutingPolicy(topology, q=policy.q.copy(), eta=eta)
    ev = run_policy(topology, Scenario(packets), trained, eval_steps, eval_steps // 5, 4, eval_seed).as_dict()
    meta = {"algo": "q-routing", "training": {"steps": steps, "env_steps": steps * envs, "seed": seed,
                                              "epsilon": epsilon},
            "metrics": {"eval": {"delay": ev["mean_delay"], "throughput": ev["throughput"]}}}
    path = save_q_table(out / "final", policy, meta)
    return {"checkpoint": str(path), "eval": meta["metrics"]["eval"]}
