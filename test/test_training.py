import csv
import json

import numpy as np
import pytest
import torch

from dgn_routing.core.files import CheckpointError
from dgn_routing.learn.checkpoint import load_checkpoint
from dgn_routing.learn.dqn import train
from dgn_routing.learn.hparams import config_from
from dgn_routing.learn.learner import attention_kl


def tiny(**kw):
    base = dict(packets=10, steps=120, envs=2, hidden=32, heads=4, minibatch=4, buffer_size=500,
                learning_starts=20, eval_every=60, eval_steps=60, eval_envs=1, threads=1)
    return config_from(**{**base, **kw})


def weights(path):
    model, _, _ = load_checkpoint(path)
    return {k: v.clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("algo", ["dgn", "dgn-r", "dgn-m", "dqn", "commnet"])
def test_each_algo_trains_and_writes_checkpoint_and_logs(tmp_path, algo):
    result = train(tiny(algo=algo, steps=60, eval_every=60), tmp_path / algo, progress=False)
    _, spec, sidecar = load_checkpoint(result.final_checkpoint)
    assert sidecar["algo"] == algo and sidecar["training"]["steps"] == 60
    assert sidecar["training"]["env_steps"] == 120
    rows = list(csv.DictReader(open(tmp_path / algo / "log.csv")))
    assert [int(r["step"]) for r in rows] == [60]
    assert float(rows[0]["td_loss"]) > 0 and rows[0]["baseline_delay"]
    assert any((tmp_path / algo / "tb").iterdir())
    load_checkpoint(tmp_path / algo / "best")  # model selected on the evaluation seeds


def tensorboard_scalars(run, tag="eval/delay") -> list[tuple[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)]


def test_resume_continues_the_same_run_exactly(tmp_path):
    straight = train(tiny(steps=120), tmp_path / "straight", progress=False)
    train(tiny(steps=60), tmp_path / "split", progress=False)
    resumed = train(tiny(steps=120), tmp_path / "split", resume=True, progress=False)
    a, b = weights(straight.final_checkpoint), weights(resumed.final_checkpoint)
    assert all(torch.equal(a[k], b[k]) for k in a)
    for key in ("delay", "throughput", "td_loss", "reward"):
        np.testing.assert_array_equal([h[key] for h in straight.history], [h[key] for h in resumed.history])
    # TensorBoard too: the evaluation the state was saved after is kept, nothing twice
    assert tensorboard_scalars(tmp_path / "split") == tensorboard_scalars(tmp_path / "straight")
    assert [s for s, _ in tensorboard_scalars(tmp_path / "split")] == [120, 240]


def test_resume_refuses_another_config(tmp_path):
    train(tiny(steps=60), tmp_path / "r", progress=False)
    with pytest.raises(CheckpointError, match="different config"):
        train(tiny(steps=120, lr=0.5), tmp_path / "r", resume=True, progress=False)


def test_same_seed_same_weights(tmp_path):
    a = train(tiny(steps=60), tmp_path / "a", progress=False)
    b = train(tiny(steps=60), tmp_path / "b", progress=False)
    wa, wb = weights(a.final_checkpoint), weights(b.final_checkpoint)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_mix_of_generated_graphs_trains_and_resumes(tmp_path):
    cfg = tiny(topology="mix:8-14", steps=60, topology_every=30, max_degree=6)
    train(cfg, tmp_path / "mix", progress=False)
    r = train(tiny(topology="mix:8-14", steps=90, topology_every=30, max_degree=6), tmp_path / "mix", resume=True,
              progress=False)
    _, spec, sidecar = load_checkpoint(r.final_checkpoint)
    assert spec.max_degree == 6 and spec.router_ids == 0 and sidecar["eval_topology"] == "dgn20"


def test_zoo_pool_trains_only_on_networks_apart_from_the_held_out_and_validation_sets(tmp_path, zoo):
    from dgn_routing.core.topology import TopologyError
    from dgn_routing.core.zoo_split import operator, split
    from dgn_routing.learn.dqn import ZooPool, make_pool

    _, held, validation = split(zoo)
    kept = {operator(c["name"]) for c in held + validation}
    pool = make_pool(f"zoo:20-30:{zoo}", 8, seed=1)
    assert isinstance(pool, ZooPool) and len(pool.networks) >= 5
    drawn = [pool.draw() for _ in range(200)]
    assert {t.name for t in drawn} == {t.name for t in pool.networks}  # every one is drawn, nothing else
    assert all(20 <= t.n_routers <= 30 and t.max_degree <= 8 for t in drawn)
    assert not any(operator(t.name) in kept for t in drawn)
    same = make_pool(f"zoo:20-30:{zoo}", 8, seed=1)
    assert [same.draw().name for _ in range(200)] == [t.name for t in drawn]  # seeded
    r = train(tiny(topology=f"zoo:20-30:{zoo}", steps=60, topology_every=30, max_degree=8, encoder="slots",
                   slot_head=True), tmp_path / "zoo", progress=False)
    _, spec, sidecar = load_checkpoint(r.final_checkpoint)
    assert spec.max_degree == 8 and spec.any_degree and sidecar["eval_topology"] == "dgn20"
    for bad, why in ((f"zoo:30-20:{zoo}", "4 <= LO <= HI"), ("zoo:20-30", "expected zoo:LO-HI:DIR"),
                     (f"zoo:20-30:{tmp_path}/none", "not a folder"), (f"zoo:4-5:{zoo}", "no trainable network")):
        with pytest.raises(TopologyError, match=why):
            make_pool(bad, 8, seed=1)


def test_attention_kl_is_zero_for_equal_and_positive_otherwise():
    p = torch.softmax(torch.randn(2, 3, 4, 5), dim=-1)
    assert attention_kl(p, p).abs() < 1e-6
    q = torch.softmax(torch.randn(2, 3, 4, 5), dim=-1)
    assert attention_kl(q, p) > 0
    # masked slots (probability 0 in both) add nothing
    p0 = torch.cat([p, torch.zeros(2, 3, 4, 1)], dim=-1)
    q0 = torch.cat([q, torch.zeros(2, 3, 4, 1)], dim=-1)
    assert torch.allclose(attention_kl(q0, p0), attention_kl(q, p), atol=1e-6)


def test_cli_train_then_simulate(tmp_path):
    from conftest import run_cli

    out = tmp_path / "cli"
    proc = run_cli("train", "--algo", "dgn", "--packets", "10", "--steps", "40", "--envs", "1", "--out", str(out),
                   "--eval-every", "40", "--eval-steps", "40", "--learning-starts", "10", "--minibatch", "2",
                   "--buffer-size", "200", "--quiet")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["checkpoint"].endswith("final.safetensors")
    proc = run_cli("simulate", "--policy", f"dgn:{out / 'final'}", "--packets", "10", "--steps", "50", "--json")
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("train", "--algo", "ppo", "--out", str(out))
    assert proc.returncode == 2 and "is not a training algorithm" in proc.stderr


def test_guide_actions_are_shortest_path_with_wait():
    from dgn_routing.core.observation import ObsSpec, observe
    from dgn_routing.core.sim import BatchedRoutingSim, Scenario
    from dgn_routing.core.topology import load_topology
    from dgn_routing.learn.dqn import guide_actions

    topo = load_topology("waxman:n=30,alpha=0.4,beta=0.4,seed=0")
    sim = BatchedRoutingSim(topo, Scenario(60), batch=3, seed=1)
    spec = ObsSpec(max_degree=topo.max_degree + 1)
    for _ in range(30):
        sim.step(topo.next_action[sim.node, sim.target])
    o = observe(sim, spec)
    expected = topo.next_action[sim.node, sim.target]
    lk = topo.link_of[sim.node, np.maximum(expected - 1, 0)]  # the link it would take, as the simulator has it
    load = np.take_along_axis(sim.load, np.maximum(lk, 0), -1)
    expected = np.where(load + sim.size > 1.0, 0, expected)
    got = guide_actions(o.features, spec)
    assert np.array_equal(got, expected)
    assert (got == 0).any() and (got > 0).any()


def test_router_ids_train_a_topology_tied_model_that_routes(tmp_path):
    from dgn_routing.core.rollout import run_policy
    from dgn_routing.core.sim import Scenario
    from dgn_routing.core.topology import load_topology
    from dgn_routing.learn.registry import make_policy

    r = train(tiny(router_ids=True, steps=60), tmp_path / "ids", progress=False)
    _, spec, _ = load_checkpoint(r.final_checkpoint)
    assert spec.router_ids == 20 and spec.n_features == 24 + 2 * 20  # one-hot current and target router
    topo = load_topology("dgn20")
    pol = make_policy(f"dgn:{r.final_checkpoint}", topo)  # (60 steps: it runs, it has not learned much)
    acc = run_policy(topo, Scenario(packets=10), pol, 200, 20, 1, 5, spec=pol.spec).accounting
    assert acc["injected"] == acc["delivered"] + acc["dropped"] + acc["in_flight"] and acc["delivered"] > 0
    with pytest.raises(ValueError, match="router_ids .* need one fixed topology"):
        train(tiny(router_ids=True, topology="mix:8-14", max_degree=6), tmp_path / "mix", progress=False)


@pytest.mark.parametrize("algo", ["dqn", "evo-shared"])
def test_the_original_information_trains_a_model_that_observes_it(tmp_path, algo):
    from dgn_routing.core.rollout import run_policy
    from dgn_routing.core.sim import Scenario
    from dgn_routing.core.topology import load_topology
    from dgn_routing.learn.registry import make_policy

    if algo == "dqn":
        final = train(tiny(observation="original", steps=60), tmp_path / "orig", progress=False).final_checkpoint
    else:
        from dgn_routing.learn.evolution import EvoConfig, train_population
        evo = EvoConfig(algo=algo, population=2, interval=1, episode_steps=30, workers=1,
                        dqn=tiny(observation="original", steps=60))
        final = train_population(evo, tmp_path / "evo", progress=False).final_checkpoint
    _, spec, _ = load_checkpoint(final)
    assert spec.info == "original" and spec.router_ids == 20
    assert spec.n_features == 24 + 2 * 20 + 3 * 20  # ids, a far router per slot
    topo = load_topology("dgn20")
    pol = make_policy(f"dgn:{final}", topo)
    acc = run_policy(topo, Scenario(packets=10), pol, 200, 20, 1, 5, spec=pol.spec).accounting
    assert acc["injected"] == acc["delivered"] + acc["dropped"] + acc["in_flight"]
    if algo == "dqn":  # (60 steps of evolution have not learned to move yet)
        assert acc["delivered"] > 0
    with pytest.raises(ValueError, match="--observation 'oracle': choose one of shortest, original"):
        train(tiny(observation="oracle"), tmp_path / "bad", progress=False)
