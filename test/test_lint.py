"""ruff, with the rule set in ruff.toml, finds nothing in the package, tests or benchmarks."""

import subprocess
import sys

from conftest import REPO


def test_ruff_check_is_clean():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "dgn_routing", "test", "benchmarks"],
                          cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
