"""Recorder node: chosen topics as a rosbag2 bag (a folder with ``metadata.yaml`` and MCAP
storage, the Jazzy default), written with ``rosbags`` from the raw CDR bytes rclpy
delivers (nothing is decoded and re-encoded). ``ros2 bag info``/``play`` and Foxglove open
it; the schemas are the ``.msg`` texts of ``dgn_routing_msgs``.

    python -m dgn_routing.ros.recorder_node --config NET.yaml --out BAG_FOLDER
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from rclpy.node import Node

from .common import (
    ANSWERS,
    LATCHED,
    RELIABLE,
    TOPIC_FAULTS,
    TOPIC_REPORTS,
    response_topic,
    TOPIC_TICK,
    TOPIC_WEIGHTS,
    init_ros,
    spin,
)
from .params import config_from_args, guarded, load_network_params

__all__ = ["RecorderNode", "DEFAULT_TOPICS", "default_topics", "typestore", "main"]

DEFAULT_TOPICS = {
    TOPIC_TICK: "Tick", TOPIC_REPORTS: "TickReports", TOPIC_WEIGHTS: "WeightsBroadcast", TOPIC_FAULTS: "FaultEvent",
}


def default_topics(n_routers: int) -> dict[str, str]:
    """The default topics and every router's policy answers."""
    return {**DEFAULT_TOPICS, **{response_topic(r): "InferenceResponse" for r in range(n_routers)}}


def msg_dir() -> Path:
    import dgn_routing_msgs

    here = Path(dgn_routing_msgs.__file__).resolve()
    for parent in here.parents:
        cand = parent / "share" / "dgn_routing_msgs" / "msg"
        if cand.is_dir():
            return cand
    raise FileNotFoundError("share/dgn_routing_msgs/msg not found next to the installed package")


def typestore():
    """A rosbags typestore with Jazzy's standard types and ours, from the .msg texts."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"dgn_routing_msgs/msg/{path.stem}"))
    store.register(types)
    return store


class RecorderNode(Node):
    def __init__(self, out: Path, topics: dict[str, str]) -> None:
        super().__init__("dgn_recorder", start_parameter_services=False)
        from rosbags.rosbag2 import StoragePlugin, Writer

        if out.exists():
            raise FileExistsError(f"{out} exists: a recording is never overwritten")
        self.store = typestore()
        self.writer = Writer(out, version=8, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.connections = {}
        self.count = 0
        msgs = importlib.import_module("dgn_routing_msgs.msg")
        for topic, name in topics.items():
            self.connections[topic] = self.writer.add_connection(topic, f"dgn_routing_msgs/msg/{name}",
                                                                 typestore=self.store)
            qos = LATCHED if topic == TOPIC_WEIGHTS else ANSWERS if name == "InferenceResponse" else RELIABLE
            self.create_subscription(getattr(msgs, name), topic, self._callback(topic), qos, raw=True)

    def _callback(self, topic: str):
        conn = self.connections[topic]

        def write(data: bytes) -> None:
            self.writer.write(conn, self.get_clock().now().nanoseconds, data)
            self.count += 1

        return write

    def close(self) -> None:
        self.writer.close()


@guarded
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="dgn_routing recorder (rosbag2, MCAP)")
    ap.add_argument("--config", help="the network parameters file (or --ros-args --params-file FILE)")
    ap.add_argument("--out", help="bag folder (default: the config's record)")
    args, ros_args = ap.parse_known_args(argv)
    params = load_network_params(config_from_args(args.config, ros_args))
    out = Path(args.out or params.record)
    if not str(out):
        print("no --out and no record in the config", file=sys.stderr)
        return 2
    init_ros(ros_args)
    node = RecorderNode(out, default_topics(params.validate().n_routers))
    try:
        spin([node], until=lambda: False, activity=lambda: node.count)
    finally:
        node.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
