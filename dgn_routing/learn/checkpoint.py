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
from safetensors import SafetensorError
from safetensors.torch import load as st_load_bytes
from safetensors.torch import save as st_save_bytes

from ..core.files import CheckpointError, atomic_write_files, checkpoint_paths
from ..core.observation import OBS_VERSION, ObsSpec
from .dgn import ModelConfig, RoutingQNet

__all__ = [
    "FORMAT",
    "load_checkpoint",
    "newest_loadable",
    "resume_generation",
    "save_generation",
    "checkpoint_from_bytes",
    "save_checkpoint",
    "tensors_from_bytes",
    "validate_state_dict",
]

FORMAT = "dgn_routing.checkpoint"  # the sidecars' format name (the module's name before it moved)
FORMAT_VERSION = 1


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
    """Parse safetensors bytes (never pickle); a clear error for anything else."""
    try:
        return st_load_bytes(data)
    except (SafetensorError, Exception) as exc:  # the parser raises several types on garbage
        raise CheckpointError(f"{what}: not a safetensors file ({type(exc).__name__})") from None


def validate_state_dict(model: RoutingQNet, tensors: dict[str, torch.Tensor], what: str = "weights") -> None:
    """Same keys, same shapes, finite values: or a CheckpointError naming the first problem."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise CheckpointError(f"{what}: tensors do not match the model (missing {missing[:3]}, unexpected {extra[:3]})")
    for key, ref in expected.items():
        t = tensors[key]
        if tuple(t.shape) != tuple(ref.shape):
            raise CheckpointError(f"{what}: {key} has shape {tuple(t.shape)}, the model needs {tuple(ref.shape)}")
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise CheckpointError(f"{what}: {key} contains NaN or infinite values")


def load_checkpoint(path: str | Path) -> tuple[RoutingQNet, ObsSpec, dict[str, Any]]:
    """Load and validate a checkpoint; returns (model in eval mode, its spec, sidecar)."""
    weights_path, sidecar_path = checkpoint_paths(path)
    if not weights_path.is_file():
        raise CheckpointError(f"checkpoint not found: {weights_path}")
    if not sidecar_path.is_file():
        raise CheckpointError(f"{weights_path.name}: its sidecar {sidecar_path.name} is missing")
    try:
        sidecar = json.loads(sidecar_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{sidecar_path.name}: not valid JSON ({exc})") from None
    if not isinstance(sidecar, dict) or sidecar.get("format") != FORMAT:
        raise CheckpointError(f"{sidecar_path.name}: not a dgn_routing checkpoint sidecar")
    return checkpoint_from_bytes(weights_path.read_bytes(), sidecar, weights_path.name)


def checkpoint_from_bytes(data: bytes, sidecar: dict[str, Any], what: str = "weights",
                          require_hash: bool = False) -> tuple[RoutingQNet, ObsSpec, dict[str, Any]]:
    """Validate weights bytes (safetensors, never pickle) against their sidecar: hash,
    observation spec version, model sizes, shapes, finite values. The same checks serve a
    file on disk and a weights broadcast off the wire."""
    if not isinstance(sidecar, dict) or sidecar.get("format") != FORMAT:
        raise CheckpointError(f"{what}: sidecar is not a dgn_routing checkpoint sidecar")
    if require_hash and not sidecar.get("sha256"):
        raise CheckpointError(f"{what}: no content hash to check")
    if sidecar.get("sha256") and hashlib.sha256(data).hexdigest() != sidecar["sha256"]:
        raise CheckpointError(f"{what}: content does not match the hash in its sidecar")
    tensors = tensors_from_bytes(data, what)
    try:
        config = ModelConfig(**sidecar["model"])
        spec = ObsSpec(**sidecar["obs_spec"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{what}: bad model or obs_spec entry ({exc})") from None
    if spec.version != OBS_VERSION:
        raise CheckpointError(f"{what}: observation spec version {spec.version}, "
                              f"this code builds version {OBS_VERSION}")
    if config.any_degree != spec.any_degree:
        raise CheckpointError(f"{what}: the model's encoder ({config.encoder}) and its spec's any_degree "
                              f"({spec.any_degree}) disagree")
    # (an any-degree model's spec is the network it was saved on: its sizes are the training layout's)
    if not config.any_degree and (config.n_features != spec.n_features or config.n_actions != spec.n_actions):
        raise CheckpointError(f"{what}: model input/output sizes do not match its observation spec")
    model = RoutingQNet(config)
    validate_state_dict(model, tensors, what)
    model.load_state_dict(tensors)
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
