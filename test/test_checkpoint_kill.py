"""A process killed while it writes checkpoints never leaves a corrupt or half one to
resume from: each kill (SIGKILL at seeded random moments) is followed by a resume that
loads a whole, validated checkpoint of the last finished generation or the one after."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
from conftest import REPO

from dgn_routing.learn.checkpoint import load_checkpoint, resume_generation, tensors_from_bytes

WRITER = """
import sys
from pathlib import Path
import torch
from dgn_routing.learn.checkpoint import resume_generation, save_generation
from dgn_routing.learn.policy import load_policy
from dgn_routing.core.topology import load_topology

out = Path(sys.argv[1])
base = load_policy("dgn20", load_topology("dgn20"))
resumed = resume_generation(out)
gen = int(resumed[3]["generation"]) if resumed else 0
print("start", gen, flush=True)
model = base.model
while True:
    gen += 1
    with torch.no_grad():  # a different model each generation, as training makes
        for p in model.parameters():
            p.add_(0.001)
    save_generation(out, gen, model, base.spec, {"algo": "test"})
    print("saved", gen, flush=True)
"""


def test_sigkill_during_checkpoint_writes_always_leaves_a_whole_checkpoint(tmp_path):
    out = tmp_path / "trainer"
    rng = np.random.default_rng(11)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    finished, resumed_from = 0, []
    for _ in range(8):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(out)], stdout=subprocess.PIPE, text=True, env=env)
        start = proc.stdout.readline().split()
        assert start[0] == "start" and int(start[1]) >= finished
        resumed_from.append(int(start[1]))
        saved = proc.stdout.readline().split()  # at least one save per life, then a random moment
        time.sleep(float(rng.uniform(0.0, 0.3)))
        proc.send_signal(signal.SIGKILL)
        rest, _ = proc.communicate()
        # Only whole lines count: the kill can land inside a print, leaving "saved" or
        # "saved 1" of "saved 12" in the pipe without its newline.
        whole = rest.split("\n")[:-1]
        lines = [saved, *(line.split() for line in whole)]
        finished = max(int(x[1]) for x in lines if len(x) == 2 and x[0] == "saved")
        path, model, spec, sidecar = resume_generation(out)  # validated: hash, shapes, finite
        assert finished <= int(sidecar["generation"]) <= finished + 1
        load_checkpoint(path)
        for f in out.iterdir():  # every final name holds a whole file: never a truncated write
            if f.suffix == ".json":
                json.loads(f.read_text())
            elif f.suffix == ".safetensors":
                tensors_from_bytes(f.read_bytes())
    assert resumed_from == sorted(resumed_from) and resumed_from[-1] > 8  # each life went on from the last
    assert not list(out.glob(".*.tmp"))  # killed writes' temporary files are cleared on resume
