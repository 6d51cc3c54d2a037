"""A process killed while it writes checkpoints never leaves a corrupt or half one to
resume from: each kill (SIGKILL at seeded random moments) is followed by a resume that
loads a whole, validated checkpoint of the last finished generation or the one after."""

import json
import multiprocessing
import os
import signal
import time

import numpy as np

from dgn_routing.learn.checkpoint import load_checkpoint, resume_generation, tensors_from_bytes


def writer(out, conn) -> None:
    """One life of a trainer: resume, then write generation after generation until killed,
    saying ``start N`` and ``saved N`` on ``conn`` (each message one atomic pipe write)."""
    import torch

    from dgn_routing.core.topology import load_topology
    from dgn_routing.learn.checkpoint import save_generation
    from dgn_routing.learn.policy import load_policy

    base = load_policy("dgn20", load_topology("dgn20"))
    resumed = resume_generation(out)
    gen = int(resumed[3]["generation"]) if resumed else 0
    conn.send(("start", gen))
    model = base.model
    while True:
        gen += 1
        with torch.no_grad():  # a different model each generation, as training makes
            for p in model.parameters():
                p.add_(0.001)
        save_generation(out, gen, model, base.spec, {"algo": "test"})
        conn.send(("saved", gen))


def test_sigkill_during_checkpoint_writes_always_leaves_a_whole_checkpoint(tmp_path):
    out = tmp_path / "trainer"
    rng = np.random.default_rng(11)
    # each life a process of its own, forked from a server that has imported torch once (a
    # fresh interpreter a life cost seconds of imports); SIGKILL ends it as it would any process
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["torch", "dgn_routing.learn.checkpoint", "dgn_routing.learn.policy"])
    finished, resumed_from = 0, []
    for _ in range(8):
        recv, send = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=writer, args=(out, send))
        proc.start()
        send.close()
        start = recv.recv()
        assert start[0] == "start" and start[1] >= finished
        resumed_from.append(start[1])
        saved = recv.recv()  # at least one save per life, then a random moment
        time.sleep(float(rng.uniform(0.0, 0.3)))
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
        lines = [saved]
        try:
            while True:
                lines.append(recv.recv())
        except EOFError:
            pass
        finished = max(n for what, n in lines if what == "saved")
        path, model, spec, sidecar = resume_generation(out)  # validated: hash, shapes, finite
        assert finished <= int(sidecar["generation"]) <= finished + 1
        load_checkpoint(path)
        for f in out.iterdir():  # every final name holds a whole file: never a truncated write
            if f.suffix == ".json":
                json.loads(f.read_text())
            elif f.suffix == ".safetensors":
                tensors_from_bytes(f.read_bytes())
    # each life saved at least once, so each went on past the last one's start (a count of
    # saves beyond that depends on how fast the machine is, and asserting it failed under load)
    assert all(later > earlier for earlier, later in zip(resumed_from, resumed_from[1:])), resumed_from
    assert not list(out.glob(".*.tmp"))  # killed writes' temporary files are cleared on resume
