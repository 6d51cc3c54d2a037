import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ZOO = REPO.parent / "shared" / "topologies" / "topology-zoo"


if os.environ.get("PYTEST_XDIST_WORKER"):  # two workers on two cores: one torch thread each, not two
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


@pytest.fixture(scope="session")
def zoo() -> Path:
    if not ZOO.is_dir():  # outside the repository: used if you have it
        pytest.skip(f"Topology Zoo not found at {ZOO} (these tests read it if you have it)")
    return ZOO


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """The command line in this process, as its entry point runs it (``main(argv)``, from the
    repository folder), its output captured: a test pays torch's import once, not once a
    command. The environment and torch's thread count are restored after it. (``timeout``:
    the process variant's; here a command runs to its end.)"""
    import contextlib
    import io

    import torch

    from dgn_routing.cli import main

    out, err = io.StringIO(), io.StringIO()
    env, cwd, threads = dict(os.environ), os.getcwd(), torch.get_num_threads()
    try:
        os.chdir(REPO)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as exc:  # argparse's usage errors
                code = exc.code if isinstance(exc.code, int) else 2
    finally:
        os.chdir(cwd)
        os.environ.clear()
        os.environ.update(env)
        torch.set_num_threads(threads)
    return subprocess.CompletedProcess(["dgn-routing", *args], code, out.getvalue(), err.getvalue())


def spawn_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the installed command line as a user would, in its own process (python -m keeps
    it on this venv): for commands that talk to a running ROS network."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-m", "dgn_routing.cli", *args],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO,
    )
