import subprocess
import sys


def test_core_modules_import_no_ros():
    code = (
        "import sys\n"
        "import dgn_routing.topology, dgn_routing.sim, dgn_routing.observation, dgn_routing.policies,"
        " dgn_routing.metrics, dgn_routing.rollout, dgn_routing.reference, dgn_routing.cli,"
        " dgn_routing.figures, dgn_routing.bench, dgn_routing.envs.pettingzoo_env, dgn_routing.distributed,"
        " dgn_routing.train.evolution, dgn_routing.experiment, dgn_routing.ros.params\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosidl_runtime_py', 'rosbag2_py')]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_router_processes_and_the_command_line_import_no_torch():
    """A router process does no inference (torch alone adds ~190 MB and seconds of start-up);
    the command line must start fast (a live swap is one command)."""
    code = (
        "import sys\n"
        "import dgn_routing.ros.router_node, dgn_routing.ros.clock_node, dgn_routing.ros.recorder_node\n"
        "import dgn_routing.cli, dgn_routing.ros.swap, dgn_routing.ros.launch\n"
        "from dgn_routing.cli import build_parser\n"
        "build_parser()\n"
        "from dgn_routing.ros.params import NetworkParams\n"
        "NetworkParams(policy='dgn:dgn20').validate()\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
