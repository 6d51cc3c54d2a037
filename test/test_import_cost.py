"""What a process pays at start-up: the layers' import rules are contracts (.importlinter,
test_lint.py); this checks what a router process and the command line load at run time."""

import subprocess
import sys


def test_router_and_policy_processes_and_the_command_line_import_no_torch():
    """Routers and policy nodes serve in NumPy (torch alone adds ~190 MB and seconds of
    start-up to each process); the command line must start fast (a live swap is one command).
    A policy node's checkpoint is read, checked and served without it."""
    code = (
        "import sys\n"
        "import dgn_routing.ros.router_node, dgn_routing.ros.clock_node, dgn_routing.ros.recorder_node\n"
        "import dgn_routing.ros.policy_node\n"
        "from dgn_routing.core.topology import load_topology\n"
        "from dgn_routing.learn.inference import load_served_policy\n"
        "for name in ('dgn20', 'general'):\n"
        "    load_served_policy(name, load_topology('dgn20'))\n"
        "import dgn_routing.cli, dgn_routing.ros.swap, dgn_routing.ros.launch\n"
        "from dgn_routing.cli import build_parser\n"
        "build_parser()\n"
        "from dgn_routing.ros.params import NetworkParams\n"
        "NetworkParams(policy='dgn:dgn20').validate()\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
