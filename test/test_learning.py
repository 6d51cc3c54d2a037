import json

import numpy as np
import pytest
import torch
from conftest import run_cli

from dgn_routing.core.files import CheckpointError, atomic_write_bytes
from dgn_routing.core.observation import ObsSpec, observe
from dgn_routing.core.sim import BatchedRoutingSim, Scenario
from dgn_routing.core.topology import dgn20, load_topology
from dgn_routing.learn.checkpoint import load_checkpoint, save_checkpoint
from dgn_routing.learn.dgn import MASKED_Q, ModelConfig, RoutingQNet
from dgn_routing.learn.replay import StepReplay


def batch_obs(topo_spec="waxman:n=30,alpha=0.4,beta=0.4,seed=0", packets=25, batch=3, seed=0, **spec_kw):
    topo = load_topology(topo_spec)
    sim = BatchedRoutingSim(topo, Scenario(packets), batch=batch, seed=seed)
    for _ in range(5):
        sim.step(topo.next_action[sim.node, sim.target])
    spec = ObsSpec.for_topology(topo, **spec_kw)
    o = observe(sim, spec)
    t = lambda a: torch.from_numpy(a)  # noqa: E731
    return spec, (t(o.features), t(o.neighbours), t(o.neighbour_mask), t(o.action_mask)), o


@pytest.mark.parametrize("kind", ["dgn", "dgn-m", "dqn", "commnet"])
def test_models_mask_actions_and_handle_variable_degree(kind):
    spec, inputs, o = batch_obs()
    torch.manual_seed(0)
    model = RoutingQNet(ModelConfig(kind=kind, n_features=spec.n_features, n_actions=spec.n_actions, hidden=32,
                                    heads=4))
    q, attn = model(*inputs)
    assert q.shape == (3, 25, spec.n_actions)
    assert (q[~inputs[3]] == MASKED_Q).all()
    greedy = q.argmax(-1).numpy()
    assert (greedy <= o.degree).all()
    if kind in ("dgn", "dgn-m"):
        assert len(attn) == 2
        a = attn[-1]  # (N, P, H, 1+K)
        assert torch.allclose(a.sum(-1), torch.ones_like(a.sum(-1)), atol=1e-5)
        full = torch.cat([torch.ones_like(inputs[2][..., :1]), inputs[2]], dim=-1)
        assert (a.permute(0, 1, 3, 2)[~full] == 0).all()  # masked neighbours get no weight
        if kind == "dgn-m":
            expected = full.float() / full.float().sum(-1, keepdim=True)
            assert torch.allclose(a[:, :, 0], expected, atol=1e-6)
    else:
        assert attn == []


@pytest.mark.parametrize("kind,slot_head,layers,encoder,relations", [
    ("dgn", False, 2, "flat", False), ("dgn", True, 2, "flat", False), ("dgn-m", False, 2, "flat", False),
    ("commnet", False, 2, "flat", False), ("dqn", False, 2, "flat", False), ("dgn", False, 3, "flat", False),
    ("dgn", True, 2, "slots", False), ("commnet", True, 2, "slots", False), ("dgn", False, 2, "flat", True),
    ("dgn", True, 2, "slots", True), ("dgn-m", True, 2, "slots", True)])
def test_numpy_inference_equals_the_full_forward_at_those_rows(kind, slot_head, layers, encoder, relations):
    # the policy nodes compute only their requests' own packets, in NumPy, from the weights
    # as a checkpoint holds them (no torch); it must give what the torch forward gives at those rows
    from dgn_routing.learn.inference import NumpyQNet
    from dgn_routing.learn.model_config import state_shapes

    spec, (f, nb, m, am), _ = batch_obs(packets=40, batch=1, neighbourhood="relevance" if relations else "index",
                                        relations=relations)
    torch.manual_seed(1)
    model = RoutingQNet(ModelConfig(kind=kind, n_features=spec.n_features, n_actions=spec.n_actions, hidden=32,
                                    heads=4, slot_head=slot_head, relation_layers=layers, allow_stay=False,
                                    encoder=encoder, relations=spec.neighbours if relations else 0))
    rows = torch.tensor([3, 0, 17, 39, 21])
    with torch.no_grad():
        full, _ = model(f, nb, m, am)
    weights = {k: v.numpy() for k, v in model.state_dict().items()}
    assert {k: v.shape for k, v in weights.items()} == state_shapes(model.config)  # what checkpoints are checked by
    net = NumpyQNet(model.config, weights)
    fast = net.q_rows(f[0].numpy(), nb[0].numpy(), m[0].numpy(), am[0].numpy(), rows.numpy())
    assert fast.dtype == np.float32 and fast.shape == (5, spec.n_actions)
    assert np.allclose(fast, full[0, rows].numpy(), atol=1e-5)
    top2 = np.sort(full[0, rows].numpy(), -1)[:, -2:]
    clear = top2[:, 1] - top2[:, 0] > 1e-4  # (two links alike in every column tie, in either order)
    assert (fast.argmax(-1) == full[0, rows].argmax(-1).numpy())[clear].all()


