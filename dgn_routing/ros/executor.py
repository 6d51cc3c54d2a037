"""The executor every node of this package spins on: the choice in one place, with its reason.

- ``events`` (the default): ``rclpy.experimental.EventsExecutor``, driven by ``spin_once``
  (its ``spin()`` hangs with these wheels). The fastest here by far with many entities in
  one process (20 router nodes: about 0.3 ms for 21 hops, against about 1 ms a hop). It
  runs one event per ``spin_once``, so ``common.spin`` polls until a poll runs none before
  a turn's work. (Earlier work read every subscription to the end besides, for messages it
  took this executor to leave unread; those were lost to a reader's full history, not left
  unread, and ``test_spin_leaves_no_message_of_a_burst_unread`` reads 1500 bursts back to
  back without any such read.)
- ``single-threaded``: ``rclpy.executors.SingleThreadedExecutor``, level-triggered (a
  reader with messages left is ready again at the next wait), but it rebuilds its wait set
  and runs its handler generator in Python for every event. Measured side by side with one
  node per process, the layout it was said to need
  (``benchmarks/bench_ros_ab.py --setting executor``, ``results/ros_executor.json``): still
  slower everywhere, so it is not the default.
- Never ``MultiThreadedExecutor``: 5x to 300x slower here.

A poll that waits for nothing (``spin_once(timeout_sec=0)``) still sleeps the thread's
timer slack, 50 µs by default on Linux, and the spin loop polls after every message: the
spinning thread's slack is set to 1 µs (:func:`short_timer_slack`;
``benchmarks/bench_ros_poll.py`` measures a poll both ways, ``results/ros_poll.json``).

``$DGN_ROUTING_EXECUTOR`` picks one for a process and the processes it starts.
"""

from __future__ import annotations

import os
import sys

__all__ = ["EXECUTORS", "EXECUTOR_VARIABLE", "executor_name", "make_executor", "short_timer_slack"]

EXECUTORS = ("events", "single-threaded")
EXECUTOR_VARIABLE = "DGN_ROUTING_EXECUTOR"
PR_SET_TIMERSLACK = 29  # linux/prctl.h
SPIN_TIMER_SLACK_NS = 1000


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


def short_timer_slack(ns: int = SPIN_TIMER_SLACK_NS) -> bool:
    """Set the calling thread's timer slack to ``ns`` (Linux; elsewhere nothing). True: set."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0) == 0
    except (OSError, AttributeError):  # no libc prctl: the default slack stays
        return False
