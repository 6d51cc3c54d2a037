"""Visualization node: the running network as standard ``visualization_msgs/MarkerArray``
on ``/dgn/markers``, for RViz and Foxglove, drawn from the tick reports that already exist
(so no router pays for it) at ``markers_hz`` (default 10 Hz).

What it draws (frame ``map``; the topology's positions scaled to about 20 m across), the
geometry of :mod:`dgn_routing.core.scene`:

- ``routers``: one sphere list, a router grey when down; ``labels``: each router's id;
- ``links``: one line list, each link coloured by its load against capacity, grey when cut
  or when an end router is down;
- ``packets``: one sphere list, each packet at its router or along its link at its transit
  progress, coloured by its delay so far;
- ``status``: the tick, the policy name and version, deliveries per tick and fallbacks.

Lockstep: the picture is the newest tick for which every live router has reported; free-
running (each router on its own clock): every router's latest report. A swap or a fault is
in the next refresh after the reports that carry it.

    python -m dgn_routing.ros.viz_node --config NET.yaml
"""

from __future__ import annotations

import argparse
from collections import deque

import numpy as np
from dgn_routing_msgs.msg import Tick, TickReports
from geometry_msgs.msg import Point
from rclpy.node import Node
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from ..core.scene import DOWN_RGB, Scene, age_rgb, load_rgb, make_scene
from .common import (
    RELIABLE,
    TOPIC_MARKERS,
    TOPIC_REPORTS,
    TOPIC_TICK,
    BadMessageLog,
    declare_read_only,
    init_ros,
    spin,
    subscribe,
)
from .params import config_from_args, guarded, load_network_params

__all__ = ["VizNode", "scene_markers", "scene_from_reports", "MARKER_SPAN_M", "main"]

MARKER_SPAN_M = 20.0  # the drawing's width in RViz metres


def scene_from_reports(topology, tick: int, reports, down_links=(), down_routers=(), capacity: float = 1.0,
                       text: str = "") -> Scene:
    """The picture from routers' :class:`TickReport` messages (each router's latest)."""
    slot, node, link, remaining, born = [], [], [], [], []
    load = np.zeros(topology.n_links)
    for r in reports:
        n = len(r.holding)
        slot += list(r.holding)
        node += [int(r.router)] * n
        link += list(r.holding_link)
        remaining += list(r.holding_remaining)
        born += list(r.holding_born)
        load[np.asarray(r.links, np.int64)] = np.asarray(r.loads, float)
    return make_scene(topology, tick, slot, node, link, remaining, born, load, down_links, down_routers, capacity, text)


def _points(xy: np.ndarray, z: float = 0.0) -> list[Point]:
    return [Point(x=float(x), y=float(y), z=z) for x, y in xy]


WHITE = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)


def _colors(rgb: np.ndarray, a: float = 1.0) -> list[ColorRGBA]:
    return [ColorRGBA(r=float(c[0]), g=float(c[1]), b=float(c[2]), a=a) for c in rgb]


def scene_markers(scene: Scene, stamp, frame: str = "map") -> MarkerArray:
    """The scene as markers: ids are fixed per namespace, so each refresh replaces the last."""
    lo = scene.router_xy.min(axis=0)
    scale = MARKER_SPAN_M / (float(np.ptp(scene.router_xy, axis=0).max()) or 1.0)

    def at(xy):
        return (np.asarray(xy, float) - lo) * scale

    def marker(ns, kind, size, **kw):
        m = Marker(ns=ns, id=0, type=kind, action=Marker.ADD, **kw)
        m.header.frame_id, m.header.stamp = frame, stamp
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = size
        return m

    routers = marker("routers", Marker.SPHERE_LIST, 0.5, points=_points(at(scene.router_xy)),
                     colors=_colors(np.where(scene.router_down[:, None], DOWN_RGB, (0.15, 0.35, 0.8))))
    seg = at(scene.link_segments.reshape(-1, 2))
    rgb = np.where(scene.link_down[:, None], DOWN_RGB, load_rgb(scene.link_load))
    links = marker("links", Marker.LINE_LIST, 0.12, points=_points(seg, -0.05), colors=_colors(np.repeat(rgb, 2, 0)))
    packets = marker("packets", Marker.SPHERE_LIST, 0.3, points=_points(at(scene.packet_xy), 0.3),
                     colors=_colors(age_rgb(scene.packet_age)))
    out = [routers, links, packets]
    for r, xy in enumerate(at(scene.router_xy)):
        label = marker("labels", Marker.TEXT_VIEW_FACING, 0.45, text=str(r), color=WHITE)
        label.id = r
        label.pose.position = Point(x=float(xy[0]), y=float(xy[1]), z=0.7)
        out.append(label)
    status = marker("status", Marker.TEXT_VIEW_FACING, 0.8, text=scene.text, color=WHITE)
    status.pose.position = Point(x=MARKER_SPAN_M / 2, y=-1.5, z=0.0)
    out.append(status)
    return MarkerArray(markers=out)


