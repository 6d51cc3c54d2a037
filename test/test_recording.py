"""Recordings that survive their recorder: a file cut anywhere reads to its last complete
chunk, reindex makes it whole for any reader, and on a real network a killed, restarted or
starved recorder leaves a record that equals the simulator where it has one."""

import os
import shutil
import signal
import subprocess

import numpy as np
import pytest
from conftest import spawn_cli
from test_distributed import sim_ended
from test_ros import NO_VIEW, PACE_MS, recorded_ended, ros_env, wait_for_tick  # noqa: F401 - ros_env: autouse fixture

from dgn_routing.core.sim import Scenario
from dgn_routing.core.topology import load_topology
from dgn_routing.learn.registry import make_policy

pytestmark = pytest.mark.ros  # starts ROS processes


def _tick_bytes(store, i: int) -> bytes:
    Tick = store.types["dgn_routing_msgs/msg/Tick"]
    msg = Tick(schema_version=Tick.SCHEMA_VERSION, tick=i, injected=[], stop=False,
               down_links=np.zeros(0, np.int32), down_routers=np.zeros(0, np.int32))
    return store.serialize_cdr(msg, Tick.__msgtype__)


def _read_ticks(bag):
    from dgn_routing.tools.bag import read_messages, typestore

    store, coverage = typestore(), []
    ticks = [store.deserialize_cdr(raw, t).tick for _, _, t, _, raw in read_messages(bag, coverage)]
    return ticks, coverage


def test_a_file_cut_anywhere_reads_to_its_last_flush_and_reindex_makes_it_whole(tmp_path):
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    from dgn_routing.tools.bag import BagWriter, qos_yaml, reindex, typestore

    store = typestore()
    writer = BagWriter(tmp_path / "whole")
    writer.add_topic("/dgn/tick", "dgn_routing_msgs/msg/Tick", qos_yaml(1000, False))
    flushed = []  # (file size after a flush, messages written by then)
    for i in range(1, 3001):
        writer.write("/dgn/tick", 1_000_000 * i, _tick_bytes(store, i))
        if i % 97 == 0:
            writer.flush()
            flushed.append((writer.path.stat().st_size, i))
    writer.flush()
    data = writer.path.read_bytes()  # what a SIGKILL now leaves: flushed, never finished
    rng = np.random.default_rng(0)
    for cut in sorted(rng.integers(0, len(data), 25)):
        bag = tmp_path / f"cut_{cut}"
        bag.mkdir()
        (bag / "cut_0.mcap").write_bytes(data[:cut])
        ticks, coverage = _read_ticks(bag)
        assert ticks == list(range(1, len(ticks) + 1))  # a prefix, in order
        assert len(ticks) >= max((n for size, n in flushed if size <= cut), default=0)  # nothing flushed is lost
        assert not coverage[0].complete and coverage[0].problem
        files = reindex(bag)
        assert files[0].messages == len(ticks) and (bag / "cut_0.mcap.broken").read_bytes() == data[:cut]
        with Reader(bag) as reader:  # an independent reader opens it now
            assert [store.deserialize_cdr(raw, c.msgtype).tick for c, _, raw in reader.messages()] == ticks
        with open(bag / "cut_0.mcap", "rb") as f:
            assert sum(1 for _ in make_reader(f).iter_messages()) == len(ticks)
    writer.close()
    with Reader(tmp_path / "whole") as reader:
        assert reader.message_count == 3000


def test_reindex_of_a_folder_without_recordings_is_one_line_exit_2(tmp_path):
    proc = spawn_cli("reindex", str(tmp_path))
    assert proc.returncode == 2 and "no .mcap file" in proc.stderr and proc.stderr.count("\n") == 1
    proc = spawn_cli("analyze", str(tmp_path / "nothing_here"))
    assert proc.returncode == 2 and "no such recording folder" in proc.stderr


