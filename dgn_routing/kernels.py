"""The compiled engine: the simulator's step and the observer's per-step part as Numba
kernels, one loop over packets in index order per network, as the original's.

:mod:`dgn_routing.sim` and :mod:`dgn_routing.observation` stay the readable statement of
the rules (the NumPy engine); these kernels follow them line by line, and the tests check
that both engines (and the reference loop) give equal arrays every step. Where a float
sum's order matters the kernels add in the NumPy engine's order: a link's load changes by
the sum of the step's accepted events in index order (``np.bincount``'s order), and a
claim is checked against the load as it stands at its turn. The generator draws
(injection) and the float reductions over a whole row (``mean``, ``sum``) stay in NumPy,
so random streams and statistics are the NumPy engine's exactly.

Numba compiles each kernel on first use (a few seconds) and caches the machine code next
to this file, so later processes load it in well under a second.
"""

from __future__ import annotations

import os
import sys

import numpy as np

__all__ = ["ENGINES", "ENGINE_VARIABLE", "compiled_unavailable", "observe_core", "random_allowed", "resolve_engine",
           "step_core", "warm"]

ENGINES = ("compiled", "numpy")
ENGINE_VARIABLE = "DGN_ROUTING_ENGINE"

numba = None  # imported on first need: every process imports this module, few simulate
_IMPORT_ERROR: str | None = None
_tried = False
_warned: set[str] = set()


def _load():
    """Numba, imported once (None where it cannot be)."""
    global numba, _IMPORT_ERROR, _tried
    if not _tried:
        _tried = True
        try:
            import numba as nb

            numba = nb
        except Exception as exc:  # noqa: BLE001 - any failure to import means "not available", said once
            _IMPORT_ERROR = f"{type(exc).__name__}: {exc}"
    return numba


def compiled_unavailable() -> str | None:
    """Why the compiled engine cannot run here (None: it can)."""
    return None if _load() is not None else f"numba could not be imported ({_IMPORT_ERROR})"


def resolve_engine(engine: str | None) -> str:
    """The engine a simulator runs on: ``engine``; None: ``$DGN_ROUTING_ENGINE`` (set by the
    CLI's ``--engine``, so child processes follow it), else the compiled one where it runs.
    Falling back says so on stderr, once per reason, naming the fallback."""
    if engine is None:
        engine = os.environ.get(ENGINE_VARIABLE) or "compiled"
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if engine == "compiled":
        why = compiled_unavailable()
        if why is not None:
            if why not in _warned:
                _warned.add(why)
                print(f"dgn_routing: the compiled engine cannot run: {why}; using the numpy engine",
                      file=sys.stderr)
            return "numpy"
    return engine


class _Kernel:
    """A kernel compiled on its first call (and cached on disk by Numba)."""

    def __init__(self, fn) -> None:
        self.fn, self.compiled = fn, None

    def __call__(self, *args):
        if self.compiled is None:
            nb = _load()
            self.compiled = self.fn if nb is None else nb.njit(cache=True, nogil=True)(self.fn)
        return self.compiled(*args)


# ---------------------------------------------------------------------------- step

