import json

import pytest
from conftest import run_cli


def assert_one_line_error(proc, *fragments):
    assert proc.returncode == 2, proc.stderr
    lines = [l for l in proc.stderr.strip().splitlines() if l]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert lines[0].startswith("dgn-routing: error:")
    for f in fragments:
        assert f in lines[0], lines[0]


def test_simulate_json_has_the_metrics():
    proc = run_cli("simulate", "--policy", "shortest-bl", "--packets", "20", "--steps", "600", "--seed", "1",
                   "--batch", "3", "--json")
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    for key in ("mean_delay", "throughput", "delivered", "injected", "in_flight", "steps", "packets"):
        assert key in r
    assert r["steps"] == 600 and r["packets"] == 20 and r["batch"] == 3
    assert r["injected"] == r["delivered"] + r["in_flight"] + r["dropped"]
    assert "step/s" not in proc.stderr  # no progress bar in --json mode


def test_simulate_is_deterministic_by_seed():
    args = ("simulate", "--policy", "random", "--steps", "300", "--batch", "2", "--json")
    a, b, c = run_cli(*args, "--seed", "4"), run_cli(*args, "--seed", "4"), run_cli(*args, "--seed", "5")
    assert json.loads(a.stdout) == json.loads(b.stdout)
    assert json.loads(a.stdout)["mean_delay"] != json.loads(c.stdout)["mean_delay"]


