"""Parameter files in the ROS ``ros__parameters`` format, checked against known keys.

A file looks like::

    dgn_routing:
      ros__parameters:
        topology: dgn20
        packets: 20

so the same file also works with ``ros2 run --params-file``. Any key the caller does not
know is an error that names it: a typo never silently falls back to a default.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

__all__ = ["ConfigError", "load_params"]


class ConfigError(ValueError):
    """A parameter file that cannot be used, with a message naming the problem."""


def load_params(path: str | Path, known: Iterable[str], node: str | None = None) -> dict[str, Any]:
    """Read the ``ros__parameters`` of ``node`` (or of the only node, or ``/**``) and
    reject any key not in ``known``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path.name}: not valid YAML ({exc.__class__.__name__})") from None
    if not isinstance(data, dict) or not data:
        raise ConfigError(f"{path.name}: expected a mapping of node name to ros__parameters")
    if node is None:
        names = [n for n in data if n != "/**"] or list(data)
        if len(names) != 1:
            raise ConfigError(f"{path.name}: several nodes {sorted(names)}; say which one")
        node = names[0]
    if node not in data:
        raise ConfigError(f"{path.name}: no parameters for node {node!r} (found {sorted(data)})")
    section = data[node]
    if not isinstance(section, dict) or "ros__parameters" not in section:
        raise ConfigError(f"{path.name}: node {node!r} has no ros__parameters mapping")
    params = section["ros__parameters"] or {}
    if not isinstance(params, dict):
        raise ConfigError(f"{path.name}: ros__parameters of {node!r} must be a mapping")
    known = set(known)
    unknown = sorted(set(params) - known)
    if unknown:
        raise ConfigError(
            f"{path.name}: config key(s) {', '.join(map(repr, unknown))} do not exist; "
            f"known keys: {', '.join(sorted(known))}"
        )
    return dict(params)
