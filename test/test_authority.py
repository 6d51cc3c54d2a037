"""Only the operator and the trainer change a running network: keys, signatures, replays.
The network test starts real nodes and attacks them from a foreign process's node."""

import os
import re
import stat
import threading
import time

import pytest
from conftest import spawn_cli
from test_ros import NO_VIEW, PACE_MS, last_tick, recorded_ended, ros_env, wait_for_tick  # noqa: F401 - ros_env: autouse fixture

from dgn_routing.core.topology import load_topology
from dgn_routing.protocol.authority import ReplayGuard, Signer, Trust, keygen, weights_payload

pytestmark = pytest.mark.ros  # starts ROS processes


def test_keygen_writes_owner_only_private_keys_and_never_overwrites(tmp_path):
    proc = spawn_cli("keygen", str(tmp_path / "k"))
    assert proc.returncode == 0, proc.stderr
    for name in ("operator", "trainer"):
        assert stat.S_IMODE((tmp_path / "k" / f"{name}.key").stat().st_mode) == 0o600
        Signer.from_file(tmp_path / "k" / f"{name}.key")
    again = spawn_cli("keygen", str(tmp_path / "k"))
    assert again.returncode == 2 and "never overwritten" in again.stderr


def test_a_signature_binds_every_field_and_only_trusted_keys_pass(tmp_path):
    keys = keygen(tmp_path)
    trainer, operator = Signer.from_file(keys["trainer"][0]), Signer.from_file(keys["operator"][0])
    trust = Trust.from_files(weights=[keys["trainer"][1]], swaps=[keys["operator"][1]])
    payload = weights_payload("dgn20", "trainer:gen1", 2, b"bytes", "{}")
    sig = trainer.sign(payload)
    assert trust.check(("weights",), trainer.key_id, sig, payload) == ""
    assert "does not trust" in trust.check(("swaps",), trainer.key_id, sig, payload)  # a right it was not given
    assert "not signed" in trust.check(("weights",), "", b"", payload)
    for changed in (weights_payload("other", "trainer:gen1", 2, b"bytes", "{}"),
                    weights_payload("dgn20", "trainer:gen2", 2, b"bytes", "{}"),
                    weights_payload("dgn20", "trainer:gen1", 3, b"bytes", "{}"),
                    weights_payload("dgn20", "trainer:gen1", 2, b"bytez", "{}"),
                    weights_payload("dgn20", "trainer:gen1", 2, b"bytes", "{ }")):
        assert "does not match" in trust.check(("weights",), trainer.key_id, sig, changed)
    assert "does not trust" in trust.check(("weights",), operator.key_id, operator.sign(payload), payload)
    guard, now = ReplayGuard(30.0), time.time_ns()
    nonce = os.urandom(16)
    assert guard.check(nonce, now, now) == "" and "replay" in guard.check(nonce, now, now)
    assert "window" in guard.check(os.urandom(16), now - int(60e9), now)


