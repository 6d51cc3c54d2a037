"""Copy a trained run's checkpoint into the package as a shipped policy ``dgn:NAME``.

    python benchmarks/ship_checkpoint.py RUN_FOLDER/final NAME

The weights are copied byte for byte (their SHA-256 stays valid); the sidecar gains the
``dgn-routing train`` command that reproduces the run if it lacks one.
"""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import fields

from dgn_routing.core.files import checkpoint_paths
from dgn_routing.learn.checkpoint import load_checkpoint
from dgn_routing.learn.dqn import DQNConfig, equivalent_command
from dgn_routing.learn.registry import SHIPPED_DIR


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    source, name = sys.argv[1], sys.argv[2]
    load_checkpoint(source)  # refuse to ship anything that does not validate
    weights, sidecar = checkpoint_paths(source)
    meta = json.loads(sidecar.read_text())
    if not meta.get("command"):
        known = {f.name for f in fields(DQNConfig)}
        cfg = DQNConfig(**{k: v for k, v in meta["training"]["config"].items() if k in known})
        meta["command"] = equivalent_command(cfg)
    SHIPPED_DIR.mkdir(exist_ok=True)
    shutil.copyfile(weights, SHIPPED_DIR / f"{name}.safetensors")
    (SHIPPED_DIR / f"{name}.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    load_checkpoint(SHIPPED_DIR / name)
    print(f"shipped {weights} as dgn:{name}: {meta['command']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
