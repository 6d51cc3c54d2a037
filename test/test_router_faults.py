"""A real network whose router process dies goes on delivering: the shipped configs, their
process of routers 0-4 SIGKILLed (router 5 is cut off without them); with respawn the
process comes back and the network's rate with it."""

import math
import os
import signal
import time

import numpy as np
import pytest
from conftest import REPO

from dgn_routing.core.topology import load_topology
from test_ros import (  # noqa: F401 - ros_env: autouse fixture
    PACE_MS,
    assert_books_balance,
    last_tick,
    recorded_ended,
    ros_env,
    wait_for_tick,
)

# starts ROS processes, and judges rates and detection times by the clock: a test running
# beside it would change what it measures
pytestmark = [pytest.mark.ros, pytest.mark.solo]

TICKS, KILL_AT = 390, 130


def _per_tick(bag, ticks):
    ended, _ = recorded_ended(bag)
    return np.bincount([tick for tick, _, _, delay in ended if delay >= 0 and tick <= ticks], minlength=ticks + 1)


# (without respawn: the free-running test below at ROS level, and the protocol tests)
@pytest.mark.parametrize("respawn", [True])
def test_shipped_lockstep_config_loses_routers_0_to_4_and_keeps_delivering(tmp_path, respawn):
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import load_network_params
    from dgn_routing.tools.analyze import analyze_recording

    params = load_network_params(REPO / "config" / "dgn20_lockstep.yaml", ticks=TICKS, record=str(tmp_path / "bag"))
    assert params.respawn and params.routers_per_process == 5  # shipped with respawn on
    # (consecutive: the process of routers 0-4 is the one that dies)
    params = params.with_(lockstep_tick_ms=PACE_MS, status_every=10, respawn=respawn, router_assignment="consecutive")

    def kill(run):
        if wait_for_tick(run, KILL_AT):
            os.killpg(run.procs["routers_0-4"].pid, signal.SIGKILL)

    run = launch(params, duration=240, workdir=tmp_path / "logs", quiet=False, on_started=kill)
    assert run.procs["clock"].returncode == 0  # every tick ran
    assert run.respawned == ({"routers_0-4": 1} if respawn else {})
    t = analyze_recording(tmp_path / "bag")["totals"]
    assert t["unaccounted"] == 0 and not t["record"]["partial"]
    assert_books_balance(t)
    assert t["lost"].get("router_down", 0) > 0
    faults = t["timeline"]["faults"]
    down_at = min(e["tick"] for e in faults if e["kind"] == "router_down")
    assert KILL_AT <= down_at < KILL_AT + 100
    per_tick = _per_tick(tmp_path / "bag", TICKS)
    before = per_tick[1:KILL_AT].mean()
    after = per_tick[down_at:]
    assert min(after[i:i + 100].sum() for i in range(after.size - 100)) > 0  # never 100 ticks without a delivery
    last = per_tick[2 * TICKS // 3:].mean()
    if respawn:  # all five back, the rate with them
        ups = sorted(e["tick"] for e in faults if e["kind"] == "router_up")
        # (how soon a restarted process is back depends on the machine: 200-240 ticks here,
        # once 327 in CI; the rate is measured from there, over 50 ticks at least)
        assert len(ups) == 5 and ups[-1] < TICKS - 60, ups
        back = per_tick[ups[-1] + 10:]
        assert back.mean() >= 0.8 * before, (before, back.mean())
        from dgn_routing.tools.analyze import read_recording

        dead = set(range(5))
        ticks = [m for m in read_recording(tmp_path / "bag")["/dgn/tick"] if not m.stop]
        for m in ticks:  # no traffic from or to them while they are down; back in it after
            if down_at < m.tick < ups[0]:
                assert dead <= set(m.down_routers) and all(not {p.source, p.target} & dead for p in m.injected)
        assert any(p.source in dead for m in ticks if m.tick > ups[-1] for p in m.injected)
    else:  # router 5 cut off: its packets' targets unreachable, dropped; the rest goes on
        assert t["lost"].get("unreachable", 0) > 0, t["lost"]
        assert last >= 0.35 * before, (before, last)
    windows = t["timeline"]["windows"]  # the timeline a user reads: deliveries in every window after the fault
    assert sum(w["delivered"] for w in windows) == t["delivered"]
    assert all(w["delivered"] > 0 for w in windows if w["tick"] > down_at)


def test_lockstep_process_frozen_past_its_lease_is_taken_for_dead_rejoins_and_the_network_goes_on(tmp_path):
    """A process that stops (SIGSTOP) for longer than lease and grace is taken for dead; when it
    runs again its routers drop their state and rejoin as restarted ones. (Taken for dead while
    they ran and still waited on neighbours that had stopped waiting for them, such routers
    once stalled a lockstep network for good.)"""
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams
    from dgn_routing.tools.analyze import analyze_recording, read_recording

    ticks, freeze_at, frozen = 300, 80, set(range(5, 10))
    params = NetworkParams(lockstep_tick_ms=PACE_MS, policy="shortest-bl", packets=40, ticks=ticks, seed=2,
                           routers_per_process=5, status_every=10, record=str(tmp_path / "bag"),
                           router_assignment="consecutive")

    def freeze(run):
        if wait_for_tick(run, freeze_at):
            pid = run.procs["routers_5-9"].pid
            os.killpg(pid, signal.SIGSTOP)
            time.sleep(4.0)
            os.killpg(pid, signal.SIGCONT)

    run = launch(params, duration=200, workdir=tmp_path / "logs", quiet=False, on_started=freeze)
    assert run.procs["clock"].returncode == 0 and run.respawned == {}  # every tick ran; nothing restarted
    t = analyze_recording(tmp_path / "bag")["totals"]
    assert_books_balance(t)
    faults = read_recording(tmp_path / "bag")["/dgn/faults"]
    downs = {int(f.router): int(f.tick) for f in faults if f.kind == "router_down"}
    ups = {int(f.router): int(f.tick) for f in faults if f.kind == "router_up"}
    assert set(downs) == frozen and set(ups) == frozen and all(ups[r] > downs[r] for r in frozen)
    assert "counts this router as down although it runs" in (tmp_path / "logs" / "routers_5-9.log").read_text()
    per_tick = _per_tick(tmp_path / "bag", ticks)
    back = max(ups.values())
    # (the clock's own count in its last status lines: a network that stalled, or a record short of reports)
    assert back < ticks - 100 and per_tick[back:].sum() > 0, (back, per_tick[back - 20:back].tolist(), run.lines[-4:])
    assert all(per_tick[i:i + 100].sum() > 0 for i in range(min(downs.values()), ticks - 100))
    _, reports = recorded_ended(tmp_path / "bag")
    assert any(e.source in frozen for r in reports for e in r.ended  # their own packets delivered again
               if e.reason == "delivered" and e.injected_at > back)


def test_free_running_config_loses_routers_0_to_4_and_keeps_delivering(tmp_path):
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import load_network_params
    from dgn_routing.tools.analyze import analyze_recording, read_recording

    params = load_network_params(REPO / "config" / "dgn20_free.yaml", record=str(tmp_path / "bag"))
    # the run ends at its last tick, counted over the live routers (the dead ones' last
    # tick once held the status lines and the end back for good)
    params = params.with_(respawn=False, status_every=50, ticks=440, router_assignment="consecutive")
    main_part = range(6, 20)  # without 0-4, router 5 is alone: its ticks run ahead, so rates are the others'

    def kill(run):
        if wait_for_tick(run, 120):
            os.killpg(run.procs["routers_0-4"].pid, signal.SIGKILL)

    run = launch(params, duration=60, workdir=tmp_path / "logs", quiet=False, on_started=kill)
    assert run.procs["clock"].returncode == 0 and wait_for_tick(run, 440)  # it reached its end
    t = analyze_recording(tmp_path / "bag")["totals"]
    assert_books_balance(t)
    assert t["lost"].get("router_down", 0) > 0
    down_at = min(e["tick"] for e in t["timeline"]["faults"] if e["kind"] == "router_down")
    reports = [r for r in read_recording(tmp_path / "bag")["/dgn/reports"] if r.tick > 0]
    end = max(int(r.tick) for r in reports if r.router in main_part)
    assert end > down_at + 150  # the routers went on ticking ...
    delivered = np.bincount([int(e.tick) for r in reports if r.router in main_part for e in r.ended
                             if e.reason == "delivered"], minlength=end + 1)
    before, last = delivered[1:down_at].mean(), delivered[end - (end - down_at) // 3:end].mean()
    assert last >= 0.35 * before, (before, last)  # ... and delivering
    assert all(delivered[i:i + 100].sum() > 0 for i in range(down_at, end - 100))


def test_free_running_all_in_one_process_killed_and_respawned_comes_back_to_its_rate(tmp_path):
    """The one process of all 20 routers dies and the launcher restarts it. Its routers
    announce themselves one by one; the clock takes them back together, at one tick ahead of
    every router (taken back one at a time, the first started its rejoin tick seeing the
    others down, waited for them for good, and the network never delivered again)."""
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import load_network_params
    from dgn_routing.tools.analyze import analyze_recording, read_recording

    params = load_network_params(REPO / "config" / "dgn20_free.yaml", record=str(tmp_path / "bag"))
    params = params.with_(respawn=True, routers_per_process=20, status_every=50)

    def kill(run):
        if wait_for_tick(run, 250):
            os.killpg(run.procs["routers_0-19"].pid, signal.SIGKILL)

    run = launch(params, duration=30, workdir=tmp_path / "logs", quiet=False, on_started=kill)
    assert run.respawned.get("routers_0-19", 0) >= 1
    t = analyze_recording(tmp_path / "bag")["totals"]
    assert_books_balance(t)
    msgs = read_recording(tmp_path / "bag")
    ups = [f for f in msgs["/dgn/faults"] if f.kind == "router_up"]
    assert {int(f.router) for f in ups} == set(range(20))
    back_at = max(int(f.tick) for f in ups)
    ticks = [int(r.tick) for r in msgs["/dgn/reports"] if r.tick > 0]
    end = max(ticks)
    assert end > back_at + 150  # the restarted routers ticked on ...
    delivered = np.bincount([int(e.tick) for r in msgs["/dgn/reports"] for e in r.ended if e.reason == "delivered"],
                            minlength=end + 1)
    before = delivered[50:240].mean()
    after = delivered[back_at + 50:end].mean()
    assert after >= 0.8 * before, (before, after)  # ... and are back to their rate


def busy_cores(n: int = 2):
    """``n`` CPU-bound processes of our own: a starved machine, for as long as they run."""
    import subprocess
    import sys

    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def kill_detected_after(bag, killed_ns: int, routers) -> dict[int, float]:
    """Seconds from the kill to each router's recorded ``router_down`` (by recording stamp)."""
    from dgn_routing.tools.bag import read_messages, typestore

    store, out = typestore(), {}
    for _, topic, msgtype, stamp, raw in read_messages(bag, []):
        if topic == "/dgn/faults":
            f = store.deserialize_cdr(raw, msgtype)
            if f.kind == "router_down" and f.router in routers and stamp >= killed_ns:
                out.setdefault(int(f.router), (stamp - killed_ns) / 1e9)
    return out


def test_starved_machine_no_live_router_taken_for_dead_a_kill_still_told_within_3_s(tmp_path):
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import load_network_params
    from dgn_routing.tools.analyze import read_recording

    params = load_network_params(REPO / "config" / "dgn20_free.yaml", record=str(tmp_path / "bag"))
    params = params.with_(respawn=False, status_every=100, router_assignment="consecutive")
    hogs = busy_cores(2)
    killed = {}

    def kill_late(run):
        import time

        time.sleep(18)  # (a starved start-up first: most false deaths were seen there)
        if run.procs["clock"].poll() is None:
            killed["ns"] = time.time_ns()
            os.killpg(run.procs["routers_10-14"].pid, signal.SIGKILL)

    try:
        launch(params, duration=27, workdir=tmp_path / "logs", quiet=False, on_started=kill_late)
    finally:
        for h in hogs:
            h.kill()
    downs = {int(f.router) for f in read_recording(tmp_path / "bag")["/dgn/faults"] if f.kind == "router_down"}
    assert downs == set(range(10, 15)), downs  # only the killed ones
    told = kill_detected_after(tmp_path / "bag", killed["ns"], set(range(10, 15)))
    assert set(told) == set(range(10, 15)) and max(told.values()) < 3.0, told


def test_a_clock_that_did_not_run_counts_no_silence_from_before_it_listens_again():
    """A starved machine can stop the clock's own process (seen: 2 s in a test run, then every
    router of two processes taken for dead and dropped). Its lease events then fire with
    no report read yet: silence counts only from when it runs again, so the waiting reports
    are read first; a router that stays silent is still gone one SILENCE_S later."""
    import rclpy

    from dgn_routing.ros.clock_node import SUSPECT_CHECK_S, ClockNode
    from dgn_routing.ros.common import SILENCE_S
    from dgn_routing.ros.params import load_network_params

    if not rclpy.ok():
        rclpy.init()
    clock = ClockNode(load_network_params(REPO / "config" / "dgn20_free.yaml"), load_topology("dgn20"))
    try:
        now = time.monotonic()
        clock.tick, clock.alive_seen = 100, {3, 4}
        clock.heard = {3: now - 2.5, 4: now - 2.5}  # last read 2.5 s ago: the clock stood still since
        clock.checked_at = now - 2.5
        clock.suspects = {3: now, 4: now}  # both leases read lapsed as it goes on
        clock._check_suspects()
        clock.after_turn()  # (as the spin loop's turn ends: free-running, a death named is declared then)
        assert not clock.down_routers  # nothing read yet: not silence
        end = time.monotonic() + SILENCE_S + 0.5
        while time.monotonic() < end and 4 not in clock.down_routers:
            clock.heard[3] = time.monotonic()  # router 3's reports are read (waiting, then new); 4 sends none
            time.sleep(SUSPECT_CHECK_S)
            clock._check_suspects()
            clock.after_turn()
        assert clock.down_routers == {4}
    finally:
        clock.destroy_node()
        rclpy.try_shutdown()  # (later tests start their own context)


def test_free_running_links_cut_and_restored_both_ends_switch_in_one_tick_and_delivery_goes_on(tmp_path):
    """Free-running routers tick on their own clocks. A link's two ends must take it down (or
    up) in the same tick, or the one that switched first waits for the other for good and
    the whole network stalls behind it (seen: every router stopped at one tick). The clock
    names a tick ahead of every router for each switch. The four links of a bisection are
    cut one by one and restored; at 5 routers a process most ends are in two processes."""
    import networkx as nx
    from test_ros import send_fault_requests

    from dgn_routing.core.topology import load_topology
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams
    from dgn_routing.tools.analyze import analyze_recording
    from dgn_routing.tools.bag import read_messages, typestore

    topo = load_topology("dgn20")
    half, _ = nx.algorithms.community.kernighan_lin_bisection(topo.to_networkx(), seed=0)
    cut = [k for k, (x, y) in enumerate(topo.edges.tolist()) if (x in half) != (y in half)]
    params = NetworkParams(mode="free-running", policy="shortest-bl", packets=40, routers_per_process=5, seed=3,
                           tick_period_ms=20.0, record=str(tmp_path / "bag"), status_every=50, markers_hz=0.0,
                           router_assignment="consecutive")
    changes = [("link_down", lk) for lk in cut] + [("link_up", lk) for lk in cut]
    sent = []

    # each switch is named a lead past the newest tick named before (clock_node._rejoin_tick), so
    # the last one comes up to a status line and a lead per switch past the last status line
    lead = max(5, math.ceil(500.0 / params.tick_period_ms))

    def faults(run):  # then 150 ticks past the last switch, however fast the machine ticks
        if wait_for_tick(run, 60):
            sent.extend(send_fault_requests(run, topo, changes, gap_s=0.7))
            if wait_for_tick(run, last_tick(run) + params.status_every + lead * len(changes) + 150):
                os.killpg(run.procs["clock"].pid, signal.SIGTERM)

    launch(params, duration=90, workdir=tmp_path / "logs", quiet=False, on_started=faults)
    assert len(sent) == len(changes)
    t = analyze_recording(tmp_path / "bag")["totals"]
    assert_books_balance(t)
    store, newest, switches, newest_tick, delivered, clock_last = typestore(), 0, [], {}, [], 0
    for _, topic, msgtype, stamp, raw in read_messages(tmp_path / "bag", []):
        if topic == "/dgn/reports":
            for r in store.deserialize_cdr(raw, msgtype).reports:
                if r.tick > 0:
                    newest = max(newest, int(r.tick))
                    newest_tick[int(r.router)] = int(r.tick)
                    delivered.extend(int(e.tick) for e in r.ended if e.reason == "delivered")
        elif topic == "/dgn/tick":  # the clock's last message: its stop, give or take a report's lag
            clock_last = int(store.deserialize_cdr(raw, msgtype).tick)
        elif topic == "/dgn/faults":
            f = store.deserialize_cdr(raw, msgtype)
            if f.kind in ("link_down", "link_up"):
                switches.append((f.kind, int(f.link), int(f.tick), newest))
    assert [(kind, lk) for kind, lk, _, _ in switches] == changes
    assert all(at > newest_then for _, _, at, newest_then in switches)  # named ahead of every router
    end = min(newest_tick.values())
    assert len(newest_tick) == topo.n_routers and end > max(at for _, _, at, _ in switches) + 100  # none stalled
    per_tick = np.bincount(delivered, minlength=end + 1)[: end + 1]
    # never 50 ticks without a delivery, up to the clock's stop: after it no new packets come,
    # and the routers run on, faster and faster as the network empties, until they are stopped
    assert clock_last > max(at for _, _, at, _ in switches) + 100
    gaps = [i for i in range(1, clock_last - 50) if per_tick[i:i + 50].sum() == 0]
    assert not gaps, f"no delivery in ticks {gaps[0]}-{gaps[0] + 49}; switches (kind, link, tick): " \
                     f"{[s[:3] for s in switches]}"
