import csv
import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from dgn_routing.cli import main
from dgn_routing.core.rollout import run_policy
from dgn_routing.core.sim import Scenario
from dgn_routing.core.topology import load_topology
from dgn_routing.learn.checkpoint import load_checkpoint
from dgn_routing.learn.evolution import EvoConfig, build_population, select, train_population
from dgn_routing.learn.hparams import config_from
from dgn_routing.learn.registry import make_policy
from test_training import tensorboard_scalars


def small(algo, steps=300, **kw):
    dqn = config_from(packets=20, steps=steps, envs=2, hidden=32, heads=4, minibatch=8, buffer_size=4000,
                      learning_starts=50, eval_every=steps, eval_steps=300, eval_envs=2, threads=1)
    return EvoConfig(algo=algo, population=2, interval=1, episode_steps=50, workers=1, dqn=dqn, **kw)


# --- the evolutionary step ------------------------------------------------------------

def test_selection_follows_the_formula():
    rewards = [10.0, 4.0, 7.0, -2.0]
    g = select(rewards, eta=0.8, rng=np.random.default_rng(0))
    rn = np.array(rewards) / 12.0
    expected = 1 - np.exp(0.8 * (rn - rn[0]))
    expected[0] = 0.0
    assert g.best == 0
    np.testing.assert_allclose(g.probabilities, expected)
    np.testing.assert_allclose(g.normalised, rn)
    assert [row[0] for row in g.copies] == [d[0] < p for d, p in zip(g.draws, expected)]


def test_the_best_member_never_changes_even_with_huge_eta():
    for seed in range(20):
        rewards = np.random.default_rng(seed).normal(size=5)
        g = select(rewards, eta=1e6, rng=np.random.default_rng(seed), parts=3)
        assert g.probabilities[g.best] == 0.0 and not any(g.copies[g.best])
        others = [i for i in range(5) if i != g.best]
        assert all(all(g.copies[i]) for i in others)  # with eta huge every worse member is replaced


def test_large_eta_replaces_a_much_worse_member_small_eta_rarely():
    rewards = [100.0, 0.0]
    assert select(rewards, eta=50.0, rng=np.random.default_rng(1)).copies[1] == [True]
    hits = sum(select(rewards, eta=0.01, rng=np.random.default_rng(s)).copies[1][0] for s in range(200))
    assert hits < 10  # p = 1 - exp(-0.01) ~ 1%


def test_all_rewards_equal_nobody_is_replaced():
    g = select([3.0, 3.0, 3.0], eta=100.0, rng=np.random.default_rng(0))
    assert g.probabilities == [0.0, 0.0, 0.0] and not any(any(r) for r in g.copies)


def test_selection_rejects_bad_rewards():
    with pytest.raises(ValueError, match="finite"):
        select([1.0, math.nan], 1.0, np.random.default_rng(0))
    with pytest.raises(ValueError):
        EvoConfig(algo="evo-bogus")
    with pytest.raises(ValueError, match="at least 2"):
        EvoConfig(population=1)


# --- buffers and copies ---------------------------------------------------------------

def test_a_shared_buffer_is_one_object_independent_ones_are_not():
    shared, _, _, _ = build_population(small("evo-shared"))
    assert shared[0].replay is shared[1].replay
    indep, _, _, _ = build_population(small("evo-independent"))
    assert indep[0].replay is not indep[1].replay
    # every member writes to the shared one: two members' steps land in one buffer
    for mb in shared:
        mb.act(0)
        mb.store()
    assert shared[0].replay.size == 2 * 2  # two members x two networks each


def _flat(module):
    return torch.cat([p.detach().flatten() for p in module.parameters()])


def test_mutation_copies_submodules_independently_with_target_and_adam_state():
    members, _, _, _ = build_population(small("evo-mutation"))
    a, b = members
    for mb in members:  # give both members Adam state
        for s in range(60):
            mb.act(s)
            mb.store()
            mb.update(s)
    assert not torch.equal(_flat(a.model.encoder), _flat(b.model.encoder))
    a.take_from(b, ["encoder", "q_head"])
    parts_a, parts_b = a.model.submodules(), b.model.submodules()
    assert torch.equal(_flat(parts_a["encoder"]), _flat(parts_b["encoder"]))
    assert torch.equal(_flat(parts_a["q_head"]), _flat(parts_b["q_head"]))
    assert not torch.equal(_flat(parts_a["relations.0"]), _flat(parts_b["relations.0"]))
    assert torch.equal(_flat(a.learner.target.encoder), _flat(b.learner.target.encoder))
    assert not torch.equal(_flat(a.learner.target.relations[0]), _flat(b.learner.target.relations[0]))
    pa, pb = next(a.model.encoder.parameters()), next(b.model.encoder.parameters())
    assert torch.equal(a.learner.opt.state[pa]["exp_avg"], b.learner.opt.state[pb]["exp_avg"])
    assert a.learner.opt.state[pa]["exp_avg"] is not b.learner.opt.state[pb]["exp_avg"]  # a copy, not an alias
    ra, rb = next(a.model.relations[0].parameters()), next(b.model.relations[0].parameters())
    assert not torch.equal(a.learner.opt.state[ra]["exp_avg"], b.learner.opt.state[rb]["exp_avg"])


def test_generations_are_logged_with_who_copied_from_whom(tmp_path):
    result = train_population(small("evo-mutation", steps=150, eta=50.0), tmp_path / "run", progress=False)
    lines = [json.loads(x) for x in (tmp_path / "run" / "generations.jsonl").read_text().splitlines()]
    assert len(lines) == 3 == len(result.generations)
    for g in lines:
        assert {"rewards", "normalised", "best", "probabilities", "draws", "copies", "copied_from_best"} <= set(g)
        assert len(g["copies"][0]) == 4  # encoder, two relation layers, Q head: one draw each
        for i, parts in g["copied_from_best"].items():
            assert int(i) != g["best"] and parts


