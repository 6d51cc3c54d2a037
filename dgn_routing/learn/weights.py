"""A checkpoint's weights read and checked without torch: what the policy nodes load.

``weights_from_bytes`` takes the bytes of a ``.safetensors`` file (never pickle) and its
JSON sidecar, as a file on disk or a weights broadcast off the wire has them, and checks
everything: the format, the content hash, the model configuration and observation spec,
the weights' names and shapes (:func:`~dgn_routing.learn.model_config.state_shapes`) and
that every value is finite. A failure is a :class:`CheckpointError` naming the problem.
:mod:`dgn_routing.learn.checkpoint` builds the torch model on top of the same checks.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load as st_load_numpy

from ..core.files import CheckpointError, checkpoint_paths
from ..core.observation import OBS_VERSION, ObsSpec
from ..core.topology import Topology
from .model_config import ModelConfig, state_shapes

__all__ = ["FORMAT", "FORMAT_VERSION", "check_weights", "fit_to", "read_checkpoint_files", "safetensors_arrays",
           "weights_from_bytes"]

FORMAT = "dgn_routing.checkpoint"  # the sidecars' format name (the module's name before it moved)
FORMAT_VERSION = 1


def read_checkpoint_files(path: str | Path) -> tuple[bytes, dict[str, Any], str]:
    """The weights bytes and the parsed sidecar of the checkpoint at ``path`` (with or
    without ``.safetensors``), and the weights file's name, for messages."""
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
    return weights_path.read_bytes(), sidecar, weights_path.name


def safetensors_arrays(data: bytes, what: str = "weights") -> dict[str, np.ndarray]:
    """Parse safetensors bytes (never pickle); a clear error for anything else."""
    try:
        return st_load_numpy(data)
    except Exception as exc:  # the parser raises several types on garbage
        raise CheckpointError(f"{what}: not a safetensors file ({type(exc).__name__})") from None


def weights_from_bytes(data: bytes, sidecar: dict[str, Any], what: str = "weights", require_hash: bool = False
                       ) -> tuple[ModelConfig, ObsSpec, dict[str, Any], dict[str, np.ndarray]]:
    """Validate weights bytes against their sidecar: hash, observation spec version, model
    sizes, names, shapes, finite values. Returns (config, spec, sidecar, weights by name)."""
    if not isinstance(sidecar, dict) or sidecar.get("format") != FORMAT:
        raise CheckpointError(f"{what}: sidecar is not a dgn_routing checkpoint sidecar")
    if require_hash and not sidecar.get("sha256"):
        raise CheckpointError(f"{what}: no content hash to check")
    if sidecar.get("sha256") and hashlib.sha256(data).hexdigest() != sidecar["sha256"]:
        raise CheckpointError(f"{what}: content does not match the hash in its sidecar")
    arrays = safetensors_arrays(data, what)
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
    check_weights(config, arrays, what)
    return config, spec, sidecar, arrays


def check_weights(config: ModelConfig, arrays: dict[str, np.ndarray], what: str = "weights") -> None:
    """Same names, same shapes, finite values: or a CheckpointError naming the first problem."""
    expected = state_shapes(config)
    missing = sorted(set(expected) - set(arrays))
    extra = sorted(set(arrays) - set(expected))
    if missing or extra:
        raise CheckpointError(f"{what}: tensors do not match the model (missing {missing[:3]}, unexpected {extra[:3]})")
    for key, shape in expected.items():
        a = arrays[key]
        if tuple(a.shape) != shape:
            raise CheckpointError(f"{what}: {key} has shape {tuple(a.shape)}, the model needs {shape}")
        if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
            raise CheckpointError(f"{what}: {key} contains NaN or infinite values")


def fit_to(spec: ObsSpec, topology: Topology, what: str) -> ObsSpec:
    """A checkpoint's spec as it observes ``topology`` (an any-degree model at the network's
    own degree), or a CheckpointError saying why it cannot."""
    spec = spec.fitted(topology.max_degree)
    try:
        spec.check(topology, spec.neighbours)
    except ValueError as exc:
        raise CheckpointError(f"{what}: observation spec does not fit {topology.name}: {exc}") from None
    return spec
