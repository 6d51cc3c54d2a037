"""The package builds as a ROS user builds it: ``colcon build`` in a fresh workspace puts every
node executable where ``ros2 run dgn_routing <node>`` looks, and the ament index entry."""

import shutil
import subprocess
import sys
from pathlib import Path

from conftest import REPO

NODES = ("router_node", "policy_node", "clock_node", "recorder_node", "trainer_node", "viz_node")


def test_colcon_build_installs_every_node_and_the_ament_index_entry(tmp_path):
    colcon = Path(sys.executable).parent / "colcon"
    assert colcon.exists(), "colcon is a test dependency (colcon-common-extensions)"
    src = tmp_path / "src" / "dgn_routing"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "install", "log", "*.egg-info",
                                                              "__pycache__", "runs", "demo_run"))
    proc = subprocess.run([str(colcon), "build", "--packages-select", "dgn_routing"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    prefix = tmp_path / "install" / "dgn_routing"
    for node in NODES:
        assert (prefix / "lib" / "dgn_routing" / node).is_file(), node
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "dgn_routing").is_file()
    assert (prefix / "share" / "dgn_routing" / "package.xml").is_file()
    site = next((prefix / "lib").glob("python3*/site-packages"))
    for data in ("checkpoints/dgn20.safetensors", "checkpoints/general.json", "ros/fastdds_profiles.xml"):
        assert (site / "dgn_routing" / data).is_file(), data  # what the nodes read at run time
    run = subprocess.run([sys.executable, str(prefix / "lib" / "dgn_routing" / "router_node"), "--help"],
                         capture_output=True, text=True, timeout=60, env={"PYTHONPATH": str(site), "PATH": "/usr/bin"})
    assert run.returncode == 0 and "usage: router_node" in run.stdout, run.stdout + run.stderr