def test_relations_move_dgn_attention_and_are_not_read_as_features():
    spec, (f, nb, mask, am), _ = batch_obs(packets=30, batch=1, neighbourhood="relevance", relations=True)
    torch.manual_seed(2)
    config = ModelConfig(n_features=spec.n_features, n_actions=spec.n_actions, hidden=32, heads=4,
                         relations=spec.neighbours)
    model = RoutingQNet(config)
    assert model.encoder[0].in_features == spec.n_features - spec.neighbours  # codes are no feature
    codes = f[..., spec.relations_start:]
    assert (codes[mask] > 0).all() and (codes[~mask] == 0).all()
    q, attn = model(f, nb, mask, am)
    blank = f.clone()
    blank[..., spec.relations_start:] = 0  # every neighbour's relation taken away
    q0, attn0 = model(blank, nb, mask, am)
    assert not torch.allclose(attn[0], attn0[0]) and not torch.allclose(q, q0)
    with pytest.raises(ValueError, match="relations feed attention: model kind 'commnet' has none"):
        ModelConfig(kind="commnet", n_features=spec.n_features, n_actions=spec.n_actions, relations=3)


def test_dgn_is_equivariant_to_packet_order():
    spec, (f, nb, mask, am), _ = batch_obs(packets=12, batch=1)
    model = RoutingQNet(ModelConfig(n_features=spec.n_features, n_actions=spec.n_actions, hidden=32, heads=4))
    perm = torch.randperm(12, generator=torch.Generator().manual_seed(1))
    inv = torch.argsort(perm)
    q, _ = model(f, nb, mask, am)
    q2, _ = model(f[:, perm], inv[nb[:, perm]], mask[:, perm], am[:, perm])
    assert torch.allclose(q[:, perm], q2, atol=1e-5)


def test_neighbours_change_dgn_output_but_not_dqn():
    spec, (f, nb, mask, am), _ = batch_obs(packets=20, batch=1)
    for kind, should_change in (("dgn", True), ("dqn", False)):
        torch.manual_seed(0)
        m = RoutingQNet(ModelConfig(kind=kind, n_features=spec.n_features, n_actions=spec.n_actions, hidden=32,
                                    heads=4))
        q1, _ = m(f, nb, mask, am)
        f2 = f.clone()
        i = int(nb[0, 0][mask[0, 0]][0])  # packet 0's first neighbour
        f2[0, i] += 1.0
        q2, _ = m(f2, nb, mask, am)
        assert (not torch.allclose(q1[0, 0], q2[0, 0])) is should_change, kind


def test_replay_is_compact_and_links_next_steps():
    spec, _, _ = batch_obs()
    r = StepReplay(50, 25, spec.n_features, 3, spec.max_degree)
    assert r.nbytes == StepReplay.bytes_for(50, 25, spec.n_features, 3)
    # the README figure: 200000 records of 60 packets on dgn20 fit in 1 GiB
    assert StepReplay.bytes_for(200000, 60, ObsSpec.for_topology(dgn20()).n_features, 3) < 2**30
    topo = load_topology("waxman:n=30,alpha=0.4,beta=0.4,seed=0")
    sim = BatchedRoutingSim(topo, Scenario(25), batch=2, seed=0)
    prev = None
    stored = []
    for step in range(80):  # wraps the ring
        o = observe(sim, spec)
        a = topo.next_action[sim.node, sim.target]
        res = sim.step(a)
        idx = r.add(o.features, o.neighbours, o.neighbour_mask, a, res.rewards, res.done)
        if prev is not None:
            r.link(prev, idx)
        prev = idx
        stored.append((idx, o.features.astype(np.float16)))
    s = r.sample(40, np.random.default_rng(0))
    assert s.features.shape == (40, 25, spec.n_features) and s.next_features.shape == s.features.shape
    # next_index points at the same network's next step
    by_index = {}
    for idx, feats in stored[-25:]:
        for j, k in enumerate(idx):
            by_index[int(k)] = feats[j]
    valid = r.valid()
    for i in valid[:10]:
        nxt = int(r.next_index[i])
        assert np.array_equal(r.features[nxt], by_index[nxt])
    assert np.array_equal(s.action_mask[..., 0], np.ones_like(s.action_mask[..., 0]))
    assert len(valid) == 48  # 50 records, the newest 2 have no successor yet