def test_a_recording_of_another_schema_version_is_refused_in_one_line_and_left_as_it_is(tmp_path):
    """A recording made by a release with another message layout (schema 4, say) is not
    read as this one's: `analyze` says which version it holds and which it reads."""
    from dgn_routing.tools.analyze import analyze_recording
    from dgn_routing.tools.bag import BagWriter, qos_yaml, schema_version, typestore

    store, old = typestore(), schema_version() - 1
    writer = BagWriter(tmp_path / "old")
    writer.add_topic("/dgn/tick", "dgn_routing_msgs/msg/Tick", qos_yaml(1000, False))
    writer.add_topic("/dgn/reports", "dgn_routing_msgs/msg/TickReports", qos_yaml(1000, False))
    for i in range(1, 4):
        raw = bytearray(_tick_bytes(store, i))
        raw[4:6] = old.to_bytes(2, "little")  # its first field, as an older release wrote it
        writer.write("/dgn/tick", 1_000_000 * i, bytes(raw))
        writer.write("/dgn/reports", 1_000_000 * i + 1, old.to_bytes(2, "little").join([b"\x00\x01\x00\x00", b"?"]))
    writer.close()
    before = {p.name: p.read_bytes() for p in (tmp_path / "old").iterdir()}
    with pytest.raises(ValueError, match=f"schema version {old}; this dgn_routing reads version {old + 1}"):
        analyze_recording(tmp_path / "old")
    proc = spawn_cli("analyze", str(tmp_path / "old"))
    assert proc.returncode == 2 and f"schema version {old};" in proc.stderr and proc.stderr.count("\n") == 1
    assert {p.name: p.read_bytes() for p in (tmp_path / "old").iterdir()} == before  # nothing changed
    # beside this release's messages (its reports first), the others are counted and left out
    from dgn_routing.tools.analyze import read_recording

    Reports = store.types["dgn_routing_msgs/msg/TickReports"]
    writer = BagWriter(tmp_path / "mixed")
    writer.add_topic("/dgn/reports", Reports.__msgtype__, qos_yaml(1000, False))
    writer.add_topic("/dgn/tick", "dgn_routing_msgs/msg/Tick", qos_yaml(1000, False))
    empty = Reports(schema_version=old + 1, node="/router_0", reports=[])
    writer.write("/dgn/reports", 1, store.serialize_cdr(empty, Reports.__msgtype__))
    for i in range(1, 4):
        raw = bytearray(_tick_bytes(store, i))
        if i == 2:
            raw[4:6] = old.to_bytes(2, "little")
        writer.write("/dgn/tick", 1_000_000 * i, bytes(raw))
    writer.close()
    msgs = read_recording(tmp_path / "mixed")
    assert [m.tick for m in msgs["/dgn/tick"]] == [1, 3] and msgs["other_schema"] == [old]


# --- on a real network ------------------------------------------------------------------

TICKS, KILL_AT = 450, 200


def _network(tmp_path, bag, **kw):
    from dgn_routing.ros.params import NetworkParams

    return NetworkParams(policy="shortest-bl", packets=40, ticks=TICKS, routers_per_process=10, seed=4,
                         lockstep_tick_ms=PACE_MS, status_every=10, record=str(bag), markers_hz=NO_VIEW, **kw)


def _expected():
    topo = load_topology("dgn20")
    return sim_ended(topo, Scenario(packets=40), make_policy("shortest-bl", topo), TICKS, seed=4)


def _complete_ticks(reports):
    """Ticks with every router's report in the record."""
    per_tick = {}
    for r in reports:
        per_tick.setdefault(int(r.tick), set()).add(int(r.router))
    return {t for t, routers in per_tick.items() if len(routers) == 20}


def _kill_recorder_at(tick, when):
    def act(run):
        if wait_for_tick(run, tick):
            when["tick"] = tick
            os.killpg(run.procs["recorder"].pid, signal.SIGKILL)
    return act


