"""The DQN trainer's hyperparameters (no torch here: the command line builds its flags from
this dataclass without importing PyTorch)."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

__all__ = ["ALGOS", "PRESETS", "DQNConfig", "config_from"]

ALGOS = ("dgn", "dgn-r", "dgn-m", "dqn", "commnet")


@dataclass
class DQNConfig:
    algo: str = "dgn"
    topology: str = "dgn20"  # a topology spec; mix:LO-HI (generated graphs) or zoo:LO-HI:DIR (Zoo networks)
    eval_topology: str = ""  # default: the training topology (dgn20 for a mix)
    packets: int = 40
    steps: int = 20000  # simulator steps; each steps every parallel network once
    envs: int = 4  # parallel networks
    seed: int = 0
    arrival: str = "true"
    neighbours: int = 3
    max_degree: int = 0  # 0: the topology's; a mix needs a cap (default 6)
    buffer_size: int = 200000  # records (network-steps)
    minibatch: int = 16  # records per update (each holds all packets)
    gamma: float = 0.98
    tau: float = 0.01
    lr: float = 1e-3
    learning_starts: int = 500  # simulator steps before updates begin
    train_every: int = 1
    eps_start: float = 0.3
    eps_decay: float = 0.98
    eps_decay_every: int = 100
    eps_min: float = 0.01
    reg_lambda: float = 0.03  # DGN-R temporal relation regulariser weight
    shaping: float = 0.5  # potential-based shaping weight c: phi = -c * steps-to-target (0 = off)
    allow_stay: bool = False  # the tuned policy never idles on purpose (waits only when refused)
    slot_head: bool = False  # shared per-slot Q scorer (for models that must generalise across graphs)
    encoder: str = "flat"  # "slots": link slots as a set (needs slot_head): the model runs on any degree
    router_ids: bool = False  # one-hot current and target router in the observation (ties the model to its topology)
    # the privileged per-link columns of the other packets' claims (ObsSpec.competitors): an
    # experiment's ceiling of what communication could give; such a model runs in the simulator only
    competitors: bool = False
    # "shortest" (distance and next-hop columns) or "original": the original code's information,
    # router ids and each link's far router, length and load (ObsSpec.info; implies router_ids)
    observation: str = "shortest"
    neighbourhood: str = "index"  # "relevance": the packets that compete for my router's links first
    relations: bool = False  # each neighbour's relation to me, added to attention's keys and values (DGN)
    guide: float = 0.0  # share of decisions taken by the shortest-path rule at the start ...
    guide_steps: int = 5000  # ... decaying linearly to 0 over these steps
    double_q: bool = True  # next action by the online network, valued by the target network
    hidden: int = 128
    heads: int = 8
    eval_every: int = 2000
    eval_steps: int = 800
    eval_envs: int = 4
    eval_seed: int = 1_000_003
    topology_every: int = 500  # a mix draws new graphs this often
    threads: int = 2

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


#: "original": the constants of the authors' code; "tuned" (the default): what we train with.
PRESETS: dict[str, dict] = {
    "original": dict(minibatch=10, lr=1e-4, learning_starts=2000, eps_start=0.6, eps_decay=0.996,
                     eps_decay_every=100, eps_min=0.01, tau=0.01, gamma=0.98, buffer_size=200000, envs=1,
                     shaping=0.0, double_q=False, guide=0.0, allow_stay=True),
    "tuned": {},
}


def config_from(preset: str = "tuned", **overrides) -> DQNConfig:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    return replace(DQNConfig(), **{**PRESETS[preset], **overrides})
