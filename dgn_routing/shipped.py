"""Where checkpoints are, without loading them (no torch: router processes and the
launcher's checks use this).

``dgn:<name>`` names a shipped checkpoint (``dgn_routing/checkpoints/<name>.safetensors``)
or a checkpoint path (with or without ``.safetensors``).
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["SHIPPED_DIR", "CheckpointError", "checkpoint_paths", "resolve_checkpoint", "shipped_checkpoints",
           "read_sidecar"]

SHIPPED_DIR = Path(__file__).resolve().parent / "checkpoints"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used, with a message naming the problem."""


def checkpoint_paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, sidecar) for ``X``, ``X.safetensors`` or ``X.json``."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix in (".safetensors", ".json") else path
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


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