def test_threads_give_the_same_run_as_one_at_a_time(tmp_path):
    one = train_population(small("evo-shared", steps=80), tmp_path / "one", progress=False)
    two = train_population(replace_workers(small("evo-shared", steps=80), 2), tmp_path / "two", progress=False)
    assert one.generations == two.generations
    a, _, _ = load_checkpoint(one.final_checkpoint)
    b, _, _ = load_checkpoint(two.final_checkpoint)
    for (k, v), w in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(v, w), k


def replace_workers(evo, workers):
    from dataclasses import replace

    return replace(evo, workers=workers)


# --- each variant learns --------------------------------------------------------------

def _random_throughput(cfg):
    topo = load_topology("dgn20")
    return run_policy(topo, Scenario(cfg.dqn.packets), make_policy("random", topo), cfg.dqn.eval_steps,
                      cfg.dqn.eval_steps // 5, cfg.dqn.eval_envs, cfg.dqn.eval_seed).as_dict()["throughput"]


@pytest.mark.parametrize("algo,steps", [("evo-independent", 300), ("evo-mutation", 300), ("mapper-a2c", 1600)])
def test_a_short_run_of_each_variant_routes_better_than_random(tmp_path, algo, steps):
    cfg = small(algo, steps=steps)
    result = train_population(cfg, tmp_path / algo, progress=False)
    assert result.history[-1]["throughput"] > 1.5 * _random_throughput(cfg)


def test_train_cli_evo_shared_checkpoint_loads_as_dgn_policy(tmp_path, capsys):
    out = tmp_path / "evo"
    code = main(["train", "--algo", "evo-shared", "--population", "2", "--interval", "1", "--episode-steps", "50",
                 "--workers", "2", "--packets", "20", "--steps", "300", "--envs", "2", "--hidden", "32", "--heads", "4",
                 "--minibatch", "8", "--buffer-size", "4000", "--learning-starts", "50", "--eval-every", "300",
                 "--eval-steps", "300", "--eval-envs", "2", "--out", str(out), "--quiet"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["generations"] == 6
    capsys.readouterr()
    assert main(["simulate", "--policy", f"dgn:{out}/final", "--packets", "20", "--steps", "300", "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    cfg = small("evo-shared")
    assert metrics["throughput"] > 1.5 * _random_throughput(cfg)


def test_train_cli_refuses_evolution_flags_for_single_models(tmp_path, capsys):
    assert main(["train", "--algo", "dgn", "--population", "3", "--out", str(tmp_path)]) == 2
    assert "--population applies only to" in capsys.readouterr().err


# --- a driver killed and resumed ------------------------------------------------------

RESUMABLE = ["train", "--algo", "evo-independent", "--population", "2", "--interval", "1", "--episode-steps", "20",
             "--workers", "2", "--packets", "20", "--steps", "400", "--envs", "2", "--hidden", "32", "--heads", "4",
             "--minibatch", "8", "--buffer-size", "4000", "--learning-starts", "30", "--eval-every", "100",
             "--eval-steps", "100", "--eval-envs", "2", "--seed", "3", "--quiet"]


def test_a_driver_killed_mid_run_resumes_from_its_last_whole_generation(tmp_path, capsys):
    """SIGKILL the training process once it has logged a few generations; ``--resume``
    (state every 2 generations) goes on from the newest whole state: the generations log,
    the evaluations and the final weights are the uninterrupted run's."""
    assert main([*RESUMABLE, "--out", str(tmp_path / "straight")]) == 0
    run = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "dgn_routing.cli", *RESUMABLE, "--state-every", "2",
                             "--out", str(run)], stderr=subprocess.PIPE, text=True)
    gens = run / "generations.jsonl"
    while proc.poll() is None and not (gens.is_file() and len(gens.read_text().splitlines()) >= 5):
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL, proc.stderr.read()[-2000:]
    assert not (run / "final.safetensors").exists()  # it was killed mid-run
    whole = sorted(p.name for p in (run / "state").glob("g*") if (p / "driver.json").is_file())
    assert whole and int(whole[-1][1:]) % 2 == 0 and int(whole[-1][1:]) >= 4, whole
    capsys.readouterr()
    assert main([*RESUMABLE, "--state-every", "2", "--resume", "--out", str(run)]) == 0
    assert f"resumed {run} at generation {int(whole[-1][1:])}" in capsys.readouterr().err

    def rows(path):
        with (path / "log.csv").open() as f:
            return [{k: v for k, v in r.items() if k not in ("wall_s", "steps_per_s")} for r in csv.DictReader(f)]

    assert (run / "generations.jsonl").read_text() == (tmp_path / "straight" / "generations.jsonl").read_text()
    assert rows(run) == rows(tmp_path / "straight") and len(rows(run)) == 4
    assert tensorboard_scalars(run) == tensorboard_scalars(tmp_path / "straight")
    a, _, _ = load_checkpoint(tmp_path / "straight" / "final")
    b, _, _ = load_checkpoint(run / "final")
    for (k, v), w in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(v, w), k


def test_resume_refuses_a_missing_state_and_another_config(tmp_path, capsys):
    assert main([*RESUMABLE, "--resume", "--out", str(tmp_path / "none")]) == 2
    assert "nothing to resume: no whole generation's state under" in capsys.readouterr().err
    assert main([*RESUMABLE, "--steps", "20", "--out", str(tmp_path / "r")]) == 0
    capsys.readouterr()
    assert main([*RESUMABLE, "--population", "3", "--resume", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "with a different config: {'population': (2, 3)}" in err and len(err.strip().splitlines()) == 1, err
