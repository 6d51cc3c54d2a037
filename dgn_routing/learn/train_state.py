"""The state a trainer resumes from, without pickle: tensors in safetensors, arrays as .npy
files inside an uncompressed .npz (read back with ``allow_pickle=False``), the rest JSON.

The pieces the single-model trainer (:mod:`.dqn`) and the population trainer
(:mod:`.evolution`, either backend) share: an optimiser's state by parameter index, the
parallel networks' simulators and graphs, and one folder of (tensors, arrays, meta).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save as st_save

from ..core.files import CheckpointError, atomic_write_bytes
from ..core.sim import BatchedRoutingSim
from ..core.topology import Topology
from .checkpoint import tensors_from_bytes

__all__ = ["learner_tensors", "load_learner_tensors", "networks_state", "load_networks_state", "prefixed",
           "write_state", "read_state", "config_differences"]


def learner_tensors(model: torch.nn.Module, opt: torch.optim.Optimizer,
                    target: torch.nn.Module | None = None) -> dict[str, torch.Tensor]:
    """``model.*``, ``target.*`` (given one) and ``opt.*`` (see :func:`optimizer_tensors`), as copies."""
    out = {f"model.{k}": v.detach().clone() for k, v in model.state_dict().items()}
    if target is not None:
        out.update({f"target.{k}": v.detach().clone() for k, v in target.state_dict().items()})
    out.update({f"opt.{k}": v for k, v in optimizer_tensors(opt, list(model.parameters())).items()})
    return out


def load_learner_tensors(tensors: dict, model: torch.nn.Module, opt: torch.optim.Optimizer,
                         target: torch.nn.Module | None = None) -> None:
    model.load_state_dict(prefixed(tensors, "model."))
    if target is not None:
        target.load_state_dict(prefixed(tensors, "target."))
    load_optimizer_tensors(opt, list(model.parameters()), prefixed(tensors, "opt."))


def optimizer_tensors(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter]) -> dict[str, torch.Tensor]:
    """``opt``'s state keyed ``"{index in params}.{name}"`` (a parameter with none yet has no key).
    By index, not by the state's order: a member that took another's parts has it reordered."""
    out = {}
    for i, p in enumerate(params):
        for k, v in opt.state.get(p, {}).items():
            out[f"{i}.{k}"] = (v if torch.is_tensor(v) else torch.tensor(v)).clone()
    return out


def load_optimizer_tensors(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter], tensors: dict) -> None:
    for i, p in enumerate(params):
        st = {k.split(".", 1)[1]: v for k, v in tensors.items() if k.split(".", 1)[0] == str(i)}
        if st:
            opt.state[p] = st
        else:
            opt.state.pop(p, None)


def networks_state(envs) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays and JSON that restore a :class:`~dgn_routing.learn.dqn.ParallelNetworks` exactly:
    every simulator, the graphs in use, and the pool's draws."""
    arrays, sim_rng = {}, []
    for i, sim in enumerate(envs.sims):
        sim_arrays, sim_state = sim.state()
        arrays.update({f"sim{i}.{k}": v for k, v in sim_arrays.items()})
        arrays.update({f"topo{i}.edges": sim.topology.edges, f"topo{i}.lengths": sim.topology.lengths,
                       f"topo{i}.positions": sim.topology.positions})
        sim_rng.append(sim_state)
    meta = {"sim_rng": sim_rng, "pool_generation": envs.generation,
            "pool_rng": envs.pool.rng.bit_generator.state if envs.pool is not None else None,
            "topology_names": [sim.topology.name for sim in envs.sims]}
    return arrays, meta


def load_networks_state(envs, arrays: dict[str, np.ndarray], meta: dict) -> None:
    if envs.pool is not None:  # the graphs in use are restored as saved, later draws continue
        envs.pool.rng.bit_generator.state = meta["pool_rng"]
        envs.generation = meta["pool_generation"]
        envs.sims = [
            BatchedRoutingSim(
                Topology(arrays[f"topo{i}.edges"], arrays[f"topo{i}.lengths"], arrays[f"topo{i}.positions"],
                         name=meta["topology_names"][i]),
                envs.scenario, batch=1, seed=0)
            for i in range(len(envs.sims))
        ]
    for i, sim in enumerate(envs.sims):
        sim.set_state(prefixed(arrays, f"sim{i}."), meta["sim_rng"][i])


def prefixed(items: dict, prefix: str) -> dict:
    """The entries of ``items`` whose key starts with ``prefix``, without it."""
    return {k[len(prefix):]: v for k, v in items.items() if k.startswith(prefix)}


def config_differences(saved: dict, now: dict, may_change: set[str]) -> dict:
    """``{key: (saved value, this run's)}`` for each key whose value differs, but those in
    ``may_change``; a nested config (a dict) is compared key by key, its keys merged in."""
    out = {}
    for k, v in now.items():
        if k in may_change:
            continue
        if isinstance(v, dict):
            out.update(config_differences(saved.get(k) or {}, v, may_change))
        elif saved.get(k) != v:
            out[k] = (saved.get(k), v)
    return out


def write_state(folder: Path, tensors: dict[str, torch.Tensor], arrays: dict[str, np.ndarray], meta: dict) -> None:
    """``tensors.safetensors``, ``arrays.npz`` and ``state.json`` (last: a folder without it is not whole)."""
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(folder / "tensors.safetensors", st_save({k: v.contiguous() for k, v in tensors.items()}))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(folder / "arrays.npz", buf.getvalue())
    atomic_write_bytes(folder / "state.json", (json.dumps(meta) + "\n").encode())


def read_state(folder: Path) -> tuple[dict[str, torch.Tensor], dict[str, np.ndarray], dict]:
    """What :func:`write_state` wrote; a folder that is not whole is a :class:`CheckpointError`."""
    if not (folder / "state.json").is_file():
        raise CheckpointError(f"nothing to resume: {folder / 'state.json'} does not exist")
    meta = json.loads((folder / "state.json").read_text())
    tensors = tensors_from_bytes((folder / "tensors.safetensors").read_bytes(), str(folder / "tensors.safetensors"))
    with np.load(folder / "arrays.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return tensors, arrays, meta
