"""Population training on Ray (``train --backend ray``). Every cluster here runs inside a
network namespace of its own with only ``lo`` (``unshare -n``): Ray left to itself binds
and dials the machine's address, and tests send nothing past loopback."""

import csv
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch

from dgn_routing.cli import main
from dgn_routing.learn.checkpoint import load_checkpoint

REPO = Path(__file__).resolve().parent.parent
SMALL = ["--packets", "20", "--steps", "120", "--envs", "2", "--hidden", "32", "--heads", "4", "--minibatch", "8",
         "--buffer-size", "2000", "--learning-starts", "30", "--eval-every", "60", "--eval-steps", "100",
         "--eval-envs", "2", "--threads", "1", "--interval", "1", "--episode-steps", "20", "--quiet"]


def in_loopback_namespace(tmp_path: Path, nodes: int, args: list[str], kill: int | None = None,
                          env: dict | None = None) -> dict:
    """``dgn-routing ARGS`` against a Ray cluster of ``nodes`` one-CPU nodes (1: the CLI's
    own), in a new network namespace with only ``lo`` up; what test/ray_cluster.py saw."""
    out = tmp_path / "cluster.json"
    ray_tmp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    env = {**os.environ, **(env or {}), "RAY_TMPDIR": ray_tmp, "RAY_USAGE_STATS_ENABLED": "0"}
    proc = subprocess.run(["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"', sys.executable,
                           str(REPO / "test" / "ray_cluster.py"), str(nodes), str(out),
                           *([] if kill is None else [str(kill)]), "--", *args],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0 and out.is_file(), proc.stderr[-3000:]
    seen = json.loads(out.read_text())
    assert seen["code"] == 0, proc.stderr[-3000:]
    return seen


def generations(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "generations.jsonl").read_text().splitlines()]


def evaluations(run: Path) -> list[dict]:
    with (run / "log.csv").open() as f:
        return [{k: v for k, v in row.items() if k not in ("wall_s", "steps_per_s")} for row in csv.DictReader(f)]


@pytest.mark.parametrize("algo,first,then", [("evo-shared", "ray", "local"), ("evo-mutation", "local", "ray")])
def test_ray_backend_gives_the_local_run_of_the_same_seed_and_resumes_it(tmp_path, algo, first, then):
    """Same seed and population: the same generations (rewards, draws, who copied what), the
    same evaluations, the same final weights, whether members are threads here or Ray actors
    (evo-shared: every actor's copy of the shared buffer must hold what the one object holds).
    The run stops halfway and ``--resume`` goes on on the other backend: the state one saved
    is the other's, and the whole is the uninterrupted local run."""
    common = ["train", "--algo", algo, "--population", "3", "--seed", "5", *SMALL, "--workers", "2"]
    assert main([*common, "--out", str(tmp_path / "local")]) == 0
    split = tmp_path / "split"
    for backend, extra in ((first, ["--steps", "60"]), (then, ["--resume"])):
        args = [*common, *extra, "--out", str(split)]
        if backend == "ray":
            in_loopback_namespace(tmp_path, 1, [*args, "--backend", "ray"])
        else:
            assert main(args) == 0
    local, resumed = generations(tmp_path / "local"), generations(split)
    assert len(local) == 6 and any(g["copied_from_best"] for g in local)  # something was copied
    moved = {"nodes", "bytes_moved"}
    assert [{k: v for k, v in g.items() if k not in moved} for g in resumed] == \
           [{k: v for k, v in g.items() if k not in moved} for g in local]
    on_ray = resumed[:3] if first == "ray" else resumed[3:]
    assert all(g["bytes_moved"] > 0 for g in on_ray if g["copied_from_best"])
    assert not any(g["bytes_moved"] for g in local)
    assert evaluations(split) == evaluations(tmp_path / "local")
    a, _, _ = load_checkpoint(tmp_path / "local" / "final")
    b, _, _ = load_checkpoint(split / "final")
    for (k, v), w in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(v, w), k


def assert_loopback_only(seen: dict) -> None:
    assert seen["interfaces"] == ["lo"], seen
    assert seen["addresses"] == ["127.0.0.1"], seen
    hosts = {s.rsplit(":", 1)[0] for s in seen["listening"]}
    assert seen["listening"] and hosts <= {"127.0.0.1", "0.0.0.0", "*", "[::1]", "[::]", "[::ffff:127.0.0.1]"}, hosts


def assert_one_restart_of_member_1(seen: dict, gens: list[dict], generations_total: int) -> None:
    assert len(seen["killed"]) == 1, seen
    assert len(gens) == generations_total  # every generation, the restart's included
    restarts = [r for g in gens for r in g["restarts"]]
    assert len(restarts) == 1 and restarts[0]["member"] == 1 and restarts[0]["from_generation"] >= 1, restarts


