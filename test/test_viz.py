"""The live view: /dgn/markers from a real network, read back from the recording with an
independent reader, equal to the simulator's picture of the same tick; a cut link grey in
the next refresh; the analysis's animation made of those markers."""

import io
import os

import numpy as np
import pytest
from conftest import spawn_cli
from test_ros import PACE_MS, ros_env, wait_for_tick  # noqa: F401 - ros_env: autouse fixture

from dgn_routing.core.rollout import policy_rng
from dgn_routing.core.scene import DOWN_RGB, make_scene
from dgn_routing.core.sim import BatchedRoutingSim, Scenario
from dgn_routing.core.topology import load_topology
from dgn_routing.learn.registry import make_policy
from dgn_routing.tools.animation import draw_markers, frame_tick, marker_frames
from dgn_routing.tools.figures import sim_scene

pytestmark = pytest.mark.ros  # starts ROS processes

CUT_AT = 100


def _xy(m):
    return np.array([[p.x, p.y] for p in m.points]).reshape(-1, 2)


def _rgb(m):
    return np.array([[c.r, c.g, c.b] for c in m.colors]).reshape(-1, 3)


def _render(markers) -> np.ndarray:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4, 3.6), dpi=60)
    draw_markers(ax, markers)
    buf = io.BytesIO()
    fig.savefig(buf, format="rgba")
    plt.close(fig)
    return np.frombuffer(buf.getvalue(), np.uint8)


def test_scene_of_a_cut_link_and_a_dead_router_draws_them_down():
    topo = load_topology("dgn20")
    dead = int(topo.edges[3][0])
    scene = make_scene(topo, 5, [0], [1], [-1], [0], [2], np.zeros(topo.n_links), down_links=[7], down_routers=[dead])
    assert scene.link_down[7] and all(scene.link_down[k] for k in range(topo.n_links) if dead in topo.edges[k])
    assert scene.router_down[dead] and scene.router_down.sum() == 1 and scene.packet_age.tolist() == [3]


def test_markers_of_a_running_network_equal_the_simulator_a_cut_shows_next_refresh_and_animate(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from PIL import Image

    from dgn_routing.protocol.authority import Signer
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams
    from dgn_routing.ros.viz_node import scene_markers

    topo = load_topology("dgn20")
    link = 4
    params = NetworkParams(policy="shortest-bl", packets=30, ticks=200, routers_per_process=20, seed=3,
                           lockstep_tick_ms=PACE_MS, status_every=10, record=str(tmp_path / "bag"))

    def cut(run):
        import rclpy
        from dgn_routing_msgs.msg import FaultRequest
        from rclpy.node import Node

        from dgn_routing.ros.common import RELIABLE, TOPIC_FAULT_REQUEST
        from dgn_routing.ros.swap import fault_request

        rclpy.init()
        node = Node("operator")
        pub = node.create_publisher(FaultRequest, TOPIC_FAULT_REQUEST, RELIABLE)
        if wait_for_tick(run, CUT_AT - 10):
            while pub.get_subscription_count() < 1:
                rclpy.spin_once(node, timeout_sec=0.05)
            pub.publish(fault_request("link_down", link, "dgn20", Signer.from_file(run.params.operator_key)))
            rclpy.spin_once(node, timeout_sec=0.5)
        node.destroy_node()
        rclpy.try_shutdown()

    run = launch(params, duration=200, workdir=tmp_path / "logs", quiet=False, on_started=cut)
    assert run.procs["clock"].returncode == 0 and run.procs["viz"].returncode in (0, -15)
    # an independent reader, with the schema stored in the bag
    markers, cut_tick = [], None
    for path in sorted((tmp_path / "bag").glob("*.mcap")):
        with open(path, "rb") as f:
            for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    topics=["/dgn/markers", "/dgn/faults"]):
                if channel.topic == "/dgn/markers":
                    markers.append(msg)
                elif msg.kind == "link_down":
                    cut_tick = int(msg.tick)
    assert cut_tick is not None and len(markers) > 20
    ticks = [frame_tick(m)[0] for m in markers]
    assert ticks == sorted(ticks) and len(set(ticks)) == len(ticks)  # each refresh a newer tick

    # before the cut: every drawn tick equals the simulator's picture of that tick
    policy = make_policy("shortest-bl", topo)
    sim = BatchedRoutingSim(topo, Scenario(packets=30), batch=1, seed=3)
    rng = policy_rng(3)
    from dgn_routing.core.observation import observe

    checked = 0
    for m in markers:
        tick = frame_tick(m)[0]
        if tick >= cut_tick:
            break
        while sim.t < tick:
            sim.step(policy.act(observe(sim), rng))
        by = {x.ns: x for x in m.markers if x.ns != "labels"}
        status = by["status"].text
        want = scene_markers(sim_scene(sim, text=status, held_only=True), m.markers[0].header.stamp)
        want_by = {x.ns: x for x in want.markers if x.ns != "labels"}
        assert len(by["routers"].points) == topo.n_routers and len(by["links"].points) == 2 * topo.n_links
        held = int((sim.born[0] < sim.t).sum())  # (the packets injected this tick reach their routers with the next)
        assert len(by["packets"].points) == held and sum(x.ns == "labels" for x in m.markers) == topo.n_routers
        for ns in ("routers", "links", "packets"):
            assert np.allclose(_xy(by[ns]), _xy(want_by[ns]), atol=1e-4), (ns, tick)
            assert np.allclose(_rgb(by[ns]), _rgb(want_by[ns]), atol=1e-4), (ns, tick)
        checked += 1
        if checked == 1:  # a frame as the animation draws it: the same image as the simulator's picture
            assert np.array_equal(_render(m), _render(want))
    assert checked >= 5

    # the cut: grey from the first refresh at or after its tick, and not before
    def link_grey(m):
        links = next(x for x in m.markers if x.ns == "links")
        return np.allclose(_rgb(links)[2 * link], DOWN_RGB, atol=1e-3)

    assert [link_grey(m) for m in markers] == [t >= cut_tick for t in ticks]

    # the analysis animates the recorded markers, a frame every few ticks
    proc = spawn_cli("analyze", str(tmp_path / "bag"), "--out", str(tmp_path / "report"))
    assert proc.returncode == 0, proc.stderr
    gif = Image.open(tmp_path / "report.gif")
    assert gif.n_frames == len(marker_frames(markers)) and 10 <= gif.n_frames <= 40
    assert "report.gif" in (tmp_path / "report.md").read_text()
    assert os.path.getsize(tmp_path / "report.gif") < 2_000_000