def make_checkpoint(tmp_path, name="m"):
    topo = dgn20()
    spec = ObsSpec.for_topology(topo)
    model = RoutingQNet(ModelConfig(n_features=spec.n_features, n_actions=spec.n_actions, hidden=16, heads=2))
    path = save_checkpoint(tmp_path / name, model, spec, {"topology": "dgn20"})
    return model, spec, path


def test_checkpoint_roundtrip(tmp_path):
    model, spec, path = make_checkpoint(tmp_path)
    loaded, spec2, sidecar = load_checkpoint(path)
    assert spec2 == spec and sidecar["topology"] == "dgn20"
    _, inputs, _ = batch_obs("dgn20", packets=10, batch=1)
    assert torch.equal(model(*inputs)[0], loaded(*inputs)[0])


def test_bad_checkpoints_are_refused(tmp_path):
    model, spec, path = make_checkpoint(tmp_path)
    sidecar = path.with_suffix(".json")
    good = path.read_bytes()
    meta = json.loads(sidecar.read_text())

    # NaN weights (hash updated so the NaN check itself is what refuses it)
    import hashlib

    from safetensors.torch import save as st_save

    sd = {k: v.clone() for k, v in model.state_dict().items()}
    sd["q_head.bias"][0] = float("nan")
    data = st_save(sd)
    path.write_bytes(data)
    sidecar.write_text(json.dumps({**meta, "sha256": hashlib.sha256(data).hexdigest()}))
    with pytest.raises(CheckpointError, match="NaN"):
        load_checkpoint(path)
    # wrong shapes
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    sd["q_head.weight"] = torch.zeros(7, sd["q_head.weight"].shape[1])
    data = st_save(sd)
    path.write_bytes(data)
    sidecar.write_text(json.dumps({**meta, "sha256": hashlib.sha256(data).hexdigest()}))
    with pytest.raises(CheckpointError, match="shape"):
        load_checkpoint(path)
    # a pickle is not a safetensors file, and is never unpickled
    import pickle

    class Boom:
        def __reduce__(self):
            return (exec, ("import pathlib; pathlib.Path(%r).write_text('pwned')" % str(tmp_path / "pwned"),))

    data = pickle.dumps(Boom())
    path.write_bytes(data)
    sidecar.write_text(json.dumps({**meta, "sha256": hashlib.sha256(data).hexdigest()}))
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_checkpoint(path)
    assert not (tmp_path / "pwned").exists()
    # hash mismatch, other spec version, missing sidecar
    path.write_bytes(good)
    sidecar.write_text(json.dumps({**meta, "sha256": "0" * 64}))
    with pytest.raises(CheckpointError, match="does not match the hash"):
        load_checkpoint(path)
    sidecar.write_text(json.dumps({**meta, "obs_spec": {**meta["obs_spec"], "version": 99}}))
    with pytest.raises(CheckpointError, match="spec version 99"):
        load_checkpoint(path)
    sidecar.unlink()
    with pytest.raises(CheckpointError, match="sidecar .* is missing"):
        load_checkpoint(path)


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "w.bin"
    atomic_write_bytes(target, b"old")

    def fail(fd):
        raise OSError("disk full")

    monkeypatch.setattr("os.fsync", fail)
    with pytest.raises(OSError):
        atomic_write_bytes(target, b"new content")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["w.bin"]  # no temporary left behind


def test_simulate_with_a_checkpoint_and_bad_ones(tmp_path):
    _, _, path = make_checkpoint(tmp_path)
    proc = run_cli("simulate", "--policy", f"dgn:{path}", "--packets", "10", "--steps", "100", "--json")
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    assert r["policy"] == f"dgn:{path}" and r["injected"] == r["delivered"] + r["in_flight"] + r["dropped"]
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x80\x04not safetensors")
    (tmp_path / "junk.json").write_text(path.with_suffix(".json").read_text())
    for policy, fragment in ((f"dgn:{junk}", "junk.safetensors"), ("dgn:nosuch", "no shipped policy named 'nosuch'"),
                             (f"dgn:{tmp_path / 'absent'}", "not found")):
        proc = run_cli("simulate", "--policy", policy, "--steps", "10")
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        assert fragment in proc.stderr
    # a dgn20 checkpoint cannot observe a graph of larger degree
    proc = run_cli("simulate", "--policy", f"dgn:{path}", "--topology", "waxman:n=40,alpha=0.4,beta=0.4,seed=0",
                   "--steps", "10")
    assert proc.returncode == 2 and "does not fit" in proc.stderr


