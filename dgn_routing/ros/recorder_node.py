"""Recorder node: chosen topics as a rosbag2 recording (a folder of MCAP files and a
``metadata.yaml``, the Jazzy default), written from the raw CDR bytes rclpy delivers
(nothing is decoded and re-encoded). ``ros2 bag info``/``play`` and Foxglove open it.

It is built to lose little and never to hold the network up (:mod:`dgn_routing.tools.bag`):

- every ``FLUSH_S`` the open chunk is closed and handed to the operating system, so a
  SIGKILL loses at most that much; ``dgn-routing reindex`` (or ``analyze``) then rebuilds
  the folder from its complete chunks;
- with ``--append`` (the launcher's respawn) a restarted recorder goes on in the same
  folder, in the next file;
- a write that fails (disk full, no permission, the folder gone) ends the recorder with
  one line and exit status 2 (a restart would not help); the routers never wait for it,
  and what was written before stays readable.

    python -m dgn_routing.ros.recorder_node --config NET.yaml --out BAG_FOLDER [--append]
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

from rclpy.node import Node

from ..tools.bag import FLUSH_S, BagWriter, qos_yaml
from .common import (
    ANSWERS,
    ANSWERS_READER,
    LATCHED,
    RELIABLE,
    TOPIC_FAULTS,
    TOPIC_MARKERS,
    TOPIC_REPORTS,
    TOPIC_TICK,
    TOPIC_WEIGHTS,
    WEIGHTS_READER,
    declare_read_only,
    init_ros,
    note_message,
    response_topic,
    spin,
)
from .params import config_from_args, guarded, load_network_params

__all__ = ["RecorderNode", "DEFAULT_TOPICS", "default_topics", "main"]

DEFAULT_TOPICS = {  # topic -> message type
    TOPIC_TICK: "dgn_routing_msgs/msg/Tick", TOPIC_REPORTS: "dgn_routing_msgs/msg/TickReports",
    TOPIC_WEIGHTS: "dgn_routing_msgs/msg/WeightsBroadcast", TOPIC_FAULTS: "dgn_routing_msgs/msg/FaultEvent",
    TOPIC_MARKERS: "visualization_msgs/msg/MarkerArray",
}


def default_topics(n_routers: int) -> dict[str, str]:
    """The default topics and every router's policy answers."""
    return {**DEFAULT_TOPICS, **{response_topic(r): "dgn_routing_msgs/msg/InferenceResponse" for r in range(n_routers)}}


class RecorderNode(Node):
    def __init__(self, out: Path, topics: dict[str, str], append: bool = False, parameters=None) -> None:
        super().__init__("dgn_recorder", start_parameter_services=parameters is not None)
        if parameters is not None:  # the network's, read-only
            declare_read_only(self, parameters)
        self.writer = BagWriter(out, append=append)
        self.failed: OSError | None = None  # the write error that ended the recording
        for topic, msgtype in topics.items():
            package, _, name = msgtype.split("/")
            # the bag records the writers' QoS; the readers keep bursts whole (of weights, of answers)
            qos = LATCHED if topic == TOPIC_WEIGHTS else ANSWERS if name == "InferenceResponse" else RELIABLE
            self.writer.add_topic(topic, msgtype, qos_yaml(qos.depth, qos is not RELIABLE))
            msg_class = getattr(importlib.import_module(f"{package}.msg"), name)
            reader = WEIGHTS_READER if topic == TOPIC_WEIGHTS else ANSWERS_READER if qos is ANSWERS else qos
            self.create_subscription(msg_class, topic, self._callback(topic), reader, raw=True)
        self.writer.flush()  # the file's header and schemas are on disk before the first message
        self.create_timer(FLUSH_S, self._flush)

    @property
    def count(self) -> int:
        return self.writer.count

    def _callback(self, topic: str):
        def write(data: bytes) -> None:
            note_message()
            if self.failed is None:
                self._guard(lambda: self.writer.write(topic, time.time_ns(), data))

        return write

    def _flush(self) -> None:
        if self.failed is None:
            self._guard(self.writer.flush)

    def _guard(self, op) -> None:
        try:
            op()
        except OSError as exc:
            self.failed = exc
            self.writer.abandon()

    def close(self) -> None:
        if self.failed is None:
            self._guard(self.writer.close)


@guarded
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="dgn_routing recorder (rosbag2, MCAP)")
    ap.add_argument("--config", help="the network parameters file (or --ros-args --params-file FILE)")
    ap.add_argument("--out", help="bag folder (default: the config's record)")
    ap.add_argument("--append", action="store_true",
                    help="go on in an existing recording folder, in its next file (a restarted recorder)")
    args, ros_args = ap.parse_known_args(argv)
    params = load_network_params(config_from_args(args.config, ros_args))
    out = Path(args.out or params.record)
    if not str(out):
        print("no --out and no record in the config", file=sys.stderr)
        return 2
    init_ros(ros_args)
    try:
        node = RecorderNode(out, default_topics(params.validate().n_routers), append=args.append,
                            parameters=params)
    except OSError as exc:  # FileExistsError included
        print(f"recorder_node: error: cannot record to {out}: {exc}", file=sys.stderr)
        return 2
    try:
        spin([node], until=lambda: node.failed is not None, activity=lambda: node.count)
    finally:
        node.close()
    if node.failed is not None:
        print(f"recorder_node: error: recording to {out} stopped: {node.failed}; what was written before is "
              f"kept (dgn-routing reindex {out} makes it a complete recording)", file=sys.stderr, flush=True)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
