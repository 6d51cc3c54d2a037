"""Checkpoints: weights in safetensors plus a JSON sidecar, written atomically.

``NAME.safetensors`` holds only tensors (no pickle, so loading a file from anywhere runs
no code). ``NAME.json`` says what the weights are for: model config, observation spec
(with its version), topology and scenario, training steps, metrics, and the SHA-256 of
the weights file. Loading checks all of it and fails with a :class:`CheckpointError`
naming the problem: missing sidecar, not a safetensors file, wrong shapes, NaN/inf,
another observation spec version, a hash mismatch.

Writes go to a temporary file in the same folder, are fsynced, then renamed, so a crash
never leaves a half checkpoint under the final name.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save as st_save_bytes

from ..core.files import CheckpointError, atomic_write_files, checkpoint_paths
from ..core.observation import ObsSpec
from .dgn import RoutingQNet
from .weights import FORMAT, FORMAT_VERSION, read_checkpoint_files, safetensors_arrays, weights_from_bytes

__all__ = [
    "FORMAT",
    "load_checkpoint",
    "newest_loadable",
    "resume_generation",
    "save_generation",
    "checkpoint_from_bytes",
    "save_checkpoint",
    "tensors_from_bytes",
]


def save_checkpoint(path: str | Path, model: RoutingQNet, spec: ObsSpec, meta: dict[str, Any]) -> Path:
    """Write weights then sidecar (the sidecar carries the weights' hash, so a reader can
    tell a matching pair). Returns the weights path."""
    weights_path, sidecar_path = checkpoint_paths(path)
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    data = st_save_bytes(tensors)
    sidecar = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": model.config.to_dict(),
        "obs_spec": spec.to_dict(),
        "sha256": hashlib.sha256(data).hexdigest(),
        **meta,
    }
    atomic_write_files({weights_path: data,
                        sidecar_path: (json.dumps(sidecar, indent=2, sort_keys=True) + "\n").encode()})
    return weights_path


def newest_loadable(folder: str | Path, names: list[str], key: str = "generation"):
    """The first of the checkpoints ``folder/<name>`` that loads and validates, trying
    them newest first by their sidecar's ``key``: ``(path, model, spec, sidecar)``, or
    None when there is none. What a restarted process resumes from: a process killed
    mid-write leaves at worst its newest pair unusable (hash mismatch), and the one
    before it is still whole. Stale temporary files of killed writes are removed."""
    folder = Path(folder)
    for tmp in folder.glob(".*.tmp"):
        tmp.unlink(missing_ok=True)
    found = []
    for name in names:
        try:
            model, spec, sidecar = load_checkpoint(folder / name)
        except CheckpointError:
            continue
        found.append((int(sidecar.get(key, 0)), name == names[0], folder / name, model, spec, sidecar))
    if not found:
        return None
    _, _, path, model, spec, sidecar = max(found, key=lambda f: (f[0], f[1]))
    return path, model, spec, sidecar


def tensors_from_bytes(data: bytes, what: str = "weights") -> dict[str, torch.Tensor]:
    """Parse safetensors bytes (never pickle) as tensors; a clear error for anything else."""
    return {k: torch.from_numpy(v) for k, v in safetensors_arrays(data, what).items()}


def load_checkpoint(path: str | Path) -> tuple[RoutingQNet, ObsSpec, dict[str, Any]]:
    """Load and validate a checkpoint; returns (model in eval mode, its spec, sidecar)."""
    return checkpoint_from_bytes(*read_checkpoint_files(path))


def checkpoint_from_bytes(data: bytes, sidecar: dict[str, Any], what: str = "weights",
                          require_hash: bool = False) -> tuple[RoutingQNet, ObsSpec, dict[str, Any]]:
    """Validate weights bytes (safetensors, never pickle) against their sidecar
    (:func:`~dgn_routing.learn.weights.weights_from_bytes`: the same checks serve a file on
    disk and a weights broadcast off the wire) and build the torch model of them."""
    config, spec, sidecar, arrays = weights_from_bytes(data, sidecar, what, require_hash)
    model = RoutingQNet(config)
    model.load_state_dict({k: torch.from_numpy(v) for k, v in arrays.items()})
    model.eval()
    return model, spec, sidecar


def save_generation(folder: str | Path, generation: int, model: RoutingQNet, spec: ObsSpec,
                    meta: dict[str, Any]) -> Path:
    """A population trainer's checkpoint of one generation: ``gen<N>`` first, then
    ``latest``, so a kill at any moment leaves a whole pair to resume from (see
    :func:`resume_generation`). Returns the ``latest`` weights path."""
    meta = {**meta, "generation": generation}
    save_checkpoint(Path(folder) / f"gen{generation}", model, spec, meta)
    return save_checkpoint(Path(folder) / "latest", model, spec, meta)


def resume_generation(folder: str | Path):
    """The newest whole checkpoint of :func:`save_generation` in ``folder``
    (``(path, model, spec, sidecar)``), or None."""
    folder = Path(folder)
    gens = sorted((p.stem for p in folder.glob("gen*.safetensors") if p.stem[3:].isdigit()), key=lambda n: -int(n[3:]))
    return newest_loadable(folder, ["latest", *gens]) if folder.is_dir() else None
