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