def test_recorder_killed_mid_run_reindexed_reads_with_two_readers_and_equals_the_simulator(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from dgn_routing.ros.launch import launch
    from dgn_routing.tools.analyze import analyze_recording

    bag, when = tmp_path / "bag", {}
    run = launch(_network(tmp_path, bag), duration=240, workdir=tmp_path / "logs", quiet=False,
                 on_started=_kill_recorder_at(KILL_AT, when))
    assert run.procs["clock"].returncode == 0 and when["tick"] == KILL_AT  # the network went on to its last tick
    assert run.procs["recorder"].returncode == -signal.SIGKILL and not run.respawned
    assert not (bag / "metadata.yaml").exists()
    proc = spawn_cli("reindex", str(bag))
    assert proc.returncode == 0 and "rebuilt from its complete chunks" in proc.stdout, proc.stderr
    t = analyze_recording(bag)["totals"]
    rec = t["record"]
    assert rec["partial"] and rec["ticks"][0] == 1 and not rec["gaps"]
    assert any("no stop tick" in w for w in rec["why"])
    got, reports = recorded_ended(bag)
    complete = _complete_ticks(reports)
    assert len([x for x in complete if x <= KILL_AT]) >= 0.95 * KILL_AT  # at most the moment before the kill is lost
    assert complete == set(range(1, max(complete) + 1))
    expected = [e for e in _expected() if e[0] in complete]
    assert len(expected) > 500 and [e for e in got if e[0] in complete] == expected
    # the books over the recorded range: what had not ended was in flight when the record stopped
    assert t["injected"] + t["unaccounted"] == t["delivered"] + sum(t["lost"].values()) + t["in_flight"] + \
        t["ended_unrecorded"]
    assert t["unaccounted"] == 0 and t["ended_unrecorded"] == 0 and 0 < t["in_flight"] <= 40
    # an independent reader, on the rebuilt folder
    delivered = []
    for path in sorted(bag.glob("*.mcap")):
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, _, _, msg in reader.iter_decoded_messages(topics=["/dgn/reports"]):
                delivered += [(int(e.tick), int(e.slot), int(e.pid), int(e.delay) if e.reason == "delivered" else -1)
                              for r in msg.reports if r.tick > 0 for e in r.ended]
    assert sorted(delivered) == got


def test_recorder_killed_and_respawned_the_record_covers_the_run_but_a_reported_gap(tmp_path):
    from dgn_routing.ros.launch import launch
    from dgn_routing.tools.analyze import analyze_recording

    bag, when = tmp_path / "bag", {}
    run = launch(_network(tmp_path, bag, respawn=True), duration=240, workdir=tmp_path / "logs", quiet=False,
                 on_started=_kill_recorder_at(KILL_AT, when))
    assert run.procs["clock"].returncode == 0 and run.respawned == {"recorder": 1}
    assert sorted(p.name for p in bag.glob("*.mcap")) == ["bag_0.mcap", "bag_1.mcap"]  # split: one file a start
    proc = spawn_cli("analyze", str(bag), "--json")
    assert proc.returncode == 0, proc.stderr
    t = analyze_recording(bag)["totals"]
    rec = t["record"]
    assert rec["ticks"] == [1, TICKS] and len(rec["gaps"]) == 1
    gap = rec["gaps"][0]
    assert 0 < gap["seconds"] < 6 and gap["ticks"] and KILL_AT - 20 <= gap["ticks"][0] <= gap["ticks"][1] < TICKS
    assert rec["partial"] and any("restarted" in w for w in rec["why"])
    got, reports = recorded_ended(bag)
    complete = _complete_ticks(reports)
    missing = set(range(gap["ticks"][0], gap["ticks"][1] + 1))
    assert set(range(1, TICKS + 1)) - missing == complete  # every tick outside the gap is whole
    expected = [e for e in _expected() if e[0] in complete]
    assert [e for e in got if e[0] in complete] == expected
    assert t["injected"] + t["unaccounted"] == t["delivered"] + sum(t["lost"].values()) + t["in_flight"] + \
        t["ended_unrecorded"]
    assert t["ended_unrecorded"] > 0  # packets whose end fell into the gap
    assert 0 < t["in_flight"] <= 40


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MB file system: a recording fills it part of the way through the run (about two
    thirds: the whole run takes 1.4 MB, its TickReports one a pass of each process)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1000k", "tmpfs", str(disk)], capture_output=True,
                          text=True, check=False)
    if proc.returncode != 0:
        pytest.fail(f"this test mounts a small tmpfs (as the netns tests need root): {proc.stderr.strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_recording_disk_full_mid_run_the_network_finishes_the_launcher_says_why_the_record_reads(
        tmp_path, small_disk, capsys):
    from dgn_routing.ros.launch import launch
    from dgn_routing.tools.analyze import analyze_recording

    bag = small_disk / "bag"
    run = launch(_network(tmp_path, bag, respawn=True), duration=240, workdir=tmp_path / "logs", quiet=True)
    assert run.procs["clock"].returncode == 0  # every tick ran
    assert run.procs["recorder"].returncode == 2 and "recorder" not in run.respawned  # a restart would not help
    err = capsys.readouterr().err
    line = next(x for x in err.splitlines() if "recorder exited" in x)
    assert "No space left on device" in line and str(bag) in line
    got, reports = recorded_ended(bag)
    complete = _complete_ticks(reports)
    assert 20 < max(complete) < TICKS and complete == set(range(1, max(complete) + 1))
    assert [e for e in got if e[0] in complete] == [e for e in _expected() if e[0] in complete]
    rec = analyze_recording(bag)["totals"]["record"]  # the full disk leaves no room to rebuild: read as it is
    assert rec["partial"] and rec["repaired"].startswith("read as it is")
    # once there is room (a copy elsewhere), reindex makes it whole
    shutil.copytree(bag, tmp_path / "copy")
    assert spawn_cli("reindex", str(tmp_path / "copy")).returncode == 0
    assert recorded_ended(tmp_path / "copy")[0] == got
