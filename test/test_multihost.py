"""One network across two hosts: two Linux network namespaces on this machine joined by
a veth pair, each with its own address on a private test subnet. Routers split between
them, discovery explicit (``ROS_STATIC_PEERS``, automatic discovery limited to each
host's own loopback, shared memory off so every message crosses the veth). The lockstep
result must be identical to the simulator's, as a network on one host is."""

import os
import shutil
import subprocess
import sys

import pytest
from conftest import REPO
from test_distributed import sim_ended
from test_ros import NO_VIEW, recorded_ended

from dgn_routing.core.sim import Scenario
from dgn_routing.core.topology import load_topology
from dgn_routing.learn.registry import make_policy
from dgn_routing.ros.params import NetworkParams

pytestmark = pytest.mark.ros  # starts ROS processes


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


@pytest.fixture
def two_hosts():
    """Namespaces ``dgnA<pid>``/``dgnB<pid>`` on 10.77.<k>.0/24, removed afterwards."""
    if shutil.which("ip") is None:
        pytest.fail("the several-hosts test needs iproute2's `ip` (network namespaces)")
    pid = os.getpid()
    a, b, k = f"dgnA{pid}", f"dgnB{pid}", pid % 250
    made = _ip("netns", "add", a, check=False)
    if made.returncode != 0:
        pytest.skip(f"this machine does not let the test create network namespaces: {made.stderr.strip()} "
                    "(needs root or CAP_NET_ADMIN)")
    try:
        _ip("netns", "add", b)
        _ip("link", "add", "veth" + a[3:], "netns", a, "type", "veth", "peer", "name", "veth" + b[3:], "netns", b)
        hosts = {}
        for ns, dev, host in ((a, "veth" + a[3:], 1), (b, "veth" + b[3:], 2)):
            _ip("-n", ns, "addr", "add", f"10.77.{k}.{host}/24", "dev", dev)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", dev, "up")
            hosts[ns] = (f"10.77.{k}.{host}", dev)
        yield hosts
    finally:
        for ns in (a, b):
            _ip("netns", "del", ns, check=False)  # removes its end of the veth, and so the pair


def _host_env(tmp_path, peer: str) -> dict:
    return dict(os.environ, PYTHONPATH=str(REPO), ROS_DOMAIN_ID="42", ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                FASTDDS_BUILTIN_TRANSPORTS="UDPv4", ROS_LOG_DIR=str(tmp_path / "ros_logs"), ROS_STATIC_PEERS=peer)


def _launch(ns: str, env: dict, config, workdir, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "dgn_routing.cli", "launch", str(config),
                             "--duration", "200", "--workdir", str(workdir), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=REPO)


def _log_tails(tmp_path, lines: int = 8) -> dict:
    """The last lines of every process's log on both hosts: what a failure needs (the folders
    do not outlive pytest's cleanup of older runs)."""
    return {f"{log.parent.name}/{log.name}": log.read_text(errors="replace").splitlines()[-lines:]
            for folder in ("split_a", "split_b") for log in sorted((tmp_path / folder).glob("*.log"))}


def _tx_bytes(ns: str, dev: str) -> int:
    out = subprocess.run(["ip", "netns", "exec", ns, "cat", f"/sys/class/net/{dev}/statistics/tx_bytes"],
                         capture_output=True, text=True, check=True)
    return int(out.stdout)


def test_network_split_across_two_namespaced_hosts_crosses_the_link_and_equals_the_simulator(tmp_path, two_hosts):
    (a, (ip_a, dev_a)), (b, (ip_b, dev_b)) = two_hosts.items()
    ticks, seed = 120, 3
    params = NetworkParams(policy="dgn:dgn20", packets=40, ticks=ticks, seed=seed, routers_per_process=5,
                           markers_hz=NO_VIEW, record=str(tmp_path / "split_bag"), status_every=40)
    config = params.to_yaml(tmp_path / "split.yaml")
    sent = {a: _tx_bytes(a, dev_a), b: _tx_bytes(b, dev_b)}
    # host A: clock, policy node, recorder and routers 0-9; host B: routers 10-19
    procs = [_launch(b, _host_env(tmp_path, ip_a), config, tmp_path / "split_b", "--routers", "10-19",
                     "--routers-only"),
             _launch(a, _host_env(tmp_path, ip_b), config, tmp_path / "split_a", "--routers", "0-9")]
    outs = [p.communicate(timeout=260)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    assert f"tick {ticks}:" in outs[-1], (outs, _log_tails(tmp_path))
    crossed = {a: _tx_bytes(a, dev_a) - sent[a], b: _tx_bytes(b, dev_b) - sent[b]}
    split, split_reports = recorded_ended(tmp_path / "split_bag")
    # the run really crossed the link, both ways (a whole run on one host equals the simulator
    # in test_ros's lockstep tests, so equal to the simulator here is equal to one host)
    assert min(crossed.values()) > 200_000, crossed
    assert len(split) > 200
    assert len(split_reports) == 20 * ticks and not any(r.fallback for r in split_reports)
    topo = load_topology("dgn20")
    pol = make_policy("dgn:dgn20", topo)
    assert split == sim_ended(topo, Scenario(packets=40), pol, ticks, seed=seed, spec=pol.spec)