def _step_core(t, ring, actions, node, target, size, born, remaining, link, hops, load, count, ghost_load,
               ghost_count, vacant, lost_release, lost_link, link_of, nbr_of, degree, usable, lengths, max_degree,
               true_arrival, ttl, capacity, enforce, reward_delivered, reward_blocked,
               rewards, delivered, dropped, blocked, delays, attempts, counts, error):
    """One step of every network, in place (see :meth:`BatchedRoutingSim.step`). Returns
    nothing; ``counts`` (B, 5) gets each network's delivered, dropped, lost (vacant),
    delay sum and blocked; ``error`` gets (kind, network, packet, action) of the first action a policy
    should not have sent (kind 1: beyond the degree, 2: on a link that is down), checked
    before anything changes."""
    b_n, p_n = node.shape
    n_links = load.shape[1]
    faulty = usable.size > 0
    # actions first, as the NumPy engine raises before it settles anything
    first_bad = -1
    first_down = -1
    for b in range(b_n):
        for i in range(p_n):
            a = actions[b, i]
            if a > 0 and remaining[b, i] == 0 and not vacant[b, i] and node[b, i] != target[b, i]:
                here = node[b, i]
                if a - 1 >= degree[here]:
                    if first_bad < 0:
                        first_bad = b * p_n + i
                elif faulty and not usable[here * max_degree + a - 1]:
                    if first_down < 0:
                        first_down = b * p_n + i
    if first_bad >= 0 or first_down >= 0:
        k = first_bad if first_bad >= 0 else first_down
        error[0] = 1 if first_bad >= 0 else 2
        error[1] = k // p_n
        error[2] = k % p_n
        error[3] = actions[k // p_n, k % p_n]
        return
    slot = t % ring
    current = np.empty(n_links, np.float64)
    change = np.empty(n_links, np.float64)
    claim_link = np.empty(p_n, np.int64)
    for b in range(b_n):
        # ghosts (credited or dropped packets still on a link) leave at the step's start
        for lk in range(n_links):
            load[b, lk] -= ghost_load[slot, b, lk]
            count[b, lk] -= ghost_count[slot, b, lk]
            ghost_load[slot, b, lk] = 0.0
            ghost_count[slot, b, lk] = 0
            current[lk] = load[b, lk]
            change[lk] = 0.0
        n_claims = 0
        # 1. transit and 2. decisions, then every link event in index order
        for i in range(p_n):
            rewards[b, i] = 0.0
            delays[b, i] = 0
            blocked[b, i] = False
            dropped[b, i] = False
            claim_link[i] = -1
            moving = remaining[b, i] > 0
            if moving:
                remaining[b, i] -= 1
            arrived = moving and remaining[b, i] == 0
            at_target = remaining[b, i] == 0 and node[b, i] == target[b, i] and not vacant[b, i]
            done = at_target and (true_arrival or not arrived)
            delivered[b, i] = done
            if arrived:  # releases its link at its turn: only later packets see the room
                lk = link[b, i]
                current[lk] -= size[b, i]
                change[lk] -= size[b, i]
                count[b, lk] -= 1
                link[b, i] = -1
            elif not moving and not done and not vacant[b, i] and actions[b, i] > 0:
                n_claims += 1
                lk = link_of[node[b, i] * max_degree + actions[b, i] - 1]
                if not enforce or current[lk] + size[b, i] <= capacity:
                    current[lk] += size[b, i]
                    change[lk] += size[b, i]
                    count[b, lk] += 1
                    claim_link[i] = lk
                else:
                    blocked[b, i] = True
        for lk in range(n_links):
            load[b, lk] += change[lk]
            if count[b, lk] == 0:
                load[b, lk] = 0.0  # no float residue on an empty link
        attempts[b] += n_claims
        for i in range(p_n):
            lk = claim_link[i]
            if lk >= 0:  # admitted: enters its link
                node[b, i] = nbr_of[node[b, i] * max_degree + actions[b, i] - 1]
                remaining[b, i] = lengths[lk]
                link[b, i] = lk
                hops[b, i] += 1
                if not true_arrival and node[b, i] == target[b, i]:
                    delivered[b, i] = True
            if blocked[b, i]:
                rewards[b, i] = reward_blocked
            if delivered[b, i]:
                rewards[b, i] = reward_delivered
                delays[b, i] = t - born[b, i]
            elif ttl > 0 and not vacant[b, i] and t - born[b, i] >= ttl:
                dropped[b, i] = True
        # 4. a finished packet still on a link leaves its load there until its transit
        # would have ended (a lost one: as the fault recorded it)
        for c in range(5):
            counts[b, c] = 0
        for i in range(p_n):
            counts[b, 0] += delivered[b, i]
            counts[b, 1] += dropped[b, i]
            counts[b, 2] += vacant[b, i]
            counts[b, 3] += delays[b, i]
            counts[b, 4] += blocked[b, i]
            ends = delivered[b, i] or dropped[b, i]
            if ends and remaining[b, i] > 0:
                rel = (t + remaining[b, i]) % ring
                ghost_load[rel, b, link[b, i]] += size[b, i]
                ghost_count[rel, b, link[b, i]] += 1
            elif vacant[b, i] and lost_release[b, i] > 0:
                rel = lost_release[b, i] % ring
                ghost_load[rel, b, lost_link[b, i]] += size[b, i]
                ghost_count[rel, b, lost_link[b, i]] += 1
            if ends or vacant[b, i]:
                remaining[b, i] = 0


step_core = _Kernel(_step_core)


# ---------------------------------------------------------------------------- observation

# the index of a power of two 2**i: ((2**i * _DEBRUIJN) >> 58) is distinct for every i < 64
_DEBRUIJN = np.uint64(0x03F79D71B4CB0A89)
_DEBRUIJN_INDEX = np.zeros(64, np.int64)
for _i in range(64):
    _DEBRUIJN_INDEX[((1 << _i) * 0x03F79D71B4CB0A89 % 2**64) >> 58] = _i

def _observe_core(t1_ghost, node, target, size, remaining, link, load, vacant, static_flat, link_of_obs, allowed,
                  next_action, degree_of, closed_nbhd, n_routers, dt, inv_length_scale, inv_capacity, k_nbrs,
                  feats, nb, nb_mask, action_mask, slot_load_out, degree_out, next_hop):
    """The per-step part of :class:`~dgn_routing.observation.Observer`, in place."""
    b_n, p_n = node.shape
    n_links = load.shape[1]
    n_feat = static_flat.shape[1]
    n_act = allowed.shape[1]
    width = closed_nbhd.shape[1]
    releasing = np.empty(n_links + 1, np.float64)
    n_words = (p_n + 63) // 64
    bucket = np.empty((n_routers, n_words), np.uint64)
    near = np.empty((n_routers, n_words), np.uint64)
    one = np.uint64(1)
    zero = np.uint64(0)
    for b in range(b_n):
        # load leaving each link in the coming step: packets one step from the end (in
        # index order), then ghosts
        for lk in range(n_links + 1):
            releasing[lk] = 0.0
        for i in range(p_n):
            if remaining[b, i] == 1:
                releasing[link[b, i]] += size[b, i]
        for lk in range(n_links):
            releasing[lk] += t1_ghost[b, lk]
        for i in range(p_n):
            here = node[b, i]
            row = here * n_routers + target[b, i]
            for f in range(n_feat):
                feats[b, i, f] = static_flat[row, f]
            feats[b, i, 0] = 1.0 if remaining[b, i] > 0 else 0.0
            feats[b, i, 1] = remaining[b, i] * inv_length_scale
            feats[b, i, 2] = size[b, i]
            feats[b, i, 5] = i / p_n
            for k in range(slot_load_out.shape[2]):
                slot_load_out[b, i, k] = 0.0
            for k in range(dt):
                lk = link_of_obs[here, k]
                ld = load[b, lk] if lk < n_links else 0.0
                slot_load_out[b, i, k] = ld
                feats[b, i, 6 + 6 * k + 1] = ld * inv_capacity
                feats[b, i, 6 + 6 * k + 5] = releasing[lk] * inv_capacity
            for a in range(n_act):
                action_mask[b, i, a] = allowed[here, a]
            degree_out[b, i] = degree_of[here]
            next_hop[b, i] = next_action[row]
        if k_nbrs == 0:
            continue
        # neighbourhoods as bit sets of packet indices, 64 to a word: each router's packets,
        # then the OR over its closed neighbourhood; a packet takes the k lowest set bits
        # of its router's set without its own
        for r in range(n_routers):
            for w in range(n_words):
                bucket[r, w] = 0
        for i in range(p_n):
            if not vacant[b, i]:
                bucket[node[b, i], i >> 6] |= one << np.uint64(i & 63)
        for r in range(n_routers):
            for w in range(n_words):
                acc = zero
                for j in range(width):
                    q = closed_nbhd[r, j]
                    if q >= 0:
                        acc |= bucket[q, w]
                near[r, w] = acc
        for i in range(p_n):
            filled = 0
            if not vacant[b, i]:
                r = node[b, i]
                for w in range(n_words):
                    m = near[r, w]
                    if w == i >> 6:
                        m &= ~(one << np.uint64(i & 63))
                    while m != zero and filled < k_nbrs:
                        low = m & (~m + one)
                        nb[b, i, filled] = w * 64 + _DEBRUIJN_INDEX[(low * _DEBRUIJN) >> np.uint64(58)]
                        nb_mask[b, i, filled] = True
                        filled += 1
                        m ^= low
                    if filled == k_nbrs:
                        break
            for c in range(filled, k_nbrs):
                nb[b, i, c] = 0
                nb_mask[b, i, c] = False


observe_core = _Kernel(_observe_core)


# ---------------------------------------------------------------------------- policies

def _random_allowed(u, allowed, out):
    """The pick-th allowed action, pick = floor(u * number allowed): RandomPolicy's rule."""
    b_n, p_n, n_act = allowed.shape
    for b in range(b_n):
        for i in range(p_n):
            n = 0
            for a in range(n_act):
                n += allowed[b, i, a]
            pick = np.int64(u[b, i] * n)
            chosen = 0
            for a in range(n_act):
                if allowed[b, i, a]:
                    if pick == 0:
                        chosen = a
                        break
                    pick -= 1
            out[b, i] = chosen


random_allowed = _Kernel(_random_allowed)


def warm() -> float:
    """Compile (or load from the cache) every kernel with the types the simulator passes:
    a few steps of a small faulty run. Returns the seconds it took."""
    import time

    from .observation import observe
    from .policies import RandomPolicy
    from .sim import BatchedRoutingSim, Scenario
    from .topology import dgn20

    start = time.perf_counter()
    sim = BatchedRoutingSim(dgn20(), Scenario(8, ttl=5), batch=2, seed=0, faults={3: ((), {1})}, engine="compiled")
    rng = np.random.default_rng(0)
    for _ in range(6):
        sim.step(RandomPolicy().act(observe(sim), rng))
    return time.perf_counter() - start
