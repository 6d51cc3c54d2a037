"""The executor every node of this package spins on: the choice in one place, with its reason.

- ``events`` (the default): ``rclpy.experimental.EventsExecutor``, driven by ``spin_once``
  (its ``spin()`` hangs with these wheels). The fastest here by far with many entities in
  one process (20 router nodes: about 0.3 ms for 21 hops, against about 1 ms a hop). It is
  edge-triggered and runs one event per ``spin_once``, and now and then it leaves a message
  that arrived right behind another unread until the next one comes: ``common.spin`` reads
  every subscription to the end after each turn that ran no message, and at least every
  0.25 s.
- ``single-threaded``: ``rclpy.executors.SingleThreadedExecutor``, level-triggered (a
  reader with messages left is ready again at the next wait), but it rebuilds its wait set
  and runs its handler generator in Python for every event. Measured side by side with one
  node per process, the layout it was said to need
  (``benchmarks/bench_ros_ab.py --setting executor``, ``results/ros_executor.json``): still
  slower everywhere, so it is not the default.
- Never ``MultiThreadedExecutor``: 5x to 300x slower here.

``$DGN_ROUTING_EXECUTOR`` picks one for a process and the processes it starts.
"""

from __future__ import annotations

import os

__all__ = ["EXECUTORS", "EXECUTOR_VARIABLE", "executor_name", "make_executor"]

EXECUTORS = ("events", "single-threaded")
EXECUTOR_VARIABLE = "DGN_ROUTING_EXECUTOR"


def executor_name() -> str:
    """The executor this process uses; a value of ``$DGN_ROUTING_EXECUTOR`` that names none
    is an error that says which ones there are."""
    name = os.environ.get(EXECUTOR_VARIABLE, "") or "events"
    if name not in EXECUTORS:
        raise ValueError(f"{EXECUTOR_VARIABLE}={name!r}: choose one of {', '.join(EXECUTORS)}")
    return name


def make_executor():
    if executor_name() == "single-threaded":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor()
    from rclpy.experimental import EventsExecutor

    return EventsExecutor()