def test_members_spread_over_two_loopback_nodes_survive_a_kill_and_the_best_routes(tmp_path, capsys):
    """Four independent members on a cluster of two one-CPU nodes (time-shared, two a node);
    every socket the cluster listened on was in a namespace with loopback alone, and every
    node said 127.0.0.1. Member 1's worker is SIGKILLed after the first generation: a new
    actor takes its weights, target and Adam of the last generation's end, the generations
    log says so, the run goes on to its end, and the best member's checkpoint routes."""
    run = tmp_path / "run"
    seen = in_loopback_namespace(tmp_path, 2, ["train", "--algo", "evo-independent", "--population", "4",
                                               "--seed", "2", *SMALL, "--steps", "200", "--eval-every", "200",
                                               "--backend", "ray", "--out", str(run)], kill=1)
    assert_loopback_only(seen)
    gens = generations(run)
    assert all(len(g["nodes"]) == 4 for g in gens)
    assert len(set(gens[0]["nodes"])) == 2  # members on both nodes
    assert_one_restart_of_member_1(seen, gens, 10)
    capsys.readouterr()
    assert main(["simulate", "--policy", f"dgn:{run}/final", "--packets", "20", "--steps", "200", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["throughput"] > 0


def test_a_shared_buffer_member_whose_worker_is_killed_restarts_from_the_last_generation(tmp_path):
    """evo-shared is lockstep: the others skip the steps the dead member never made, and the
    new actor goes on with an empty copy of the buffer, to the run's last generation."""
    run = tmp_path / "run"
    seen = in_loopback_namespace(tmp_path, 1, ["train", "--algo", "evo-shared", "--population", "3", "--seed", "4",
                                               *SMALL, "--steps", "200", "--eval-every", "200", "--backend", "ray",
                                               "--out", str(run)], kill=1)
    assert_one_restart_of_member_1(seen, generations(run), 10)
    assert (run / "final.safetensors").is_file()


def run_cli(args: list[str], hide_ray: bool = False) -> subprocess.CompletedProcess:
    code = "import sys\n" + ("sys.modules['ray'] = None\n" if hide_ray else "") + \
        "from dgn_routing.cli import main\nsys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("extra,hide_ray,says", [
    (["--backend", "ray", "--address", "127.0.0.1:9"], False, "--address 127.0.0.1:9: no Ray cluster answers"),
    (["--backend", "ray", "--address", "nowhere"], False, "expected HOST:PORT"),
    (["--backend", "ray"], True, "pip install 'dgn_routing[ray]'"),
    (["--address", "127.0.0.1:6379"], False, "goes with --backend ray"),
])
def test_bad_ray_input_is_one_line_and_exit_2(tmp_path, extra, hide_ray, says):
    proc = run_cli(["train", "--algo", "evo-independent", "--population", "2", *SMALL, "--out", str(tmp_path / "r"),
                    *extra], hide_ray)
    assert proc.returncode == 2, proc.stderr
    assert says in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_ray_backend_is_refused_for_single_model_algorithms(tmp_path):
    proc = run_cli(["train", "--algo", "dgn", "--backend", "ray", "--steps", "10", "--out", str(tmp_path / "r")])
    assert proc.returncode == 2 and "--backend applies only to evo-independent" in proc.stderr, proc.stderr


@pytest.mark.ros
def test_the_ros_trainer_on_a_two_node_cluster_learns_online_and_its_weights_are_swapped_in(tmp_path):
    """``trainer_backend: ray``: a lockstep network whose trainer's two members are Ray actors
    on the two nodes of a loopback cluster (``RAY_ADDRESS``). Generations come, each member's
    node is logged, the best member's weights are broadcast and the policy node routes with
    them; every Ray and DDS socket stayed on loopback."""
    from dgn_routing.ros.params import NetworkParams
    from dgn_routing.tools.analyze import read_recording

    out = tmp_path / "trainer"
    params = NetworkParams(policy="dgn:dgn20", lockstep_tick_ms=30.0, routers_per_process=20, packets=30, ticks=400,
                           trainer=True, trainer_episode_ticks=30, trainer_eval_steps=100, trainer_backend="ray",
                           trainer_out=str(out), record=str(tmp_path / "bag"), status_every=50, markers_hz=0.0)
    config = params.to_yaml(tmp_path / "net.yaml")
    ros = {"ROS_DOMAIN_ID": str(1 + (os.getpid() + 7) % 200), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "ROS_LOG_DIR": str(tmp_path / "ros_logs")}
    seen = in_loopback_namespace(tmp_path, 2, ["launch", str(config), "--duration", "200", "--workdir",
                                               str(tmp_path / "logs")], env=ros)
    assert_loopback_only(seen)
    gens = generations(out)
    assert len(gens) >= 2, (tmp_path / "logs" / "trainer.log").read_text()[-3000:]
    assert [g["version"] for g in gens] == list(range(2, 2 + len(gens)))
    assert len(set(gens[0]["nodes"])) == 2  # one member on each node
    # (the members learned: a generation that came before learning_starts records has no loss)
    assert any(g["td_loss"] for g in gens) and gens[-1]["updates_per_member"] > 10, gens
    assert gens[-1]["bytes_moved"] > 0, gens
    reports = [m for m in read_recording(tmp_path / "bag")["/dgn/reports"] if m.tick > 0]
    used = {(r.policy_name, r.policy_version) for r in reports if r.decisions and not r.fallback}
    assert ("dgn:dgn20", 1) in used and ("trainer:gen1", 2) in used, used


@pytest.mark.parametrize("kw,hide_ray,says", [
    ({"trainer_backend": "spark"}, False, "trainer_backend 'spark': choose local or ray"),
    ({"trainer_address": "head:6379"}, False, "trainer_address names a Ray cluster: it goes with trainer_backend: ray"),
    ({"trainer_backend": "ray"}, True, r"needs Ray, which is not installed: pip install 'dgn_routing\[ray\]'"),
])
def test_a_bad_trainer_backend_is_refused_before_anything_starts(monkeypatch, kw, hide_ray, says):
    from dgn_routing.core.config import ConfigError
    from dgn_routing.ros.params import NetworkParams

    if hide_ray:
        monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ConfigError, match=says):
        NetworkParams(trainer=True, **kw).validate()