class VizNode(Node):
    def __init__(self, params, topology) -> None:
        super().__init__("dgn_viz")
        declare_read_only(self, params)  # the network's, read-only
        self.topology, self.lockstep = topology, params.mode == "lockstep"
        self.capacity = params.scenario().capacity
        self.bad = BadMessageLog(self.get_logger())
        self.latest: dict[int, object] = {}  # router -> its newest report
        self.by_tick: dict[int, dict[int, object]] = {}  # lockstep: tick -> router -> report
        self.down_links: set[int] = set()  # the latest tick's
        self.down_routers: set[int] = set()
        self.down_at: dict[int, tuple[set, set]] = {}  # lockstep: tick -> its (down links, down routers)
        self.delivered = deque(maxlen=50)  # (tick, deliveries) of the last ticks drawn
        self.drawn_tick = 0
        self.published = 0
        self.pub = self.create_publisher(MarkerArray, TOPIC_MARKERS, RELIABLE)
        subscribe(self, TickReports, TOPIC_REPORTS, self._on_reports, RELIABLE, self.bad, sender="reports")
        subscribe(self, Tick, TOPIC_TICK, self._on_tick, RELIABLE, self.bad, sender="clock")
        self.create_timer(1.0 / params.markers_hz, self._refresh)

    def _on_tick(self, msg: Tick) -> None:
        self.down_links = {int(x) for x in msg.down_links}
        self.down_routers = {int(x) for x in msg.down_routers}
        if self.lockstep and not msg.stop:  # drawn with its tick: the clock is often a tick ahead of the picture
            self.down_at[int(msg.tick)] = (self.down_links, self.down_routers)

    def _on_reports(self, msg: TickReports) -> None:
        for r in msg.reports:
            if r.schema_version != r.SCHEMA_VERSION or r.tick == 0 or r.router >= self.topology.n_routers:
                continue
            if r.tick >= getattr(self.latest.get(int(r.router)), "tick", 0):
                self.latest[int(r.router)] = r
            if self.lockstep:
                self.by_tick.setdefault(int(r.tick), {})[int(r.router)] = r

    def _frame(self) -> tuple[int, list, set, set] | None:
        """The tick to draw, its reports and what was down in it."""
        if not self.lockstep:
            if not self.latest:
                return None
            return min(r.tick for r in self.latest.values()), list(self.latest.values()), self.down_links, \
                self.down_routers
        whole = [t for t, got in self.by_tick.items()
                 if t in self.down_at and len(got) >= self.topology.n_routers - len(self.down_at[t][1])]
        if not whole:
            return None
        t = max(whole)
        reports, (links, routers) = list(self.by_tick[t].values()), self.down_at[t]
        for old in sorted(k for k in self.by_tick if k <= t):  # drawn, or overtaken: counted, let go
            got = self.by_tick.pop(old)
            self.delivered.append((old, sum(e.reason == "delivered" for r in got.values() for e in r.ended)))
        for old in [k for k in self.down_at if k <= t]:
            del self.down_at[old]
        return t, reports, links, routers

    def _refresh(self) -> None:
        frame = self._frame()
        if frame is None:
            return
        tick, reports, down_links, down_routers = frame
        if not self.lockstep:
            delivered = sum(e.reason == "delivered" for r in reports for e in r.ended if e.tick == tick)
            self.delivered.append((tick, delivered))
        deciding = [r for r in reports if r.decisions]
        policy = max(((r.policy_name, r.policy_version) for r in deciding if not r.fallback), default=("", 0),
                     key=lambda p: p[1])
        fallbacks = sum(r.decisions for r in deciding if r.fallback)
        span = max(1, len(self.delivered))
        rate = sum(n for _, n in self.delivered) / span
        text = (f"tick {tick}  {policy[0] or 'shortest-bl'} v{policy[1]}  delivered {rate:.2f}/tick  "
                f"fallback decisions {fallbacks}")
        scene = scene_from_reports(self.topology, tick, reports, down_links, down_routers, self.capacity, text)
        self.pub.publish(scene_markers(scene, self.get_clock().now().to_msg()))
        self.drawn_tick = tick
        self.published += 1


@guarded
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="dgn_routing markers for RViz and Foxglove")
    ap.add_argument("--config", help="the network parameters file (or --ros-args --params-file FILE)")
    args, ros_args = ap.parse_known_args(argv)
    params = load_network_params(config_from_args(args.config, ros_args))
    topo = params.validate()
    init_ros(ros_args)
    spin([VizNode(params, topo)])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
