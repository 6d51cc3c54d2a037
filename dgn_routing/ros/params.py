"""The network's parameters (one ``ros__parameters`` file for the whole network) and
their validation. No rclpy here: the launcher checks everything before starting a process."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from ..core.config import ConfigError, load_params
from ..core.observation import NEIGHBOURHOODS, ObsSpec
from ..core.sim import ARRIVAL_RULES, Scenario
from ..core.topology import ROUTER_ASSIGNMENTS, Topology, load_topology

__all__ = ["MODES", "NetworkParams", "config_from_args", "load_network_params"]

MODES = ("lockstep", "free-running")


@dataclass(frozen=True)
class NetworkParams:
    topology: str = "dgn20"
    largest_component: bool = True  # a Topology Zoo file may be disconnected: keep its largest part (printed)
    packets: int = 20
    arrival: str = "true"
    ttl: int = 0
    neighbours: int = 3
    # what each router's messages hold (ObsSpec): "relevance" takes the packets that compete for
    # its links first; relations adds each neighbour's relation code. A dgn policy must match.
    neighbourhood: str = "index"
    relations: bool = False
    seed: int = 0
    mode: str = "lockstep"  # lockstep: a clock ticks every router; free-running: each router on its own timer
    ticks: int = 0  # lockstep: stop after this many ticks (0: until stopped)
    traffic: str = "replacement"  # replacement: an ended packet is replaced at once (the scenario's); poisson
    arrival_rate: float = 0.1  # poisson: new packets per router per tick; at most `packets` in the network
    tick_period_ms: float = 20.0  # free-running: each router's timer
    lockstep_tick_ms: float = 0.0  # lockstep: at least this long between tick starts (0: as soon as all reported)
    policy: str = "dgn:dgn20"  # shortest-bl, or dgn:<name or checkpoint> served by the policy node
    policy_deadline_ms: float = 2000.0  # no answer in time: shortest-path-with-bandwidth-limit, said in the report
    policy_nodes: int = 1
    # true: every router process runs its own policy node and its routers ask it by a direct
    # call (ROS 2 composition, as rclcpp's intra-process: no request over DDS); its weights
    # topic and swap service are as any policy node's; no separate policy_nodes start
    policy_colocated: bool = False
    trainer: bool = False  # a trainer node learns online from the routers' transitions
    trainer_population: int = 2  # members trained on the one shared buffer (evo-shared)
    trainer_episode_ticks: int = 100  # an episode of the continuing task, in ticks
    trainer_interval: int = 1  # episodes per generation: then select, and broadcast the best
    trainer_eta: float = 1.0
    trainer_eval_steps: int = 200  # in-process greedy evaluation of each member (its fitness)
    trainer_out: str = ""  # checkpoints (default: the launch's work folder)
    trainer_backend: str = "local"  # local: members in the trainer's process; ray: one Ray actor each
    trainer_address: str = ""  # trainer_backend ray: HOST:PORT of the cluster's head (empty: RAY_ADDRESS, else local)
    record: str = ""  # rosbag2 folder (MCAP) to write; empty: no recording
    routers_per_process: int = 1  # 1: one process per router; N: groups of N routers share a process's executor
    # partition: the groups cut as few links as they can (Kernighan-Lin), so fewer messages
    # cross processes; consecutive: routers 0..N-1, N..2N-1, ...
    router_assignment: str = "partition"
    respawn: bool = False  # the launcher restarts a router, policy, trainer or recorder process that dies
    status_every: int = 50  # ticks between status lines
    markers_hz: float = 10.0  # /dgn/markers (RViz, Foxglove) refreshes a second, from a node of its own; 0: none
    # Authority (dgn_routing.protocol.authority): the public key files (PEM, Ed25519) this network
    # trusts for each right; all empty: `launch` makes an operator and a trainer key pair in
    # its work folder and trusts those
    trust_weights: tuple[str, ...] = ()  # weights broadcasts (the trainer)
    trust_swaps: tuple[str, ...] = ()  # live swaps (`dgn-routing swap`, the operator)
    trust_faults: tuple[str, ...] = ()  # link faults (`dgn-routing fault`, the operator)
    trainer_key: str = ""  # the trainer's private key (with trainer: true)
    operator_key: str = ""  # the operator's private key, for the tools the launcher itself runs (the demo's swap)

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def __post_init__(self) -> None:  # a YAML list or a single file name, kept as a tuple
        for name in ("trust_weights", "trust_swaps", "trust_faults"):
            value = getattr(self, name)
            if isinstance(value, str):
                value = [value] if value else []
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
                raise ConfigError(f"{name} must be a list of public key files, got {value!r}")
            object.__setattr__(self, name, tuple(value))

    def trust(self):
        """The keys this network trusts, by right (each file loaded: AuthorityError if one is not a key)."""
        from ..protocol.authority import Trust

        return Trust.from_files(weights=self.trust_weights, swaps=self.trust_swaps, faults=self.trust_faults)

    @property
    def keys_configured(self) -> bool:
        return bool(self.trust_weights or self.trust_swaps or self.trust_faults or self.trainer_key)

    def scenario(self) -> Scenario:
        return Scenario(packets=self.packets, arrival=self.arrival, ttl=self.ttl, neighbours=self.neighbours)

    def load_topology(self) -> Topology:
        return load_topology(self.topology, largest_component=self.largest_component)

    def validate(self) -> Topology:
        """Every check that can fail before a process starts; returns the topology."""
        if self.mode not in MODES:
            raise ConfigError(f"mode {self.mode!r}: choose one of {', '.join(MODES)}")
        if self.arrival not in ARRIVAL_RULES:
            raise ConfigError(f"arrival {self.arrival!r}: choose one of {', '.join(ARRIVAL_RULES)}")
        for name in ("packets", "routers_per_process", "policy_nodes", "status_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.router_assignment not in ROUTER_ASSIGNMENTS:
            raise ConfigError(f"router_assignment {self.router_assignment!r}: choose {' or '.join(ROUTER_ASSIGNMENTS)}")
        if self.traffic not in ("replacement", "poisson"):
            raise ConfigError(f"traffic {self.traffic!r}: choose replacement or poisson")
        if self.arrival_rate < 0:
            raise ConfigError(f"arrival_rate must be >= 0, got {self.arrival_rate}")
        if self.markers_hz < 0:
            raise ConfigError(f"markers_hz must be >= 0 (0: no markers), got {self.markers_hz}")
        if self.lockstep_tick_ms < 0:
            raise ConfigError(f"lockstep_tick_ms must be >= 0, got {self.lockstep_tick_ms}")
        if self.policy_deadline_ms <= 0 or self.tick_period_ms <= 0:
            raise ConfigError("policy_deadline_ms and tick_period_ms must be > 0")
        self.scenario()
        self.trust()
        if self.neighbourhood not in NEIGHBOURHOODS:
            raise ConfigError(f"neighbourhood {self.neighbourhood!r}: choose one of {', '.join(NEIGHBOURHOODS)}")
        if self.trainer_backend not in ("local", "ray"):
            raise ConfigError(f"trainer_backend {self.trainer_backend!r}: choose local or ray")
        if self.trainer_address and self.trainer_backend != "ray":
            raise ConfigError("trainer_address names a Ray cluster: it goes with trainer_backend: ray")
        if self.trainer and self.trainer_backend == "ray":
            import importlib.util

            if importlib.util.find_spec("ray") is None:
                raise ConfigError("trainer_backend: ray needs Ray, which is not installed: "
                                  "pip install 'dgn_routing[ray]'")
        if self.trainer and self.keys_configured:  # (none configured: launch makes them)
            if not self.trainer_key:
                raise ConfigError("trainer: true needs trainer_key (its private key; its public key in trust_weights)")
            from ..protocol.authority import load_private_key

            load_private_key(self.trainer_key)
        topo = self.load_topology()
        if self.packets > 65535:
            raise ConfigError("packets must fit the messages' uint16 slot")
        if self.policy != "shortest-bl" and not self.policy.startswith("dgn:"):
            raise ConfigError(f"policy {self.policy!r}: the network runs shortest-bl or dgn:<name>")
        if self.policy.startswith("dgn:"):  # the checkpoint's sidecar only: no torch in router processes
            from ..core.observation import compatible
            from ..learn.registry import read_sidecar

            try:
                spec = ObsSpec(**read_sidecar(self.policy[4:])["obs_spec"])
            except (KeyError, TypeError) as exc:
                raise ConfigError(f"policy {self.policy}: its sidecar has no valid obs_spec ({exc})") from None
            problem = compatible(self.obs_spec(topo), spec)
            if problem:
                raise ConfigError(f"policy {self.policy}: {problem} (the network's neighbours, neighbourhood and "
                                  f"relations must be the policy's: {spec.neighbours}, {spec.neighbourhood}, "
                                  f"{str(spec.relations).lower()})")
        return topo

    def obs_spec(self, topology: Topology) -> ObsSpec:
        """What every router builds and sends: the topology's degree and this network's
        neighbourhood (a policy built for a higher degree reads the same with zero extra
        slots, see observation.embed)."""
        return ObsSpec.for_topology(topology, neighbours=self.neighbours, neighbourhood=self.neighbourhood,
                                    relations=self.relations)

    def to_yaml(self, path: Path, node: str = "dgn_routing") -> Path:
        import yaml

        values = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
        path.write_text(yaml.safe_dump({node: {"ros__parameters": values}}, sort_keys=False))
        return path

    def with_(self, **kw) -> NetworkParams:
        return replace(self, **kw)


def config_from_args(config: str | None, ros_args: list[str]) -> str:
    """``--config FILE``, or the ``--params-file FILE`` of ``--ros-args`` (as ``ros2 run`` passes it)."""
    if config:
        return config
    if "--params-file" in ros_args:
        i = ros_args.index("--params-file")
        if i + 1 < len(ros_args):
            return ros_args[i + 1]
    raise ConfigError("no parameters: pass --config FILE or --ros-args --params-file FILE")


def load_network_params(path: str | Path, **overrides) -> NetworkParams:
    values = load_params(path, NetworkParams.keys())
    values.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return NetworkParams(**values)
    except TypeError as exc:
        raise ConfigError(f"{Path(path).name}: {exc}") from None


def guarded(main):
    """A node's ``main``: bad parameters end with one line and exit status 2, before ROS starts."""
    import functools
    import sys

    from ..core.topology import TopologyError

    @functools.wraps(main)
    def wrapper(argv=None):
        try:
            return main(argv)
        except (ConfigError, TopologyError, ValueError) as exc:  # CheckpointError is a ValueError
            print(f"{main.__module__.rsplit('.', 1)[-1]}: error: {exc}", file=sys.stderr)
            return 2

    return wrapper
