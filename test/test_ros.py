"""The ROS 2 runtime: real nodes in real processes, checked from their recordings."""

import hashlib
import json
import os
import pickle
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import REPO, spawn_cli
from test_distributed import sim_ended
from test_faults import busiest_link

from dgn_routing.core.observation import ObsSpec
from dgn_routing.core.sim import Scenario
from dgn_routing.core.topology import load_topology
from dgn_routing.learn.registry import make_policy

pytestmark = pytest.mark.ros  # starts ROS processes

SCHEMA = 8  # msg_schemas' SCHEMA_VERSION


@pytest.fixture(scope="module", autouse=True)
def ros_env(tmp_path_factory):
    try:
        import dgn_routing_msgs.msg  # noqa: F401
    except ImportError:
        pytest.fail("dgn_routing_msgs is not built: run `dgn-routing build-interfaces` (the README's install does)")
    saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR")}
    os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 200)  # parallel runs never hear each other
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_LOG_DIR"] = str(tmp_path_factory.mktemp("ros_logs"))
    yield
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def assert_clean(run):
    """No process crashed while the network ran (a rare slow shutdown, SIGKILLed by the
    launcher after its grace period, is tolerated once, not as a pattern)."""
    bad = {n: p.returncode for n, p in run.procs.items() if p.returncode not in (0, -15) and n not in run.killed}
    assert not bad and len(run.killed) <= 1, (bad, run.killed)


# Runs that a test acts on while they go (a swap, a kill, a fault, fuzzing) are paced: a
# network of in-process routers can finish a few hundred ticks before a CLI call starts.
PACE_MS = 30.0
# The live view has tests of its own (test_viz, the fuzzing, the shipped configs); elsewhere it
# only takes CPU from the network under test.
NO_VIEW = 0.0


def wait_for_tick(run, n: int) -> bool:
    """Wait for a clock status line of tick ``n`` or later; False if the run ended first."""
    def reached(line):
        head = line.split(":", 1)[0]
        return head.startswith("tick ") and head[5:].isdigit() and int(head[5:]) >= n

    while not any(reached(line) for line in run.lines):
        if run.procs["clock"].poll() is not None:
            return False
        time.sleep(0.02)
    return True


def last_tick(run) -> int:
    """The tick of the newest clock status line (0 before the first)."""
    heads = (line.split(":", 1)[0] for line in reversed(run.lines))
    return next((int(h[5:]) for h in heads if h.startswith("tick ") and h[5:].isdigit()), 0)


def send_fault_requests(run, topo, changes, gap_s: float = 0.5) -> list[int]:
    """Publish signed link fault requests ``changes`` ([(kind, link)]) to the running network
    from an in-process node, ``gap_s`` apart; returns when (wall ns) each went out."""
    import rclpy
    from dgn_routing_msgs.msg import FaultRequest
    from rclpy.node import Node

    from dgn_routing.protocol.authority import Signer
    from dgn_routing.ros.common import RELIABLE, TOPIC_FAULT_REQUEST
    from dgn_routing.ros.swap import fault_request

    rclpy.init()
    try:
        node = Node("test_operator")
        pub = node.create_publisher(FaultRequest, TOPIC_FAULT_REQUEST, RELIABLE)
        deadline = time.time() + 20
        while pub.get_subscription_count() < 1 and time.time() < deadline:
            time.sleep(0.05)
        operator, sent = Signer.from_file(run.params.operator_key), []
        for kind, link in changes:
            pub.publish(fault_request(kind, link, topo.name, operator))
            sent.append(time.time_ns())
            time.sleep(gap_s)
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return sent


def assert_books_balance(t: dict) -> None:
    """Every injected packet delivered, in flight or lost, each once (analyze's totals)."""
    assert not t["ended_twice"], t["ended_twice"]  # a packet that ended twice names where
    assert t["unaccounted"] == 0, t["unaccounted"]
    assert t["injected"] == t["delivered"] + t["in_flight"] + sum(t["lost"].values()), t


def run_network(tmp_path, name, **kw):
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams

    kw.setdefault("markers_hz", NO_VIEW)
    params = NetworkParams(record=str(tmp_path / f"{name}_bag"), status_every=50, **kw)
    run = launch(params, duration=240, workdir=tmp_path / f"{name}_logs", quiet=True)
    codes = {n: p.returncode for n, p in run.procs.items()}
    bad = {n: c for n, c in codes.items() if c not in (0, -15) and n not in run.killed}  # no crash
    assert len(run.killed) <= 1, run.killed  # a rare slow shutdown is tolerated, not a pattern
    assert not bad, (bad, [(p.name, p.read_text()[-2000:])
                                                             for p in (tmp_path / f"{name}_logs").glob("*.log")])
    return tmp_path / f"{name}_bag"


def recorded_ended(bag):
    from dgn_routing.tools.analyze import read_recording

    reports = [m for m in read_recording(bag)["/dgn/reports"] if m.tick > 0]
    ended = sorted((int(e.tick), int(e.slot), int(e.pid), int(e.delay) if e.reason == "delivered" else -1)
                   for r in reports for e in r.ended)
    return ended, reports


@pytest.fixture(scope="module")
def relations_checkpoint(tmp_path_factory):
    """A briefly trained DGN with the relevance-first neighbourhood and relation codes."""
    from dgn_routing.learn.dqn import train
    from dgn_routing.learn.hparams import config_from

    cfg = config_from(packets=40, steps=300, envs=2, hidden=32, heads=4, minibatch=4, buffer_size=800,
                      learning_starts=50, eval_every=300, eval_steps=60, eval_envs=1, threads=1,
                      neighbourhood="relevance", relations=True)
    return f"dgn:{train(cfg, tmp_path_factory.mktemp('relations'), progress=False).final_checkpoint}"


@pytest.mark.parametrize("policy,per_process,packets,policy_nodes,colocated", [
    ("shortest-bl", 1, 40, 1, False),  # one process per router: 20 router processes
    ("dgn:dgn20", 5, 40, 2, False),  # routers grouped, DGN from two policy nodes (both answer; they must agree)
    ("dgn:dgn20", 10, 40, 1, True),  # two processes, each with its own policy node called directly
    ("relations", 4, 40, 1, False),  # rows with relation codes, neighbourhoods by relevance, across processes
])
def test_lockstep_network_delivers_exactly_what_the_simulator_delivers(tmp_path, policy, per_process, packets,
                                                                       policy_nodes, colocated, request):
    observation = {}
    if policy == "relations":
        policy = request.getfixturevalue("relations_checkpoint")
        observation = dict(neighbourhood="relevance", relations=True)
    ticks = 150
    bag = run_network(tmp_path, "net", policy=policy, routers_per_process=per_process, packets=packets, ticks=ticks,
                      seed=7, policy_nodes=policy_nodes, policy_colocated=colocated, **observation)
    got, reports = recorded_ended(bag)
    topo = load_topology("dgn20")
    pol = make_policy(policy, topo)
    expected = sim_ended(topo, Scenario(packets=packets), pol, ticks, seed=7, spec=getattr(pol, "spec", None))
    assert len(expected) > 200
    assert got == expected
    assert len(reports) == 20 * ticks and not any(r.fallback for r in reports)
    if policy.startswith("dgn:"):
        assert {r.policy_name for r in reports if r.decisions} == {policy}


# the policy node apart from the routers / in the routers' process
# (5 co-located: four policy nodes, and one broadcast of the swap, the keeper's)
@pytest.mark.parametrize("per_process,colocated", [(10, False), (5, True)])
def test_live_swap_mid_run_new_version_after_no_request_dropped(tmp_path, per_process, colocated):
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams
    from dgn_routing.tools.analyze import analyze_recording

    params = NetworkParams(lockstep_tick_ms=PACE_MS, markers_hz=NO_VIEW,
                           policy="dgn:dgn20", packets=40, ticks=450, routers_per_process=per_process,
                           policy_colocated=colocated, record=str(tmp_path / "bag"), status_every=20)
    swap_result = []

    def swap_when_running(run):
        if not wait_for_tick(run, 100):
            return
        # (a swap is a new process: python, rclpy, discovery; on a loaded machine that took over 6 s,
        # 200 ticks here, so the run goes on for 350 ticks after the swap starts)
        swap_result.append(spawn_cli("swap", "--policy", "dgn:general", "--key", run.params.operator_key, timeout=60))

    run = launch(params, duration=240, workdir=tmp_path / "logs", quiet=False, on_started=swap_when_running)
    assert_clean(run)
    assert swap_result and swap_result[0].returncode == 0, swap_result
    assert "swapped to dgn:general v2" in swap_result[0].stdout
    result = analyze_recording(tmp_path / "bag")
    totals = result["totals"]
    timeline = totals["policy_timeline"]
    assert [e["policy"] for e in timeline] == ["dgn:dgn20 v1", "dgn:general v2"]
    _, reports = recorded_ended(tmp_path / "bag")
    switch = timeline[1]["first_tick"]
    assert switch > 100
    # each policy node swaps between its batches, and co-located ones each take the broadcast when it
    # reaches their process: a tick's routers may straddle the swap, but no router ever goes back
    used = {}
    for r in sorted(reports, key=lambda r: r.tick):
        if r.decisions:
            used.setdefault(r.router, []).append((r.policy_name, r.policy_version))
    assert len(used) == 20
    for router, versions in used.items():
        assert ("dgn:general", 2) in versions, router
        first_new = versions.index(("dgn:general", 2))
        assert set(versions[:first_new]) == {("dgn:dgn20", 1)}, router
        assert set(versions[first_new:]) == {("dgn:general", 2)}, router
    assert totals["fallback_decisions"] == 0  # every request was answered
    assert len(reports) == 20 * params.ticks
    assert_books_balance(totals)
    assert [w["version"] for w in totals["weights_broadcasts"]] == [2]
    from dgn_routing.tools.analyze import read_recording

    assert len(read_recording(tmp_path / "bag")["/dgn/weights"]) == 1  # broadcast once, by the keeper


