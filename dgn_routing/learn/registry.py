"""The policy registry: every policy name the CLI, evaluation and the ROS nodes accept, and
where checkpoints are.

- ``random``, ``shortest``, ``shortest-bl``: the rule-based baselines;
- ``q-routing`` (trained in-run) or ``q-routing:<run>`` (a saved table);
- ``dgn:<name>``: a shipped checkpoint (``dgn_routing/checkpoints/<name>.safetensors``) or
  a checkpoint path (with or without ``.safetensors``); other prefixes through :func:`register`.

Names resolve and sidecars read without torch (router processes and the launcher's checks
use this); torch is imported when a learned policy is made.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from ..core.files import CheckpointError, checkpoint_paths
from ..core.policies import BASELINES, Policy, make_baseline
from ..core.q_routing import load_q_policy
from ..core.topology import Topology

__all__ = ["SHIPPED_DIR", "make_policy", "read_sidecar", "register",
           "resolve_checkpoint", "shipped_checkpoints"]

SHIPPED_DIR = Path(__file__).resolve().parents[1] / "checkpoints"


def shipped_checkpoints() -> list[str]:
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.safetensors"))


def resolve_checkpoint(name: str) -> Path:
    if not name:
        raise CheckpointError(f"dgn: needs a checkpoint name or path (shipped: {', '.join(shipped_checkpoints())})")
    if "/" not in name and not name.endswith((".safetensors", ".json")):
        shipped = SHIPPED_DIR / f"{name}.safetensors"
        if shipped.is_file():
            return shipped
        if not Path(name + ".safetensors").is_file() and not Path(name).is_file():
            raise CheckpointError(
                f"no shipped policy named {name!r} (shipped: {', '.join(shipped_checkpoints()) or 'none'}) "
                "and no checkpoint file of that name"
            )
    return Path(name)


def read_sidecar(name: str) -> dict:
    """The JSON sidecar of ``dgn:<name>`` (what the weights are for), weights not loaded."""
    weights, sidecar = checkpoint_paths(resolve_checkpoint(name))
    if not weights.is_file():
        raise CheckpointError(f"checkpoint not found: {weights}")
    if not sidecar.is_file():
        raise CheckpointError(f"{weights.name}: its sidecar {sidecar.name} is missing")
    try:
        return json.loads(sidecar.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{sidecar.name}: not valid JSON ({exc})") from None


PolicyFactory = Callable[[str, Topology], Policy]
_PREFIXES: dict[str, PolicyFactory] = {}


def register(prefix: str, factory: PolicyFactory) -> None:
    """Make ``<prefix>:<argument>`` resolve through ``factory(argument, topology)``."""
    _PREFIXES[prefix] = factory


def _learned(argument: str, topology: Topology) -> Policy:
    from .policy import load_policy  # torch only when a learned policy is asked for

    return load_policy(argument, topology)


register("dgn", _learned)
register("q-routing", load_q_policy)


def make_policy(name: str, topology: Topology) -> Policy:
    """Resolve a policy name: a baseline, or ``<prefix>:<argument>`` of a registered kind."""
    baseline = make_baseline(name, topology)
    if baseline is not None:
        return baseline
    prefix, sep, arg = name.partition(":")
    if prefix in _PREFIXES and (sep or prefix == "q-routing"):
        return _PREFIXES[prefix](arg, topology)
    known = list(BASELINES) + ["q-routing"] + [f"{p}:<name>" for p in _PREFIXES]
    raise ValueError(f"unknown policy {name!r}; choose one of: {', '.join(known)}")