def test_a_slots_encoder_model_reads_any_degree_padding_and_link_order_change_nothing():
    # one model for routers of any degree: the same network observed with its own degree
    # (10 here), padded to 12 and to 24 slots gives the same Q for every real action, and
    # the router's links in another order give the same Q, permuted
    from dgn_routing.core.features import OWN_FEATURES, SLOT_FEATURES

    spec, (f, nb, m, am), _ = batch_obs(packets=20, batch=2)
    torch.manual_seed(2)
    model = RoutingQNet(ModelConfig(kind="dgn", n_features=spec.n_features, n_actions=spec.n_actions, hidden=32,
                                    heads=4, slot_head=True, encoder="slots"))
    d = spec.max_degree
    with torch.no_grad():
        q, _ = model(f, nb, m, am)
        for wide in (d + 2, 24):
            fw = torch.zeros(*f.shape[:-1], OWN_FEATURES + SLOT_FEATURES * wide)
            fw[..., : f.shape[-1]] = f
            aw = torch.zeros(*am.shape[:-1], 1 + wide, dtype=torch.bool)
            aw[..., : 1 + d] = am
            qw, _ = model(fw, nb, m, aw)
            assert torch.allclose(qw[..., : 1 + d], q, atol=1e-5)
        order = torch.randperm(d, generator=torch.Generator().manual_seed(3))
        blocks = f[..., OWN_FEATURES:].reshape(*f.shape[:-1], d, SLOT_FEATURES)[..., order, :]
        fp = torch.cat([f[..., :OWN_FEATURES], blocks.reshape(*f.shape[:-1], -1)], dim=-1)
        ap = torch.cat([am[..., :1], am[..., 1:][..., order]], dim=-1)
        qp, _ = model(fp, nb, m, ap)
    assert torch.allclose(qp[..., 1:], q[..., 1:][..., order], atol=1e-5) and torch.allclose(qp[..., 0], q[..., 0],
                                                                                             atol=1e-5)
    with pytest.raises(ValueError, match="slot_head"):
        ModelConfig(encoder="slots")


def test_an_any_degree_policy_saved_on_one_network_loads_on_another(tmp_path):
    # what the ROS trainer does: it saves (and broadcasts) the model with the spec of the
    # network it runs on, whose degree is not the training layout's
    from dgn_routing.learn.policy import load_policy

    wide = load_topology("waxman:n=30,alpha=0.4,beta=0.4,seed=0")
    policy = load_policy("general", wide)
    assert policy.spec.any_degree and policy.spec.max_degree == wide.max_degree > policy.model.config.n_actions - 1
    save_checkpoint(tmp_path / "g", policy.model, policy.spec, {"algo": "dgn"})
    model, spec, _ = load_checkpoint(tmp_path / "g")
    assert spec == policy.spec
    for a, b in zip(model.state_dict().values(), policy.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert load_policy(str(tmp_path / "g"), load_topology("dgn20")).spec.max_degree == load_topology("dgn20").max_degree


def test_slot_head_scores_identical_links_the_same():
    spec = ObsSpec(max_degree=4)
    torch.manual_seed(0)
    model = RoutingQNet(ModelConfig(n_features=spec.n_features, n_actions=spec.n_actions, hidden=16, heads=2,
                                    slot_head=True))
    f = torch.rand(1, 5, spec.n_features)
    from dgn_routing.core.features import OWN_FEATURES, SLOT_FEATURES

    a, b = OWN_FEATURES + SLOT_FEATURES, OWN_FEATURES + 2 * SLOT_FEATURES  # slots 1 and 2
    f[..., b : b + SLOT_FEATURES] = f[..., a : a + SLOT_FEATURES]
    nb = torch.zeros(1, 5, 3, dtype=torch.long)
    q, _ = model(f, nb, torch.zeros(1, 5, 3, dtype=torch.bool), torch.ones(1, 5, spec.n_actions, dtype=torch.bool))
    assert torch.allclose(q[..., 2], q[..., 3])
    assert not torch.allclose(q[..., 1], q[..., 2])