def test_policy_node_paused_routers_fall_back_then_resume_dgn(tmp_path):
    import signal

    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams

    # (the routers fall back at once while the policy is silent, so ticks go on at the pace;
    # a paused reader hears again only at its writers' next heartbeat, up to 3 s after it
    # runs again, so the run goes on for 12 s of ticks after the pause)
    params = NetworkParams(lockstep_tick_ms=PACE_MS, markers_hz=NO_VIEW,
                           policy="dgn:dgn20", packets=20, ticks=450, routers_per_process=20, status_every=10,
                           policy_deadline_ms=300, record=str(tmp_path / "bag"))

    def pause_policy(run):
        if not wait_for_tick(run, 30):
            return
        pid = run.procs["policy_0"].pid
        os.kill(pid, signal.SIGSTOP)  # the policy node stops answering
        time.sleep(2.0)
        os.kill(pid, signal.SIGCONT)

    run = launch(params, duration=240, workdir=tmp_path / "logs", quiet=False, on_started=pause_policy)
    assert_clean(run)
    _, reports = recorded_ended(tmp_path / "bag")
    assert len(reports) == 20 * params.ticks  # nothing got stuck
    deciding = sorted((r for r in reports if r.decisions), key=lambda r: r.tick)
    # (a first decision can miss the deadline on a loaded machine; the pause starts after tick 30)
    fallback_ticks = [r.tick for r in deciding if r.fallback and r.tick >= 30]
    assert fallback_ticks and all(r.policy_name == "shortest-bl" for r in deciding if r.fallback)
    dgn_ticks = [r.tick for r in deciding if not r.fallback]
    assert min(dgn_ticks) < min(fallback_ticks) and max(dgn_ticks) > max(fallback_ticks)  # DGN resumed
    log = (tmp_path / "logs" / "routers_0-19.log").read_text()
    assert "shortest-path-with-bandwidth-limit decides" in log and "the policy answers again" in log
    # taken for silent at the first miss: the other fallback ticks did not wait out the deadline
    waited = {r.tick for r in deciding if r.latency_ms >= params.policy_deadline_ms}
    assert 1 <= len(waited) <= 2 and len(set(fallback_ticks)) > len(waited) + 5, (sorted(waited), fallback_ticks)