def test_simulate_table_and_generator_and_graphml(zoo):
    proc = run_cli("simulate", "--topology", "regular:n=16,degree=3,seed=2", "--packets", "10", "--steps", "300")
    assert proc.returncode == 0, proc.stderr
    assert "mean delay" in proc.stdout and "shortest-bl" in proc.stdout
    proc = run_cli("simulate", "--topology", str(zoo / "Eunetworks.graphml"), "--largest-component",
                   "--steps", "200", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["topology"] == "Eunetworks"
    assert "note: Eunetworks: kept the largest component" in proc.stderr


def test_compare_prints_all_baselines():
    proc = run_cli("compare", "--steps", "400", "--batch", "2")
    assert proc.returncode == 0, proc.stderr
    for name in ("random", "shortest", "shortest-bl", "q-routing", "dgn:dgn20"):
        assert f"\n{name} " in proc.stdout


def test_config_file_and_unknown_key(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("dgn_routing:\n  ros__parameters:\n    packets: 30\n    steps: 200\n    policy: shortest\n")
    proc = run_cli("simulate", "--config", str(good), "--json")
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    assert r["packets"] == 30 and r["policy"] == "shortest"
    bad = tmp_path / "bad.yaml"
    bad.write_text("dgn_routing:\n  ros__parameters:\n    pakets: 30\n")
    assert_one_line_error(run_cli("simulate", "--config", str(bad)), "'pakets' do not exist")


def test_shipped_config_runs():
    proc = run_cli("simulate", "--config", "config/dgn20.yaml", "--steps", "1500", "--json")
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize(
    "args,fragments",
    [
        (["--topology", "missing.graphml"], ["not found"]),
        (["--topology", "ring:n=4"], ["unknown topology or generator 'ring'"]),
        (["--packets", "0"], ["--packets", "positive"]),
        (["--steps", "-5"], ["--steps"]),
        (["--batch", "0"], ["--batch"]),
        (["--policy", "magic"], ["unknown policy 'magic'"]),
        (["--steps", "10", "--warmup", "10"], ["--warmup"]),
        (["--topology", "nearest:n=30,degree=1,seed=0"], ["disconnected", "--largest-component"]),
        (["--policy", "dgn:general", "--neighbours", "5"], ["--neighbours 5", "dgn:general", "built for 3"]),
    ],
)
def test_bad_input_is_one_line_exit_2(args, fragments):
    assert_one_line_error(run_cli("simulate", *args), *fragments)


def test_a_learned_policy_runs_with_its_own_neighbourhood_size():
    """Without --neighbours a learned policy observes with its own K; the same K given is
    accepted (another K is refused: see the bad-input cases)."""
    runs = [run_cli("simulate", "--policy", "dgn:general", "--steps", "60", "--json", *extra)
            for extra in ([], ["--neighbours", "3"])]
    assert [p.returncode for p in runs] == [0, 0], [p.stderr for p in runs]
    assert json.loads(runs[0].stdout) == json.loads(runs[1].stdout)


def test_malformed_and_disconnected_graphml(tmp_path, zoo):
    bad = tmp_path / "broken.graphml"
    bad.write_text("<graphml><graph")
    assert_one_line_error(run_cli("simulate", "--topology", str(bad)), "broken.graphml", "not a readable GraphML")
    assert_one_line_error(run_cli("simulate", "--topology", str(zoo / "Bandcon.graphml")), "disconnected")


def test_draw_writes_a_png(tmp_path):
    out = tmp_path / "fig.png"
    proc = run_cli("draw", "--topology", "dgn20", "--packets", "30", "--steps", "20", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10000


def test_bench_sim_json():
    proc = run_cli("bench", "sim", "--packets", "20", "--batch", "4", "--steps", "5", "--json")
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    assert r["packet_steps_per_s"] > 0 and r["batch"] == 4 and r["packets"] == 20


def test_topology_command_reports_rules(zoo):
    proc = run_cli("topology", "--topology", str(zoo / "Interoute.graphml"), "--largest-component", "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert any("self-loop" in n for n in info["notes"])


def test_evaluate_writes_table_json_and_plot(tmp_path):
    out = tmp_path / "eval"
    proc = run_cli("evaluate", "--policies", "random,shortest-bl",
                   "--scenarios", "dgn20@10,regular:n=12,degree=3,seed=1@8",
                   "--seeds", "3", "--steps", "200", "--warmup", "50", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    md = (tmp_path / "eval.md").read_text()
    assert "| dgn20@10 | shortest-bl |" in md and "regular:n=12,degree=3,seed=1@8" in md
    rows = json.loads((tmp_path / "eval.json").read_text())
    assert len(rows) == 4 and all(len(r["per_seed_delay"]) == 3 and r["accounted"] for r in rows)
    bl = next(r for r in rows if r["scenario"] == "dgn20@10" and r["policy"] == "shortest-bl")
    rnd = next(r for r in rows if r["scenario"] == "dgn20@10" and r["policy"] == "random")
    assert bl["mean_delay"] < rnd["mean_delay"]
    assert (tmp_path / "eval.png").read_bytes()[:4] == b"\x89PNG"
    bad = run_cli("evaluate", "--policies", "nope", "--out", str(out))
    assert bad.returncode == 2 and "unknown policy 'nope'" in bad.stderr


def test_draw_with_a_learned_policy_of_another_spec(tmp_path):
    out = tmp_path / "general.png"  # dgn:general observes max degree 6 on a degree-3 graph
    proc = run_cli("draw", "--policy", "dgn:general", "--packets", "20", "--steps", "10", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_simulate_with_faults_loses_packets_to_them_and_keeps_delivering():
    args = ("simulate", "--packets", "30", "--steps", "900", "--warmup", "450", "--batch", "2", "--seed", "3", "--json")
    plain = json.loads(run_cli(*args).stdout)
    proc = run_cli(*args, "--fault", "300:router_down:4", "--fault", "300:link_down:1-5", "--fault", "600:router_up:4")
    assert proc.returncode == 0, proc.stderr
    faulty = json.loads(proc.stdout)
    assert plain["lost_to_faults"] == 0 < faulty["lost_to_faults"]
    assert faulty["injected"] == (faulty["delivered"] + faulty["dropped"] + faulty["lost_to_faults"]
                                  + faulty["in_flight"])
    assert 0.5 * plain["throughput"] < faulty["throughput"]  # the steps after the first fault still deliver
    for bad, words in (("300:link_down:1-4", "routers 1 and 4 share no link"),
                       ("3:router_down:44", "router 44 is not in dgn20"), ("x:router_down:1", "expected STEP")):
        assert_one_line_error(run_cli("simulate", "--steps", "50", "--fault", bad), words)