@pytest.mark.parametrize("what", ["missing", "not a key", "wrong kind"])
def test_bad_key_files_one_line_exit_2_nothing_started(tmp_path, what):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    keys = keygen(tmp_path / "k")
    bad = tmp_path / "bad.pub"
    if what == "not a key":
        bad.write_text("hello\n")
    elif what == "wrong kind":  # a valid PEM key, but not Ed25519
        bad.write_bytes(ec.generate_private_key(ec.SECP256R1()).public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    config = tmp_path / "net.yaml"
    config.write_text("dgn_routing:\n  ros__parameters:\n    policy: shortest-bl\n    ticks: 5\n"
                      f"    trust_swaps: [{keys['operator'][1]}]\n    trust_faults: [{bad}]\n")
    proc = spawn_cli("launch", str(config), "--workdir", str(tmp_path / "work"))
    assert proc.returncode == 2 and str(bad) in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
    assert not (tmp_path / "work").exists()  # nothing started
    proc = spawn_cli("swap", "--policy", "dgn:general", "--key", str(bad))
    assert proc.returncode == 2 and str(bad) in proc.stderr and proc.stderr.count("\n") == 1
    proc = spawn_cli("fault", "link", "0", "1", "down", "--key", str(keys["operator"][1]))  # a public key: wrong kind
    assert proc.returncode == 2 and "private key" in proc.stderr


def test_strangers_cannot_change_a_running_network_the_operator_and_trainer_still_can(tmp_path):
    import rclpy
    from dgn_routing_msgs.msg import FaultEvent, FaultRequest, WeightsBroadcast
    from dgn_routing_msgs.srv import SwapPolicy
    from rclpy.node import Node

    from dgn_routing.ros.common import (LATCHED, RELIABLE, SERVICE_SWAP, TOPIC_FAULT_REQUEST, TOPIC_FAULTS,
                                        TOPIC_WEIGHTS, WEIGHTS_READER)
    from dgn_routing.ros.convert import SCHEMA_VERSION
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams
    from dgn_routing.ros.policy_node import weights_message
    from dgn_routing.ros.swap import fault_request
    from dgn_routing.tools.analyze import read_recording

    stranger_key = keygen(tmp_path / "stranger", names=("trainer",))["trainer"][0]
    stranger = Signer.from_file(stranger_key)
    params = NetworkParams(lockstep_tick_ms=PACE_MS, markers_hz=NO_VIEW, policy="dgn:dgn20", packets=30, ticks=500,
                           routers_per_process=20, status_every=10, trainer=True, trainer_episode_ticks=40,
                           trainer_eval_steps=60, trainer_out=str(tmp_path / "trainer"), record=str(tmp_path / "bag"))
    seen = {"weights": [], "faults": []}
    events = {}

    def attack(run):
        rclpy.init()
        node = Node("stranger")
        lock = threading.Lock()
        node.create_subscription(WeightsBroadcast, TOPIC_WEIGHTS, lambda m: seen["weights"].append(m), WEIGHTS_READER)
        node.create_subscription(FaultEvent, TOPIC_FAULTS, lambda m: seen["faults"].append(m.reason), RELIABLE)
        weights_pub = node.create_publisher(WeightsBroadcast, TOPIC_WEIGHTS, LATCHED)
        fault_pub = node.create_publisher(FaultRequest, TOPIC_FAULT_REQUEST, RELIABLE)
        swap = node.create_client(SwapPolicy, SERVICE_SWAP)
        stop = threading.Event()

        def spin():
            while not stop.is_set():
                with lock:
                    rclpy.spin_once(node, timeout_sec=0.02)

        spinner = threading.Thread(target=spin, daemon=True)
        spinner.start()
        policy_log = tmp_path / "logs" / "policy_0.log"

        def wait_matched(pub, topic):
            # a reader that has not matched this fresh writer yet never sees what it publishes
            end = time.time() + 20
            while time.time() < end:
                with lock:  # our own reader of the weights counts in the graph, whether or not it matches
                    others = node.count_subscribers(topic) - (topic == TOPIC_WEIGHTS)
                if others >= 1 and pub.get_subscription_count() >= others:
                    return
                time.sleep(0.05)
            raise RuntimeError(f"no reader of {topic} matched the stranger's writer")

        def wait_log(text):
            while text not in policy_log.read_text():
                if run.procs["clock"].poll() is not None:
                    raise RuntimeError(f"the run ended before {text!r}")
                time.sleep(0.05)

        try:
            if not wait_for_tick(run, 20):
                return
            wait_matched(weights_pub, TOPIC_WEIGHTS)
            wait_matched(fault_pub, TOPIC_FAULT_REQUEST)
            swap.wait_for_service(timeout_sec=20)
            # the network's parameters: shown by the clock's standard services, and read-only
            from rclpy.parameter import Parameter
            from rclpy.parameter_client import AsyncParameterClient

            with lock:
                params_client = AsyncParameterClient(node, "/dgn_clock")
            params_client.wait_for_services(timeout_sec=20)

            def result(future):
                while not future.done():
                    time.sleep(0.02)
                return future.result()

            got = result(params_client.get_parameters(["ticks", "policy", "trust_faults"])).values
            events["params"] = [got[0].integer_value, got[1].string_value, list(got[2].string_array_value)]
            events["set_params"] = result(params_client.set_parameters([Parameter("ticks", value=5)])).results[0]
            # every other node of the network shows them too (routers: the process's leader)
            events["elsewhere"] = {}
            for name in ("/router_0", "/dgn_policy_0", "/dgn_trainer", "/dgn_recorder"):
                with lock:
                    client = AsyncParameterClient(node, name)
                client.wait_for_services(timeout_sec=20)
                got = result(client.get_parameters(["ticks", "trainer_backend"])).values
                refused = result(client.set_parameters([Parameter("ticks", value=5)])).results[0]
                events["elsewhere"][name] = (got[0].integer_value, got[1].string_value, refused.successful)
            # well-formed weights of the right shapes: unsigned, and signed by an unknown key, at the top version
            weights_pub.publish(weights_message("general", 4294967295, "dgn20"))
            time.sleep(0.3)
            weights_pub.publish(weights_message("general", 4294967295, "dgn20", stranger))
            future = swap.call_async(SwapPolicy.Request(weights=weights_message("general", 99, "dgn20")))
            while not future.done():
                time.sleep(0.02)
            events["unsigned_swap"] = future.result()
            fault_pub.publish(FaultRequest(schema_version=SCHEMA_VERSION, kind="link_down", link=0, router=-1,
                                           network="dgn20", nonce=os.urandom(16), issued_ns=time.time_ns()))
            # the operator's signed fault goes in (as `dgn-routing fault` signs it); the same bytes sent again do not
            operator = Signer.from_file(run.params.operator_key)
            down = fault_request("link_down", 0, "dgn20", operator)
            with lock:
                fault_pub.publish(down)
            wait_for_tick(run, last_tick(run) + 20)
            with lock:
                fault_pub.publish(fault_request("link_up", 0, "dgn20", operator))
            wait_for_tick(run, last_tick(run) + 20)
            with lock:
                fault_pub.publish(down)  # a replay of the signed link_down
            # the clock's refusal, as it goes out (the recording is checked below too)
            end = time.time() + 20
            while time.time() < end and not any("replay" in r for r in seen["faults"]):
                time.sleep(0.05)
            events["replay_refused_live"] = any("replay" in r for r in seen["faults"])
            # a replay of the trainer's generation 1 once generation 2 runs
            wait_log("swapped to trainer:gen2 v3")
            gen1 = next(m for m in seen["weights"] if m.name == "trainer:gen1")
            with lock:
                weights_pub.publish(gen1)
            # the operator's signed swap, then the trainer's next generation on top of it
            events["swap"] = spawn_cli("swap", "--policy", "dgn:general", "--key", run.params.operator_key, timeout=60)
            events["swapped_at"] = last_tick(run)
            # `dgn-routing fault` with a key the network does not trust: the clock's reason, exit 2
            a, b = (str(int(x)) for x in load_topology("dgn20").edges[0])
            events["stranger_fault"] = spawn_cli("fault", "link", a, b, "down", "--key", str(stranger_key), timeout=60)
            events["done"] = True
        except Exception as exc:  # noqa: BLE001 - said by the assertion below
            import traceback

            events["error"] = f"{exc!r}: {traceback.format_exc()}"
        finally:
            stop.set()
            spinner.join()
            node.destroy_node()
            rclpy.try_shutdown()

    run = launch(params, duration=280, workdir=tmp_path / "logs", quiet=False, on_started=attack)
    assert run.procs["clock"].returncode == 0
    assert "error" not in events, events.get("error")
    assert events.get("done"), events  # every step ran while the network did
    assert events["unsigned_swap"].ok is False and "not signed" in events["unsigned_swap"].message
    assert events["params"] == [500, "dgn:dgn20", list(run.params.trust_faults)]
    assert not events["set_params"].successful and "read-only" in events["set_params"].reason
    assert events["elsewhere"] == {name: (500, "local", False)
                                   for name in ("/router_0", "/dgn_policy_0", "/dgn_trainer", "/dgn_recorder")}
    assert "swapped to dgn:general" in events["swap"].stdout, events["swap"]
    fault = events["stranger_fault"]
    assert fault.returncode == 2 and fault.stderr.count("\n") == 1, fault
    assert "refused" in fault.stderr and "does not trust" in fault.stderr and stranger.key_id in fault.stderr, fault
    msgs = read_recording(tmp_path / "bag")
    faults = msgs["/dgn/faults"]
    link_events = [(f.kind, f.link) for f in faults if f.kind in ("link_down", "link_up")]
    assert link_events == [("link_down", 0), ("link_up", 0)]  # the unsigned request and the replay changed nothing
    refused = [f.reason for f in faults if f.kind == "unauthorized"]
    assert sum("not signed" in r for r in refused) >= 3  # weights, swap, fault
    assert any(stranger.key_id in r for r in refused)
    clock_log = [line for line in (tmp_path / "logs" / "clock.log").read_text().splitlines() if "fault" in line]
    assert events["replay_refused_live"], (seen["faults"], clock_log)  # the clock refused the replay as it came
    assert any("replay" in r and "fault_request" in r for r in refused), refused  # and the recorder kept that
    _, reports = recorded_ended(tmp_path / "bag")
    used = {(r.policy_name, r.policy_version) for r in reports if r.decisions and not r.fallback}
    assert all(v < 100 for _, v in used) and ("dgn:general", 99) not in used  # no stranger's weights ever decided
    assert all(name in ("dgn:dgn20", "dgn:general") or name.startswith("trainer:gen") for name, _ in used)
    def ticks_of(name):
        return [r.tick for r in reports if r.policy_name == name and r.decisions and not r.fallback]

    assert max(ticks_of("trainer:gen1")) < min(ticks_of("trainer:gen2"))  # the replayed generation never came back
    # (v3 or a later generation, whichever runs when the replay comes)
    assert re.search(r"ignored weights trainer:gen1 v2: not newer than v([3-9]|\d\d)",
                     (tmp_path / "logs" / "policy_0.log").read_text())
    swap_version = int(events["swap"].stdout.split(" v")[1].split()[0])
    assert ("dgn:general", swap_version) in used
    later = [v for n, v in used if n.startswith("trainer:gen") and v > swap_version]
    assert later, used  # the trainer's signed generations still go into use after the operator's swap


def test_launch_makes_keys_once_and_a_work_folder_used_again_keeps_them(tmp_path):
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams

    params = NetworkParams(policy="shortest-bl", ticks=5, routers_per_process=20, markers_hz=0.0)
    first = launch(params, duration=60, workdir=tmp_path / "work", quiet=True)
    key = (tmp_path / "work" / "keys" / "operator.key").read_bytes()
    again = launch(params, duration=60, workdir=tmp_path / "work", quiet=True)
    assert first.procs["clock"].returncode == 0 and again.procs["clock"].returncode == 0
    assert again.params.operator_key == first.params.operator_key
    assert (tmp_path / "work" / "keys" / "operator.key").read_bytes() == key
    assert stat.S_IMODE((tmp_path / "work" / "keys" / "trainer.key").stat().st_mode) == 0o600