def test_recording_reads_back_with_another_reader_mcap_ros2(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    bag = run_network(tmp_path, "rec", policy="shortest-bl", routers_per_process=20, packets=20, ticks=30)
    meta = (bag / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in meta
    mcap_file = next(bag.glob("*.mcap"))
    ticks, reports, schemas = [], [], set()
    with open(mcap_file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _message, msg in reader.iter_decoded_messages(topics=["/dgn/tick", "/dgn/reports"]):
            schemas.add((channel.topic, schema.name))
            if channel.topic == "/dgn/tick":
                ticks.append(msg)
            else:  # a process's reports, sent together
                reports.extend(msg.reports)
    assert schemas == {("/dgn/tick", "dgn_routing_msgs/msg/Tick"), ("/dgn/reports", "dgn_routing_msgs/msg/TickReports")}
    assert [m.tick for m in ticks][:3] == [1, 2, 3] and max(m.tick for m in ticks) == 31  # 30 ticks, then stop
    got, _ = recorded_ended(bag)
    delivered_mcap = sorted((int(e.tick), int(e.slot), int(e.pid), int(e.delay))
                            for r in reports if r.tick > 0 for e in r.ended)
    assert delivered_mcap == got and len(got) > 20


def test_analyze_json_totals_account_for_every_packet(tmp_path):
    bag = run_network(tmp_path, "acc", policy="shortest-bl", routers_per_process=20, packets=30, ticks=60, ttl=15)
    proc = spawn_cli("analyze", str(bag), "--json", "--out", str(tmp_path / "report"))
    assert proc.returncode == 0, proc.stderr
    t = json.loads(proc.stdout)
    assert_books_balance(t)
    assert t["lost"].get("ttl", 0) > 0 and t["unaccounted"] == 0
    assert 0 < t["mean_delay"] < 15 and t["throughput"] > 0.5
    # lockstep: a replacement enters the tick after its packet ends, so after a tick the network
    # holds every slot but the ones that ended in it; Little's law (lambda * W) says about as many
    lit = t["little"]
    assert lit["ticks"] == 60 and abs(lit["in_network_mean"] - (30 - lit["ended_per_tick"])) < 1e-6, lit
    assert abs(lit["lambda_times_w"] - lit["in_network_mean"]) < 0.1 * lit["in_network_mean"], lit
    assert (tmp_path / "report.md").is_file() and (tmp_path / "report.png").stat().st_size > 1000


# --- bad input -------------------------------------------------------------------------

LATE_LISTENER = r"""
import sys, time
import rclpy
from dgn_routing_msgs.msg import RouterExchange
from dgn_routing.ros.common import RELIABLE
rclpy.init()
node = rclpy.create_node("late_listener")
parts = []
node.create_subscription(RouterExchange, "/dgn/process_0/exchange", lambda m: parts.append(len(m.sender)), RELIABLE)
end = time.time() + float(sys.argv[1])
while time.time() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
print(len(parts), sum(parts))
"""


def test_a_listener_that_joins_a_running_network_sees_the_exchanges_of_one_process(tmp_path):
    """All routers in one process send no exchange message while nobody listens; a listener
    (``ros2 topic echo``, say) that joins mid-run gets each round's parts from then on: its
    writer's matched event tells the process, with no timer that looks."""
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams

    params = NetworkParams(lockstep_tick_ms=PACE_MS, markers_hz=NO_VIEW, policy="shortest-bl", packets=20,
                           ticks=300, routers_per_process=20, status_every=10)
    heard = {}

    def listen(run):
        if wait_for_tick(run, 60):
            heard["at"] = last_tick(run)
            heard["out"] = subprocess.run([sys.executable, "-c", LATE_LISTENER, "3"], capture_output=True,
                                          text=True, timeout=60).stdout

    run = launch(params, duration=240, workdir=tmp_path / "logs", quiet=False, on_started=listen)
    assert_clean(run)
    messages, parts = (int(x) for x in heard["out"].split())
    assert messages > 10 and parts >= 20 * messages // 2, heard  # rounds of all 20 routers, from 3 s of ticks
    log = (tmp_path / "logs" / "routers_0-19.log").read_text()
    published = int(log.split("exchange messages: ")[1].split(" published")[0])
    # none before the listener came (at tick 60 or later, 3 rounds a tick at most)
    assert messages <= published <= 3 * (params.ticks - heard["at"]), (published, heard)


def test_a_router_two_processes_claim_is_an_error_its_neighbours_name(tmp_path):
    """Each host keeps its own --routers lists, and a router's process is found in the ROS
    graph: a router that two processes serve (here router 5, by processes of routers 5 and
    4-5) is an error that a neighbour's process names, and no process crashes, even when
    it had found the first before the second started (seen failing in a fresh clone). A
    process that cannot start says what it waits for."""
    from dgn_routing.ros.params import NetworkParams

    config = NetworkParams(policy="shortest-bl", packets=20).to_yaml(tmp_path / "network.yaml")
    procs, logs = {}, {}
    try:
        for routers in ("1", "5", "4,5"):  # the second claim comes after router 1's process placed 5
            logs[routers] = (tmp_path / f"routers_{routers}.log").open("w")
            procs[routers] = subprocess.Popen([sys.executable, "-m", "dgn_routing.ros.router_node", "--config",
                                               str(config), "--routers", routers], stdout=logs[routers],
                                              stderr=subprocess.STDOUT, cwd=REPO)
            if routers == "5":
                time.sleep(4.0)
        text, end = "", time.time() + 40
        # the error, then (10 s into the wait) what the process still waits for
        while not ("served by more than one process" in text and "not ready after" in text) and time.time() < end:
            time.sleep(0.2)
            text = (tmp_path / "routers_1.log").read_text()
        assert all(p.poll() is None for p in procs.values())  # an error to fix, not a crash
    finally:
        for p in procs.values():
            p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:  # (fails the test, but leaves no process loading the next)
                p.kill()
                raise
        for f in logs.values():
            f.close()
    line = next(x for x in text.splitlines() if "served by more than one process" in x)
    assert "router 5 is served by more than one process" in line and "router_4" in line and "router_5" in line
    # router 1's neighbours 2 and 15 have no process, and 5 has two: the wait names all three
    waiting = next(x for x in text.splitlines() if "not ready after" in x)
    assert "waiting for the processes of neighbouring routers [2, 5, 15]" in waiting, waiting


def test_bad_launch_input_fails_before_anything_starts(tmp_path):
    bad_key = tmp_path / "bad_key.yaml"
    bad_key.write_text("dgn_routing:\n  ros__parameters:\n    topology: dgn20\n    packetz: 20\n")
    proc = spawn_cli("launch", str(bad_key))
    assert proc.returncode == 2 and "'packetz' do not exist" in proc.stderr
    bad_policy = tmp_path / "bad_policy.yaml"
    bad_policy.write_text("dgn_routing:\n  ros__parameters:\n    policy: dgn:no_such_model\n")
    proc = spawn_cli("launch", str(bad_policy))
    assert proc.returncode == 2 and "no_such_model" in proc.stderr
    bad_groups = tmp_path / "bad_groups.yaml"
    bad_groups.write_text("dgn_routing:\n  ros__parameters:\n    router_assignment: random\n")
    proc = spawn_cli("launch", str(bad_groups))
    assert proc.returncode == 2 and "router_assignment 'random': choose partition or consecutive" in proc.stderr
    ok = tmp_path / "ok.yaml"
    ok.write_text("dgn_routing:\n  ros__parameters:\n    policy: shortest-bl\n")
    env = dict(os.environ, PYTHONPATH=str(REPO), DGN_ROUTING_EXECUTOR="multi")
    proc = subprocess.run([sys.executable, "-m", "dgn_routing.cli", "launch", str(ok)], capture_output=True, text=True,
                          timeout=60, cwd=REPO, env=env)
    assert proc.returncode == 2 and "DGN_ROUTING_EXECUTOR='multi': choose one of events, single-threaded" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "dgn_routing.ros.router_node", "--config", str(ok),
                           "--routers", "3,99"],
                          capture_output=True, text=True, timeout=60, env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.returncode == 2 and "99" in proc.stderr and "not in dgn20" in proc.stderr


def _keys(folder):
    """(trust: the trainer's key for weights, the operator's for swaps; trainer signer; a stranger's signer)"""
    from dgn_routing.protocol.authority import Signer, Trust, keygen

    keys = keygen(folder / "keys")
    stranger = keygen(folder / "stranger", names=("trainer",))
    trust = Trust.from_files(weights=[keys["trainer"][1]], swaps=[keys["operator"][1]])
    return trust, Signer.from_file(keys["trainer"][0]), Signer.from_file(stranger["trainer"][0])


def _policy_node(trust=None):
    import rclpy

    from dgn_routing.ros.policy_node import PolicyNode

    if not rclpy.ok():
        rclpy.init()
    topo = load_topology("dgn20")
    return PolicyNode("test_policy_node", "dgn:dgn20", topo, ObsSpec.for_topology(topo), trust=trust)


def test_one_keeper_re_broadcasts_weights_the_others_follow_and_a_late_node_gets_them(tmp_path):
    """N policy nodes each re-broadcasting what they took made a swap O(N²) deliveries: only
    the keeper does, so the weights still outlive the node that first sent them."""
    import rclpy
    from dgn_routing_msgs.msg import WeightsBroadcast
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from dgn_routing.ros.common import LATCHED, TOPIC_WEIGHTS
    from dgn_routing.ros.executor import make_executor
    from dgn_routing.ros.policy_node import PolicyNode, weights_message

    trust, trainer, _ = _keys(tmp_path)
    if not rclpy.ok():
        rclpy.init()
    topo = load_topology("dgn20")
    nodes = [PolicyNode(f"policy_{i}", "dgn:dgn20", topo, ObsSpec.for_topology(topo), serve_requests=False,
                        trust=trust, keeper=i == 0)
             for i in range(3)]
    sender = rclpy.create_node("test_trainer")
    seen = []
    listener = rclpy.create_node("test_listener")
    deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)  # (LATCHED keeps one: two close ones count once)
    listener.create_subscription(WeightsBroadcast, TOPIC_WEIGHTS, lambda m: seen.append(int(m.version)), deep)
    pub = sender.create_publisher(WeightsBroadcast, TOPIC_WEIGHTS, LATCHED)
    ex = make_executor()
    for n in [*nodes, sender, listener]:
        ex.add_node(n)

    def spin_until(done, seconds=20.0):
        end = time.time() + seconds
        while time.time() < end and not done():
            ex.spin_once(timeout_sec=0.05)
        return done()

    try:
        assert spin_until(lambda: pub.get_subscription_count() >= 4)
        pub.publish(weights_message("general", 5, "dgn20", trainer))
        assert spin_until(lambda: all(n.version == 5 for n in nodes))
        spin_until(lambda: False, 1.5)  # whatever else would come
        assert seen == [5, 5]  # the trainer's, and the keeper's: no other node sent it again
        ex.remove_node(sender)
        sender.destroy_node()  # its first publisher gone ...
        late = PolicyNode("policy_late", "dgn:dgn20", topo, ObsSpec.for_topology(topo), serve_requests=False,
                          trust=trust)
        nodes.append(late)
        ex.add_node(late)
        assert spin_until(lambda: late.version == 5) and late.policy_name == "dgn:general"  # ... the keeper's copy
    finally:
        ex.shutdown()
        for n in [*nodes, listener]:
            n.destroy_node()
        rclpy.try_shutdown()  # no writer of this test may outlive it: later networks share the domain


def test_a_policy_node_greets_a_process_whose_reader_matched_before_the_node_spun():
    """A router process that starts before the policy node matches its answers writer while
    the node is still loading: the EventsExecutor then reports that match with a change of 0.
    The process is ready only once greeted, so a node that greeted only on a change of 1 left
    it waiting for good (seen in CI: a network that never started)."""
    import rclpy
    from dgn_routing_msgs.msg import InferenceResponse

    from dgn_routing.ros.common import ANSWERS, GREETING, response_topic
    from dgn_routing.ros.executor import make_executor

    if not rclpy.ok():
        rclpy.init()
    process = rclpy.create_node("test_router_process")
    greetings = []
    process.create_subscription(InferenceResponse, response_topic(0),
                                lambda m: greetings.append(int(m.request_id)) if m.request_id & GREETING else None,
                                ANSWERS)
    policy = _policy_node()
    ex = make_executor()
    try:
        end = time.time() + 10
        while policy.pubs[0].get_subscription_count() < 1 and time.time() < end:
            time.sleep(0.05)  # matched from the writer's side, with no executor yet
        assert policy.pubs[0].get_subscription_count() == 1
        for n in (policy, process):
            ex.add_node(n)
        end = time.time() + 5
        while not greetings and time.time() < end:
            ex.spin_once(timeout_sec=0.05)
        assert greetings and all(g == policy.greeting for g in greetings)
    finally:
        ex.shutdown()
        for n in (policy, process):
            n.destroy_node()
        rclpy.try_shutdown()


def test_a_burst_of_strangers_answers_does_not_push_out_a_good_one_before_the_router_takes_it():
    """Anyone may publish on a router's answers topic. A good answer, then a burst of 60 bad
    ones from another writer, all before the router's turn: the reader still holds the good
    one (a keep-last-8 reader, as before, had only the burst's last 8)."""
    import rclpy
    from dgn_routing_msgs.msg import InferenceResponse

    from dgn_routing.ros.common import ANSWERS, ANSWERS_READER, response_topic
    from dgn_routing.ros.executor import make_executor

    if not rclpy.ok():
        rclpy.init()
    router = rclpy.create_node("test_router_answers")
    got = []
    router.create_subscription(InferenceResponse, response_topic(0), lambda m: got.append(int(m.request_id)),
                               ANSWERS_READER)
    policy, stranger = (router.create_publisher(InferenceResponse, response_topic(0), ANSWERS) for _ in range(2))
    ex = make_executor()
    try:
        end = time.time() + 10
        while min(policy.get_subscription_count(), stranger.get_subscription_count()) < 1 and time.time() < end:
            time.sleep(0.05)
        policy.publish(InferenceResponse(request_id=7))
        time.sleep(0.3)  # delivered to the reader's history, not yet taken
        for i in range(60):
            stranger.publish(InferenceResponse(request_id=1000 + i))
        time.sleep(0.5)
        ex.add_node(router)
        end = time.time() + 5
        while len(got) < 61 and time.time() < end:
            ex.spin_once(timeout_sec=0.05)
        assert 7 in got and len(got) == 61, got[:10]
    finally:
        ex.shutdown()
        router.destroy_node()
        rclpy.try_shutdown()


def matched_tick_topic(node, topic: str, on_tick):
    """A guarded subscription (common.subscribe) to ``topic`` on ``node``, and a publisher of
    Ticks on it, matched: (subscription, publisher, its bad-message log)."""
    from dgn_routing_msgs.msg import Tick

    from dgn_routing.ros.common import RELIABLE, BadMessageLog, subscribe

    bad = BadMessageLog(node.get_logger())
    sub = subscribe(node, Tick, topic, on_tick, RELIABLE, bad)
    pub = node.create_publisher(Tick, topic, RELIABLE)
    end = time.time() + 10
    while pub.get_subscription_count() < 1 and time.time() < end:
        time.sleep(0.05)
    return sub, pub, bad


def test_a_turn_of_the_spin_loop_takes_every_ready_message_before_its_work():
    """The work after a turn (a router process's deliveries, a policy node's batch) sees
    every message that had come by then, though the executor runs one ready subscription
    a poll: a callback publishes one message on each of 20 topics and holds the loop while
    they arrive, and the work's first call after it must find all 20 taken."""
    import rclpy
    from dgn_routing_msgs.msg import Tick

    from dgn_routing.ros.common import RELIABLE, BadMessageLog, spin, subscribe

    if not rclpy.ok():
        rclpy.init()
    node = rclpy.create_node("turn_test")
    got, seen_by_work = [], []
    bad = BadMessageLog(node.get_logger())
    subs = [subscribe(node, Tick, f"/test/turn_{t}", lambda m: got.append(int(m.tick)), RELIABLE, bad)
            for t in range(20)]
    pubs = [node.create_publisher(Tick, f"/test/turn_{t}", RELIABLE) for t in range(20)]

    def on_go(msg):
        for t, pub in enumerate(pubs):
            pub.publish(Tick(schema_version=SCHEMA, tick=t))
        time.sleep(0.1)  # (they arrive within milliseconds)

    subs.append(subscribe(node, Tick, "/test/go", on_go, RELIABLE, bad))
    starter = rclpy.create_node("turn_test_starter")  # not spun: it only publishes, from a thread
    go = starter.create_publisher(Tick, "/test/go", RELIABLE)
    end = time.time() + 10
    while any(s.get_publisher_count() < 1 for s in subs) and time.time() < end:
        time.sleep(0.05)
    # sent once the loop waits, so "go" comes as a message of its own turn
    threading.Timer(0.5, lambda: go.publish(Tick(schema_version=SCHEMA, tick=0))).start()

    def work():
        seen_by_work.append(len(got))

    spin([node], until=lambda: len(got) == 20 or time.time() > end, after_callback=work,
         on_exit=starter.destroy_node)
    assert sorted(got) == list(range(20))
    assert [n for n in seen_by_work if n > 0] == [20], seen_by_work


STUCK_TEARDOWN = r"""
import sys, time
from rclpy.node import Node
from dgn_routing.ros import common
common.TEARDOWN_S = 1.0
common.init_ros()
node = Node("stuck_teardown")
node.destroy_node = lambda: time.sleep(3600)  # a teardown that never ends
print("spinning", flush=True)
common.spin([node])
print("returned", flush=True)
"""


def test_a_process_whose_ros_teardown_hangs_still_ends_after_sigterm():
    """A router process told to stop before it was ready once spun in the EventsExecutor's
    teardown for 45 minutes at 68% CPU, outliving its test and loading every run after it.
    Past ``TEARDOWN_S`` of teardown the process dumps its stacks and ends, whatever hangs."""
    import signal

    proc = subprocess.Popen([sys.executable, "-c", STUCK_TEARDOWN], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO)
    try:
        assert proc.stdout.readline().strip() == "spinning"
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, (out, err)
    assert "returned" not in out and "Timeout" in err, err


BURSTER = r"""
import random, sys, time
import rclpy
from rclpy.node import Node
from dgn_routing_msgs.msg import Tick
from dgn_routing.ros.common import RELIABLE, BadMessageLog, init_ros, spin, subscribe
init_ros()
node = Node("burster")
pub = node.create_publisher(Tick, "/test/burst", RELIABLE)  # (ANSWERS keeps 8: a 9th would push one out)
random.seed(0)

def on_go(msg):
    for i in range(9):  # a burst of answers, as a policy node sends them
        pub.publish(Tick(schema_version=msg.schema_version, tick=msg.tick * 9 + i))
        time.sleep(random.random() * 0.001)
    if msg.stop:
        sys.exit(0)

subscribe(node, Tick, "/test/go", on_go, RELIABLE, BadMessageLog(node.get_logger()))
spin([node])
"""


def test_spin_leaves_no_message_of_a_burst_unread():
    """The kind of traffic that the EventsExecutor was once taken to leave a message of
    unread (a process's answers, 9 back to back to another process). Each burst here is
    asked for only once the last one is complete, so a message left unread would wait for
    good, and common.spin has no read of its own besides the executor's: every one of 1500
    bursts must be read, and soon. The topic keeps more than a burst: with the answers'
    history of 8, a burst of 9 to a busy reader lost its first message for good (seen once
    here), which no executor can read, and which was what had been seen."""
    import rclpy
    from dgn_routing_msgs.msg import Tick
    from rclpy.node import Node

    from dgn_routing.ros.common import RELIABLE, BadMessageLog, spin, subscribe

    bursts = 1500
    echo = subprocess.Popen([sys.executable, "-c", BURSTER])
    try:
        if not rclpy.ok():
            rclpy.init()
        node = Node("burst_receiver")
        go = node.create_publisher(Tick, "/test/go", RELIABLE)
        state = {"burst": -1, "got": [], "asked_at": 0.0, "slowest": 0.0, "stalled": False}

        def ask():
            state["burst"] += 1
            state["asked_at"] = time.monotonic()
            go.publish(Tick(schema_version=SCHEMA, tick=state["burst"], stop=state["burst"] == bursts - 1))

        def on_burst(msg):
            state["got"].append(int(msg.tick))
            t = time.perf_counter()
            while time.perf_counter() - t < 0.0005:  # busy, as a router's callback is
                pass
            if len(state["got"]) == 9 * (state["burst"] + 1):
                state["slowest"] = max(state["slowest"], time.monotonic() - state["asked_at"])
                if state["burst"] < bursts - 1:
                    ask()

        sub = subscribe(node, Tick, "/test/burst", on_burst, RELIABLE, BadMessageLog(node.get_logger()))

        def check():
            if state["burst"] < 0:
                if go.get_subscription_count() >= 1 and sub.get_publisher_count() >= 1:
                    ask()
            elif time.monotonic() - state["asked_at"] > 2.0:
                state["stalled"] = True

        node.create_timer(0.05, check)
        end = time.monotonic() + 120

        def done():
            return len(state["got"]) == 9 * bursts or state["stalled"] or time.monotonic() > end

        spin([node], until=done)
    finally:
        echo.kill()
        echo.wait()
    assert not state["stalled"], f"burst {state['burst']} stalled with {len(state['got']) % 9} of 9 read"
    assert state["got"] == list(range(9 * bursts))  # every message once, in order
    assert state["slowest"] < 1.0, state["slowest"]


def test_a_subscription_drops_a_protocol_violation_and_lets_a_bug_end_the_process():
    """Only a message's own fault is caught: a ProtocolViolation (BadMessage is one) is
    counted and dropped, and the next message goes in; any other exception in a callback
    comes out of the spin, so the process ends and respawn restarts it."""
    import rclpy
    from dgn_routing_msgs.msg import Tick

    from dgn_routing.protocol.payloads import ProtocolViolation
    from dgn_routing.ros.executor import make_executor

    if not rclpy.ok():
        rclpy.init()
    node = rclpy.create_node("guard_test")
    ex = make_executor()
    ex.add_node(node)
    try:
        got = []

        def on_tick(m):
            if m.tick == 1:
                raise ProtocolViolation("tick 1 breaks the rules")
            if m.tick == 3:
                raise KeyError("a bug")
            got.append(int(m.tick))

        _, pub, bad = matched_tick_topic(node, "/test/guard", on_tick)
        for t in (1, 2, 3):
            pub.publish(Tick(schema_version=SCHEMA, tick=t))
        with pytest.raises(KeyError, match="a bug"):
            end = time.time() + 10
            while time.time() < end:
                ex.spin_once(timeout_sec=0.05)
        assert got == [2] and bad.total == 1
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


def test_policy_node_rejects_bad_weights_and_keeps_the_old_policy(tmp_path):
    import rclpy
    import torch
    from safetensors.torch import save

    from dgn_routing.ros.policy_node import sign_weights, weights_message

    trust, trainer, stranger = _keys(tmp_path)
    node = _policy_node(trust)
    try:
        good = weights_message("general", 5, "dgn20", trainer)
        before = node.policy  # a swap replaces it whole (the weights are copied in)

        def variant(**kw):  # signed by the trusted trainer: what is wrong is the content
            msg = weights_message("general", 5, "dgn20")
            for k, v in kw.items():
                setattr(msg, k, v)
            return sign_weights(msg, trainer)

        sidecar = json.loads(good.sidecar_json)
        tensors = {k: v.clone() for k, v in load_tensors(bytes(good.safetensors)).items()}
        nan = {k: v.clone() for k, v in tensors.items()}
        next(iter(nan.values())).view(-1)[0] = float("nan")
        nan_bytes = save(nan)
        wrong_shape = dict(tensors)
        key = next(iter(wrong_shape))
        wrong_shape[key] = torch.zeros(3, 3)
        shape_bytes = save(wrong_shape)
        executed = []
        pickle_bytes = pickle.dumps(_Boom(executed))
        narrow = dict(sidecar, obs_spec=dict(sidecar["obs_spec"], neighbours=5))
        announced_wrong = variant()
        announced_wrong.sha256 = "0" * 64  # (the signature covers the bytes' own hash, not this field)
        cases = {
            "hash": announced_wrong,
            "nan": variant(safetensors=nan_bytes, sha256=hashlib.sha256(nan_bytes).hexdigest(),
                           sidecar_json=json.dumps(dict(sidecar, sha256=hashlib.sha256(nan_bytes).hexdigest()))),
            "shape": variant(safetensors=shape_bytes, sha256=hashlib.sha256(shape_bytes).hexdigest(),
                             sidecar_json=json.dumps(dict(sidecar, sha256=hashlib.sha256(shape_bytes).hexdigest()))),
            "pickle": variant(safetensors=pickle_bytes, sha256=hashlib.sha256(pickle_bytes).hexdigest(),
                              sidecar_json=json.dumps(dict(sidecar, sha256=hashlib.sha256(pickle_bytes).hexdigest()))),
            "spec": variant(sidecar_json=json.dumps(narrow)),
            "schema": variant(schema_version=99),
        }
        from rclpy.serialization import serialize_message

        from dgn_routing.ros.common import TOPIC_WEIGHTS

        weights_sub = next(s for s in node.subscriptions if s.topic_name == TOPIC_WEIGHTS)

        def deliver(msg):  # as off the wire: the subscription's guard, then the callback
            weights_sub.callback(serialize_message(msg))

        for label, msg in cases.items():
            deliver(msg)
            assert node.version == 1 and node.policy_name == "dgn:dgn20", label
        reasons = [s["reason"] for s in node.swaps]
        assert len(reasons) == 5  # the wrong schema version is dropped before validation
        assert any("hash" in r for r in reasons) and any("NaN" in r for r in reasons)
        assert any("shape" in r for r in reasons) and any("not a safetensors file" in r for r in reasons)
        assert any("neighbours" in r for r in reasons)
        assert not executed  # the pickle payload never ran
        assert node.policy is before and node.sha == before.sidecar["sha256"]
        assert node.bad.total == 1  # the wrong schema version, counted
        assert node.bad._seen == {("dgn:general", TOPIC_WEIGHTS)}  # and logged as from the broadcast's name
        assert node.rejected == 0
        # authority: each refused before anything else, counted, the policy unchanged
        unsigned = weights_message("general", 5, "dgn20")
        lockout = weights_message("general", 4294967295, "dgn20")
        forged = weights_message("general", 4294967295, "dgn20", stranger)
        tampered = weights_message("general", 5, "dgn20", trainer)
        tampered.name = "dgn:evil"
        elsewhere = weights_message("general", 5, "Arpanet19728", trainer)
        for msg in (unsigned, lockout, forged, tampered, elsewhere):
            deliver(msg)
            assert node.version == 1 and node.policy_name == "dgn:dgn20"
        assert node.rejected == 5 and len(node.swaps) == 5  # none reached validation
        assert {signer for signer, topic in node.bad._seen if topic == TOPIC_WEIGHTS} >= {"(unsigned)", stranger.key_id}
        deliver(good)
        assert node.version == 5 and node.policy_name == "dgn:general" and node.swaps[-1]["accepted"]
        deliver(weights_message("dgn20", 4, "dgn20", trainer))  # signed, but older: a replay is not newer
        assert node.version == 5 and node.policy_name == "dgn:general"
        deliver(weights_message("dgn20", 6, "dgn20", trainer))  # the next signed generation still goes in
        assert node.version == 6 and node.policy_name == "dgn:dgn20"
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def load_tensors(data):
    from safetensors.torch import load

    return load(data)


class _Boom:
    """Unpickling this would run os.system; the test records whether it ever ran."""

    def __init__(self, log):
        self.log = log

    def __reduce__(self):
        return (self.log.append, ("executed",))


@pytest.mark.parametrize("name,scenario,groups", [
    ("dgn:dgn20", Scenario(packets=40), [range(0, 7), range(7, 14), range(14, 20)]),
    ("shortest-bl", Scenario(packets=60, arrival="dispatch", ttl=14), [[r] for r in range(20)]),
])
def test_every_process_message_through_its_bytes_the_protocol_still_equals_the_simulator(name, scenario, groups):
    """Each process's payloads go out as the node sends them (one message a pass, parts of
    several routers and rounds, flat arrays) and each receiving process decodes the parts
    it wants as the node does (validation, skipping the others): the rules then see exactly
    the values they do in memory, so a lockstep run still ends every packet as the
    simulator does."""
    from dgn_routing_msgs.msg import RouterExchange
    from rclpy.serialization import deserialize_message, serialize_message

    from dgn_routing.ros.convert import exchange_msg, exchange_parts
    from test_router_machine import MemoryNetwork, MemoryWire, rows

    topo = load_topology("dgn20")
    policy = make_policy(name, topo)
    spec = getattr(policy, "spec", None)
    if spec is not None:
        scenario = scenario.with_(neighbours=spec.neighbours)
    k = spec.neighbours if spec else scenario.neighbours
    parts_a_message: list[int] = []

    class BytesWire(MemoryWire):
        def flush(self):
            if not self.kept:
                return
            parts = list({(tick, phase, sender): (phase, tick, sender, payload)
                          for _, tick, phase, sender, payload in self.kept}.values())
            data = serialize_message(exchange_msg(self.group.leader, parts))
            parts_a_message.append(len(parts))
            for to_group in {id(self.net.group_of[n]): self.net.group_of[n] for n, *_ in self.kept}.values():
                wanted = {s for s in range(topo.n_routers) if s not in to_group.routers
                          and any(n in to_group.routers for n in topo.nbr_of[s] if n >= 0)}
                got = {(t, ph, s): payload for t, ph, s, payload in exchange_parts(
                    deserialize_message(data, RouterExchange), topo.n_routers, topo.n_links, scenario.packets,
                    self.net.spec.n_features, k, wanted=lambda s, t: s in wanted)}
                assert {s for _, _, s in got} <= wanted
                for n, tick, phase, sender, _ in self.kept:
                    if n in to_group.routers:
                        self.net.between.append((n, tick, phase, sender, got[(tick, phase, sender)]))
            self.kept = []

    decide = None if spec is None else lambda r, table: policy.act(  # noqa: E731
        table.observation(r, topo), None)[0, : table.n_own].astype(np.int64)
    net = MemoryNetwork(topo, scenario, groups, decide=decide, spec=spec, wire_class=BytesWire)
    got = rows(net.lockstep(120, seed=6))
    expected = sim_ended(topo, scenario, policy, 120, 6, spec)
    assert len(expected) > 60
    assert [(t, slot, pid, delay if reason == "delivered" else -1) for t, slot, pid, reason, delay in got] == expected
    # a message holds several routers' parts where a process has several routers at the border
    assert max(parts_a_message) > (1 if len(groups) < topo.n_routers else 0)


def test_a_message_of_mixed_rounds_decodes_to_each_part_it_was_built_from_and_skips_the_unwanted():
    """A free-running process sends whatever its routers finished in one pass: several
    routers, rounds and ticks in one message. Each wanted part comes back as it went in,
    wherever it lies among the others; a receiver that wants only some builds only those."""
    from dgn_routing_msgs.msg import RouterExchange
    from rclpy.serialization import deserialize_message, serialize_message

    from dgn_routing.protocol.distributed import PacketState
    from dgn_routing.protocol.payloads import ClaimsPayload, ObsRow, Phase, RelayPayload, RowsPayload
    from dgn_routing.ros.convert import BadMessage, exchange_msg, exchange_parts

    rng = np.random.default_rng(4)
    f, k, packets = 6, 3, 50

    def row(neighbours=True):
        return ObsRow(int(rng.integers(packets)), rng.random(f, dtype=np.float32),
                      rng.integers(-1, packets, k).tolist() if neighbours else [])

    def claim():
        return (int(rng.integers(30)), PacketState(int(rng.integers(packets)), int(rng.integers(10**6)),
                                                   int(rng.integers(20)), int(rng.integers(20)), float(rng.random()),
                                                   int(rng.integers(500)), 0, -1, int(rng.integers(30))))

    parts = [(Phase.OBS, 9, 1, RowsPayload([row(False) for _ in range(3)])),
             (Phase.RELAY, 8, 2, RelayPayload([row() for _ in range(2)], [row(False) for _ in range(4)])),
             (Phase.CLAIMS, 8, 3, ClaimsPayload([claim() for _ in range(3)])),
             (Phase.OBS, 9, 4, RowsPayload([])),
             (Phase.RELAY, 9, 5, RelayPayload([row() for _ in range(3)], [row(False)])),
             (Phase.CLAIMS, 9, 6, ClaimsPayload([]))]

    def rows_equal(a, b):
        return len(a) == len(b) and all(x.slot == y.slot and np.array_equal(x.features, y.features)
                                        and list(x.neighbours) == list(y.neighbours) for x, y in zip(a, b))

    def same(a, b):
        if isinstance(a, ClaimsPayload):
            return a.claims == b.claims
        return rows_equal(a.rows, b.rows) and rows_equal(getattr(a, "relayed", []), getattr(b, "relayed", []))

    msg = deserialize_message(serialize_message(exchange_msg(0, parts)), RouterExchange)
    for wanted in (None, {2, 6}, {1, 5}, {3}, set()):
        got = exchange_parts(msg, 20, 30, packets, f, k, wanted=None if wanted is None else lambda s, t: s in wanted)
        want = [p for p in parts if wanted is None or p[2] in wanted]
        assert [(t, ph, s) for t, ph, s, _ in got] == [(t, ph, s) for ph, t, s, _ in want]
        assert all(same(a[3], b[3]) for a, b in zip(got, want))
    msg.n_claims = [0, 0, 3, 0, 0, 1]  # a count that does not add up is the whole message's fault
    with pytest.raises(BadMessage, match="claim arrays"):
        exchange_parts(msg, 20, 30, packets, f, k, wanted=lambda s, t: s == 1)


def test_policy_node_answers_requests_the_same_as_in_process_and_counts_bad_ones():
    import rclpy
    from dgn_routing_msgs.msg import InferenceRequest

    from dgn_routing.core.observation import ObsSpec
    from dgn_routing.ros.convert import request_msg

    node = _policy_node()
    try:
        answers = []
        node._respond = lambda msg, actions, error="": answers.append((msg.request_id, actions, error))
        topo = load_topology("dgn20")
        spec = ObsSpec.for_topology(topo, neighbours=3)
        rng = np.random.default_rng(0)
        table = _random_table(rng, spec)
        other = _random_table(rng, spec, rows=7)
        node._on_request(request_msg([(3, table)], 7, 3, 1))
        node._on_request(request_msg([(5, other), (9, table)], 9, 5, 1))  # two routers of one process
        bad = InferenceRequest(schema_version=SCHEMA, obs_version=1, request_id=8, routers=[1], rows=[2], own=[1],
                               n_features=5, n_neighbours=3, n_actions=4)
        node._on_request(bad)
        out_of_table = request_msg([(3, table)], 10, 3, 1)
        out_of_table.neighbours[0] = table.features.shape[0]  # a row beyond the router's own table
        node._on_request(out_of_table)
        node.flush()
        from dataclasses import replace

        node._on_request(request_msg([(4, replace(table, n_own=0))], 11, 4, 1))  # nothing asked: an empty answer
        node.flush()
        got = dict((rid, (a, e)) for rid, a, e in answers)
        policy = make_policy("dgn:dgn20", topo)

        def expected(t, r):
            return policy.act(t.observation(r, topo), None)[0, : t.n_own].astype(np.uint8).tobytes()

        assert got[7] == (expected(table, 3), "")
        assert got[9] == (expected(other, 5) + expected(table, 9), "")  # each router's actions, in order
        assert got[8][0] == b"" and "does not match" in got[8][1]
        assert got[10][0] == b"" and "out of its table's range" in got[10][1]
        assert got[11] == (b"", "")
        assert node.bad.total == 2
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def test_a_request_whose_relation_codes_are_not_codes_is_refused_naming_them():
    from dgn_routing.core.observation import ObsSpec
    from dgn_routing.ros.convert import BadMessage, request_msg, request_rows

    spec = ObsSpec.for_topology(load_topology("dgn20"), neighbours=3, relations=True)
    table = _random_table(np.random.default_rng(1), spec)
    table.features[:, spec.relations_start:] = [[9, 16 * 3 + 4, 0]]  # same router competing; far end of slot 2
    args = (spec.n_features, spec.neighbours, spec.n_actions, 20, spec.relations_start)
    assert request_rows(request_msg([(3, table)], 1, 3, 1), *args).features.shape == table.features.shape
    for code in (2.5, -16, 16 * spec.n_actions):
        bad = table.features.copy()
        bad[4, spec.relations_start + 1] = code
        with pytest.raises(BadMessage, match="relation code that is not a whole number in \\[0, 64\\)"):
            request_rows(request_msg([(3, replace_features(table, bad))], 2, 3, 1), *args)


def replace_features(table, features):
    from dataclasses import replace

    return replace(table, features=features)


def _random_table(rng, spec, rows: int = 9):
    from dgn_routing.protocol.distributed import LocalTable

    n = rows
    feats = rng.random((n, spec.n_features)).astype(np.float32)
    nb = rng.integers(0, n, (n, spec.neighbours))
    mask = rng.random((n, spec.neighbours)) < 0.7
    am = np.ones((n, spec.n_actions), bool)
    return LocalTable(feats, np.where(mask, nb, 0), mask, am, np.arange(n), 4, np.zeros(4, np.int64))


def test_trainer_learns_online_from_transitions_and_the_policy_node_swaps_its_weights(tmp_path):
    from dgn_routing.learn.checkpoint import load_checkpoint

    bag = run_network(tmp_path, "tr", lockstep_tick_ms=PACE_MS, policy="dgn:dgn20", routers_per_process=20,
                      packets=30, ticks=200, trainer=True, trainer_episode_ticks=30, trainer_eval_steps=100,
                      trainer_out=str(tmp_path / "trainer"))
    gens = [json.loads(x) for x in (tmp_path / "trainer" / "generations.jsonl").read_text().splitlines()]
    assert len(gens) >= 2
    assert [g["version"] for g in gens] == list(range(2, 2 + len(gens)))
    assert gens[-1]["replay_records"] >= 60 and gens[-1]["td_loss"] > 0  # one shared buffer of joined ticks
    assert gens[-1]["updates_per_member"] > 10
    model, spec, sidecar = load_checkpoint(tmp_path / "trainer" / "latest")  # loadable as dgn:<path>
    assert sidecar["generation"] == len(gens)
    _, reports = recorded_ended(bag)
    used = {(r.policy_name, r.policy_version) for r in reports if r.decisions and not r.fallback}
    assert ("dgn:dgn20", 1) in used and ("trainer:gen1", 2) in used


@pytest.mark.parametrize("config", ["dgn20_free.yaml", "dgn20_free_fast.yaml"])  # 20 ms timers / chained, co-located
def test_free_running_routers_on_their_own_timers_route_and_account_for_every_packet(tmp_path, config):
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import load_network_params
    from dgn_routing.tools.analyze import analyze_recording

    params = load_network_params(REPO / "config" / config, record=str(tmp_path / "bag"))
    run = launch(params, duration=12, workdir=tmp_path / "logs", quiet=True)
    assert_clean(run)
    t = analyze_recording(tmp_path / "bag")["totals"]
    assert t["ticks"] > 20 and t["delivered"] > 40 and t["unaccounted"] == 0
    # the injections keep up, so the network stays loaded (about 3 a tick at 40 packets; a
    # process that fell behind the clock's ticks once ran nearly empty at 0.1-0.2 a tick)
    assert t["throughput"] > 2.0, t["throughput"]
    assert_books_balance(t)
    assert t["in_flight"] <= params.packets  # replacement traffic: never more than P in the network
    # a replacement enters at its source router's next tick after the clock hears of the end,
    # so fewer packets are in the network than lockstep's P less the ends of a tick
    lit = t["little"]
    # (about 0.85 P here; 0.5-0.6 P when routers dropped the injections of ticks that named
    # older reports than an earlier one: the clock's free-running ticks come in no order)
    assert lit["ticks"] > 20 and 0.75 * params.packets < lit["in_network_mean"] < params.packets - lit["ended_per_tick"]
    by = t["decisions_by_policy"]  # DGN decides; under load a late answer may fall back (and says so)
    assert set(by) <= {"dgn:dgn20 v1", "shortest-bl v0 (fallback)"}
    assert by["dgn:dgn20 v1"] >= 0.9 * sum(by.values())


def _neighbour_processes_of_0():
    """The processes (lowest routers) next to routers 0-4's, five a process in order."""
    topo = load_topology("dgn20")
    return sorted({5 * (int(n) // 5) for r in range(5) for n in topo.nbr_of[r] if n >= 5})


def _fuzz(run, seed, count, done):
    """Publish ``count`` bad messages (seeded) on the topics the nodes subscribe to."""
    import rclpy
    from dgn_routing_msgs.msg import InferenceRequest, InferenceResponse, RouterExchange, Tick, TickReport, TickReports
    from rclpy.serialization import serialize_message

    from dgn_routing.ros.common import ANSWERS, RELIABLE, exchange_topic

    if not wait_for_tick(run, 20):
        return
    neighbour_processes = _neighbour_processes_of_0()
    rng = np.random.default_rng(seed)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("fuzzer", context=ctx)
    pubs = {
        # the exchanges of router 3's process (routers 0-4)
        "exchange": node.create_publisher(RouterExchange, exchange_topic(0), RELIABLE),
        "tick": node.create_publisher(Tick, "/dgn/tick", RELIABLE),
        "reports": node.create_publisher(TickReports, "/dgn/reports", RELIABLE),
        # router 3's process (routers 0-4) takes its answers on its leader's (router 0's) topic
        "response": node.create_publisher(InferenceResponse, "/dgn/router_0/actions", ANSWERS),
        "request": node.create_publisher(InferenceRequest, "/dgn/inference/request", RELIABLE),
    }
    # every subscriber that should see them is matched first (volatile topics drop messages
    # published before a reader is matched)
    # (the clock's ticks: each process's leader and the recorder; the other routers' readers
    # go once the network runs)
    want = {"exchange": len(neighbour_processes), "tick": 5, "reports": 2, "response": 2, "request": 1}
    end = time.time() + 15
    while any(pubs[k].get_subscription_count() < n for k, n in want.items()) and time.time() < end:
        time.sleep(0.05)
    assert all(pubs[k].get_subscription_count() >= n for k, n in want.items()), \
        {k: pubs[k].get_subscription_count() for k in want}
    time.sleep(0.5)
    valid = serialize_message(RouterExchange(schema_version=SCHEMA, obs_version=1, process=0, sender=[3], tick=[5],
                                             phase=[1], n_rows=[0], n_relayed=[0], n_claims=[0]))
    kinds = []
    for i in range(count):
        topic = list(pubs)[i % len(pubs)]
        kind = int(rng.integers(4))
        if kind == 0:  # random bytes
            data = rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
        elif kind == 1:  # truncated
            data = valid[: int(rng.integers(1, len(valid)))]
        elif kind == 2:  # wrong schema version
            data = {"exchange": serialize_message(RouterExchange(schema_version=9, process=0, sender=[3])),
                    "tick": serialize_message(Tick(schema_version=9, tick=10**6)),
                    "reports": serialize_message(TickReports(schema_version=9)),
                    "response": serialize_message(InferenceResponse(schema_version=9, request_id=1)),
                    "request": serialize_message(InferenceRequest(schema_version=9))}[topic]
        else:  # NaN and out-of-range values
            data = {"exchange": serialize_message(RouterExchange(
                        schema_version=SCHEMA, obs_version=1, process=0, sender=[3], tick=[10**6], phase=[2],
                        n_rows=[1], n_relayed=[0], n_claims=[0], n_features=24, n_neighbours=3, slots=[60000],
                        features=[float("nan")] * 24, neighbours=[-7, 0, 0])),
                    "tick": serialize_message(Tick(schema_version=9, tick=10**6)),
                    "reports": serialize_message(TickReports(schema_version=SCHEMA, reports=[
                        TickReport(schema_version=SCHEMA, router=999, tick=10**6)])),
                    "response": serialize_message(InferenceResponse(schema_version=SCHEMA, request_id=2**60,
                                                                    router=999)),
                    "request": serialize_message(InferenceRequest(schema_version=SCHEMA, obs_version=1, routers=[2],
                                                                  rows=[3], own=[9], n_features=24, n_neighbours=3,
                                                                  n_actions=4, features=[float("inf")] * 5))}[topic]
        pubs[topic].publish(data)
        kinds.append((topic, kind))
        time.sleep(0.005)
    time.sleep(0.5)
    node.destroy_node()
    rclpy.shutdown(context=ctx)
    done.extend(kinds)


@pytest.mark.solo  # a flood, then every answer within the 2 s deadline: judged by the clock
def test_fuzzed_topics_no_node_crashes_each_bad_message_is_dropped(tmp_path):
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams

    ticks = 240  # the fuzzing is done within a few seconds of tick 20
    params = NetworkParams(lockstep_tick_ms=PACE_MS,  # (consecutive: router 3's neighbours in other processes)
                           policy="dgn:dgn20", packets=30, ticks=ticks, routers_per_process=5, seed=3,
                           record=str(tmp_path / "bag"), status_every=10, router_assignment="consecutive")
    sent: list = []
    errors: list = []

    def fuzz(run):
        try:
            _fuzz(run, seed=11, count=150, done=sent)
        except Exception as exc:  # noqa: BLE001 - reported by the assertion below
            errors.append(repr(exc))

    run = launch(params, duration=240, workdir=tmp_path / "logs", quiet=False, on_started=fuzz)
    assert not errors, errors
    assert_clean(run)
    assert len(sent) == 150
    got, reports = recorded_ended(tmp_path / "bag")
    topo = load_topology("dgn20")
    pol = make_policy("dgn:dgn20", topo)
    assert got == sim_ended(topo, Scenario(packets=30), pol, ticks, seed=3, spec=pol.spec)  # routing unaffected
    logs = {p.name: p.read_text() for p in (tmp_path / "logs").glob("*.log")}
    routers = "".join(v for k, v in logs.items() if k.startswith("routers_"))
    mark = "dropped a bad message on /dgn/process_0/exchange (process "
    droppers = {int(line.split(mark)[1].split("'")[0]) for line in routers.splitlines() if mark in line}
    # every process next to routers 0-4's (and only they) read and dropped them
    assert droppers == set(_neighbour_processes_of_0()) and len(droppers) >= 2
    assert "dropped a bad message on /dgn/tick" in routers and "on /dgn/router_0/actions" in routers
    assert "dropped a bad message on /dgn/inference/request" in logs["policy_0.log"]
    assert "dropped a bad message on /dgn/reports" in logs["clock.log"]


def test_poisson_arrivals_bounded_by_the_slots_refusals_counted(tmp_path):
    bag = run_network(tmp_path, "poisson", policy="shortest-bl", routers_per_process=20, packets=30, ticks=120,
                      traffic="poisson", arrival_rate=0.3, seed=2)
    from dgn_routing.tools.analyze import analyze_recording, read_recording

    t = analyze_recording(bag)["totals"]
    assert_books_balance(t)
    assert t["refused_at_entry"] > 0  # 6 arrivals a tick on average cannot all fit 30 slots
    ticks = [m for m in read_recording(bag)["/dgn/tick"] if not m.stop]
    sources = [p.source for m in ticks for p in m.injected]
    assert len(set(sources)) == 20  # every router is a source
    assert t["in_flight"] <= 30


def test_links_cut_network_halved_restored_ros_protocol_and_simulator_agree(tmp_path):
    """One fault schedule, three implementations: the ROS network (faults requested live,
    at whatever tick the clock takes them), then the in-process protocol and the batched
    simulator with the same faults at the same ticks. The busiest link is cut, then the rest
    of a bisection's cut (the network falls in two halves: packets whose target is in the
    other half are unreachable), then all come back."""
    import networkx as nx

    from dgn_routing.protocol.distributed import run_lockstep
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams
    from dgn_routing.tools.analyze import read_recording

    TICKS = 640  # room for slow CLI calls on a loaded machine: the faults land where they land
    topo = load_topology("dgn20")
    busiest = busiest_link(topo)
    half, _ = nx.algorithms.community.kernighan_lin_bisection(topo.to_networkx(), seed=0)
    cut = [k for k, (x, y) in enumerate(topo.edges.tolist()) if (x in half) != (y in half)]
    assert busiest in cut and len(cut) == 4
    rest = [lk for lk in cut if lk != busiest]
    params = NetworkParams(lockstep_tick_ms=PACE_MS, markers_hz=NO_VIEW,
                           policy="shortest-bl", packets=40, ticks=TICKS, routers_per_process=20, seed=5,
                           record=str(tmp_path / "bag"), status_every=10)
    # (from tick, links): each step's requests go out at once (a CLI call takes a second or two)
    schedule = [(40, [busiest], "down"), (60, rest, "down"), (150, cut, "up")]
    results, refused = [], []

    def faults(run):
        from concurrent.futures import ThreadPoolExecutor

        key = run.params.operator_key
        a, b = (str(int(x)) for x in topo.edges[busiest])
        with ThreadPoolExecutor(6) as pool:
            for when, links, state in schedule:
                if not wait_for_tick(run, when):
                    return
                calls = [pool.submit(spawn_cli, "fault", "link", *(str(int(x)) for x in topo.edges[lk]), state,
                                     "--key", key, timeout=60) for lk in links]
                if when == 60:  # bad requests, alongside: refused with one line, and nothing changes
                    bad = [pool.submit(spawn_cli, "fault", "link", a, b, "down", "--key", key, timeout=60),
                           pool.submit(spawn_cli, "fault", "link", a, "99", "down", "--key", key, timeout=60)]
                    refused.extend(c.result() for c in bad)
                results.extend(c.result() for c in calls)

    run = launch(params, duration=300, workdir=tmp_path / "logs", quiet=False, on_started=faults)
    assert_clean(run)
    assert len(results) == 2 * len(cut) and all(r.returncode == 0 for r in results), results
    assert [r.returncode for r in refused] == [2, 2], refused
    assert "is already down" in refused[0].stderr and "router 99 is not in dgn20" in refused[1].stderr
    assert all(r.stderr.count("\n") == 1 for r in refused)
    msgs = read_recording(tmp_path / "bag")
    # each command printed the tick the clock announced for its link
    announced = {(f.kind, int(f.link), int(f.tick)) for f in msgs["/dgn/faults"]}
    for r in results:
        words = r.stdout.split()  # link L (A-B) down|up from tick T
        assert (f"link_{words[3]}", int(words[1]), int(words[-1])) in announced, (r.stdout, announced)
    # the fault state from each tick on, as the clock announced it
    down, fault_at = set(), {}
    for f in msgs["/dgn/faults"]:
        if f.kind in ("link_down", "link_up"):
            (down.add if f.kind == "link_down" else down.discard)(int(f.link))
            fault_at[int(f.tick)] = (set(down), set())
    assert 3 <= len(fault_at) and max(fault_at) <= TICKS and not down
    assert any(len(set(topo.components(links, ()))) == 2 for links, _ in fault_at.values())  # in two halves
    got, reports = recorded_ended(tmp_path / "bag")
    cut_at, back_at = (int(f.tick) for f in msgs["/dgn/faults"] if f.link == busiest)
    lower_end_loads = {int(r.tick): float(load) for r in reports for link, load in zip(r.links, r.loads)
                     if link == busiest}
    assert all(lower_end_loads[t] == 0.0 for t in range(cut_at, back_at))  # nothing crossed it while cut
    assert any(lower_end_loads[t] > 0 for t in range(back_at, TICKS + 1))  # and it carries traffic again
    ref = run_lockstep(topo, Scenario(packets=40), lambda r, t: None, TICKS, seed=5, faults=fault_at)
    assert any(e.reason == "unreachable" for e in ref.ended)  # the halves apart
    expected = sorted((e.tick, e.slot, e.pid, e.delay if e.reason == "delivered" else -1) for e in ref.ended)
    assert got == expected  # ROS = protocol
    simulated = sim_ended(topo, Scenario(packets=40), make_policy("shortest-bl", topo), TICKS, 5, faults=fault_at)
    assert sorted(simulated) == expected  # = simulator
    reasons = {e.reason for r in reports for e in r.ended}
    # (a packet in transit on a link when it is cut is lost, link_down, in all three alike; whether
    # one is depends on the tick the request lands at: in one CI run none was)
    assert {"delivered", "unreachable"} <= reasons == {e.reason for e in ref.ended}


def test_policy_node_killed_routers_fall_back_respawned_it_serves_the_latest_weights(tmp_path, capsys):
    import signal

    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams

    params = NetworkParams(lockstep_tick_ms=PACE_MS, markers_hz=NO_VIEW,
                           policy="dgn:dgn20", packets=40, ticks=420, routers_per_process=10, status_every=10,
                           respawn=True, record=str(tmp_path / "bag"))
    events = {}

    def swap_then_kill(run):
        if not wait_for_tick(run, 60):
            return
        events["swap"] = spawn_cli("swap", "--policy", "dgn:general", "--key", run.params.operator_key, timeout=60)
        # killed some ticks after the swap is in (on a loaded CI machine the swap command's
        # own start took until tick 190)
        if not wait_for_tick(run, max(150, last_tick(run) + 20)):
            return
        events["killed_at"] = last_tick(run)
        os.killpg(run.procs["policy_0"].pid, signal.SIGKILL)

    run = launch(params, duration=280, workdir=tmp_path / "logs", quiet=False, on_started=swap_then_kill)
    topo = load_topology("dgn20")
    groups = topo.router_groups(range(20), 10)  # (the default assignment: partition)
    assert sorted(run.routers.values()) == sorted(groups) and groups != [list(range(10)), list(range(10, 20))]
    assert (f"2 router process(es) (partition): {' '.join(run.routers)}; {topo.links_between(groups)} of 30 links "
            "cross processes") in capsys.readouterr().out
    assert run.procs["clock"].returncode == 0  # nothing got stuck: all its ticks ran
    assert "swapped to dgn:general v2" in events["swap"].stdout, events
    assert run.respawned == {"policy_0": 1}
    _, reports = recorded_ended(tmp_path / "bag")
    assert len(reports) == 20 * params.ticks
    deciding = sorted((r for r in reports if r.decisions), key=lambda r: r.tick)
    swapped = min(r.tick for r in deciding if r.policy_name == "dgn:general")
    assert swapped < events["killed_at"]
    outage = [r.tick for r in deciding if r.fallback and r.tick >= events["killed_at"]]
    assert outage and all(r.policy_name == "shortest-bl" for r in deciding if r.fallback)
    # one missed deadline a process takes the policy for silent: the other outage ticks fall back at once
    # (how long the outage is depends on how fast the node comes back: two ticks were seen; the
    # paused-policy test holds a long one)
    waited = {r.tick for r in deciding if r.latency_ms >= params.policy_deadline_ms}
    assert 1 <= len(waited) <= 4, (sorted(waited), sorted(set(outage)))
    back = [r for r in deciding if r.tick > max(outage) and not r.fallback]
    assert back  # DGN decisions resumed ...
    # ... with the latest weights (restored from its state, v2), never the config's v1 again
    assert {(r.policy_name, r.policy_version) for r in deciding if r.tick > swapped and not r.fallback} == {
        ("dgn:general", 2)}
    log = (tmp_path / "logs" / "policy_0.log").read_text()
    assert "restored dgn:general v2" in log
    # DDS still lists a SIGKILLed node until its lease ends, so the deadline is what catches it
    logs = "".join(p.read_text() for p in (tmp_path / "logs").glob("routers_*.log"))
    assert "no policy answer within 2000 ms" in logs


def test_trainer_killed_respawned_resumes_from_its_last_checkpoint(tmp_path):
    import signal

    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams
    from dgn_routing.tools.analyze import analyze_recording

    out = tmp_path / "trainer"
    params = NetworkParams(lockstep_tick_ms=PACE_MS, markers_hz=NO_VIEW,
                           policy="dgn:dgn20", packets=30, ticks=600, routers_per_process=20, status_every=10,
                           trainer=True, trainer_episode_ticks=40, trainer_eval_steps=60, trainer_out=str(out),
                           respawn=True, record=str(tmp_path / "bag"))
    # (600 ticks: in CI the restarted trainer, starting torch on a loaded machine, recorded again
    # only from about tick 340 and its first generation came at tick 380 of 420, too late for use)

    def kill_after_first_generation(run):  # once the policy node runs generation 1's weights
        policy_log = tmp_path / "logs" / "policy_0.log"
        while "swapped to trainer:gen1 v2" not in policy_log.read_text():
            if run.procs["clock"].poll() is not None:
                return
            time.sleep(0.05)
        os.killpg(run.procs["trainer"].pid, signal.SIGKILL)

    run = launch(params, duration=280, workdir=tmp_path / "logs", quiet=False, on_started=kill_after_first_generation)
    assert run.procs["clock"].returncode == 0
    assert run.respawned == {"trainer": 1}
    log = (tmp_path / "logs" / "trainer.log").read_text()
    assert f"resuming from {out / 'latest'} (generation 1, version 2)" in log
    gens = [json.loads(x) for x in (out / "generations.jsonl").read_text().splitlines()]
    assert [g["generation"] for g in gens] == list(range(1, len(gens) + 1)) and len(gens) >= 2  # it went on
    assert [g["version"] for g in gens] == list(range(2, 2 + len(gens)))
    totals = analyze_recording(tmp_path / "bag")["totals"]
    recorded = [w["version"] for w in totals["weights_broadcasts"]]
    # (a generation due on the last tick may be broadcast after the recorder has stopped)
    assert recorded == [g["version"] for g in gens][: len(recorded)] and len(recorded) >= len(gens) - 1
    _, reports = recorded_ended(tmp_path / "bag")
    used = {(r.policy_name, r.policy_version) for r in reports if r.decisions and not r.fallback}
    assert ("trainer:gen2", 3) in used  # the resumed trainer's first generation went into use
