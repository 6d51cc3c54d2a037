"""The fixed split of Topology Zoo networks for models that must run on any network.

Candidates are the Zoo networks whose largest component has 10 to 200 routers and a maximum
degree of 3 to 20, sorted by (max degree, routers, name). The held-out set is 24 of them,
evenly spaced along that order; it is only ever evaluated, never trained on or selected on.
The validation set is 12 of the rest, evenly spaced the same way, leaving out every
snapshot or layer of a held-out operator's network (Garr201103 when Garr201101 is held out): checkpoints of a
general model are chosen on it, so that a choice never looks at the held-out networks.
The rest, less every operator of either set, may be trained on (``training``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .topology import load_topology

HELD_OUT = 24
VALIDATION = 12
RULE = ("Zoo networks with 10-200 routers and max degree 3-20 (largest component), sorted by "
        f"(max degree, routers, name), {HELD_OUT} evenly spaced")
VALIDATION_RULE = ("of the candidates whose operator is not held out (no other snapshot or layer of a "
                   f"held-out network), in the same order, {VALIDATION} evenly spaced")


def candidates(zoo: Path) -> list[dict]:
    """Every Zoo network that the rule admits, each {name, path, routers, max_degree}, in order."""
    found = []
    for f in sorted(Path(zoo).glob("*.graphml")):
        t = load_topology(str(f), largest_component=True)
        if 10 <= t.n_routers <= 200 and 3 <= t.max_degree <= 20:
            found.append({"name": f.stem, "path": str(f), "routers": int(t.n_routers),
                          "max_degree": int(t.max_degree)})
    if not found:
        raise FileNotFoundError(f"{zoo}: no Topology Zoo network (*.graphml) of 10-200 routers and degree 3-20")
    found.sort(key=lambda c: (c["max_degree"], c["routers"], c["name"]))
    return found


def _evenly_spaced(items: list[dict], n: int) -> list[dict]:
    picks = sorted(set(np.linspace(0, len(items) - 1, n).round().astype(int)))
    return [items[i] for i in picks]


def split(zoo: Path) -> tuple[list[dict], list[dict], list[dict]]:
    """(candidates, held out, validation): the two sets never share a network."""
    every = candidates(zoo)
    held = _evenly_spaced(every, HELD_OUT)
    operators = {operator(c["name"]) for c in held}
    rest = [c for c in every if not any(same_operator(c["name"], op) for op in operators)]
    return every, held, _evenly_spaced(rest, VALIDATION)


def same_operator(name: str, op: str) -> bool:
    """Another snapshot or layer of ``op``'s network: Garr201103 or RoedunetFibre for Garr, Roedunet."""
    return operator(name) == op or re.match(re.escape(op) + "[A-Z]", name) is not None


def operator(name: str) -> str:
    """The network's operator: its name without the trailing digits of a dated snapshot."""
    return re.sub(r"\d+$", "", name)


def training(zoo: Path, lo: int, hi: int) -> list[dict]:
    """The candidates of ``lo``..``hi`` routers that may be trained on: no network, snapshot
    or layer of an operator in the held-out or the validation set."""
    every, held, validation = split(zoo)
    kept = {operator(c["name"]) for c in held + validation}
    return [c for c in every if lo <= c["routers"] <= hi and not any(same_operator(c["name"], op) for op in kept)]
