import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ZOO = REPO.parent / "shared" / "topologies" / "topology-zoo"


@pytest.fixture(scope="session")
def zoo() -> Path:
    if not ZOO.is_dir():  # outside the repository: used if you have it
        pytest.skip(f"Topology Zoo not found at {ZOO} (these tests read it if you have it)")
    return ZOO


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the installed command line as a user would (python -m keeps it on this venv)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-m", "dgn_routing.cli", *args],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO,
    )
