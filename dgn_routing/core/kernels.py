"""The compiled engine: the simulator's step and the observer's per-step part as Numba
kernels, one loop over packets in index order per network, as the original's.

:mod:`dgn_routing.core.sim` and :mod:`dgn_routing.core.observation` stay the readable statement of
the rules (the NumPy engine); these kernels follow them line by line, and the tests check
that both engines (and the reference loop) give equal arrays every step. Where a float
sum's order matters the kernels add in the NumPy engine's order: a link's load changes by
the sum of the step's accepted events in index order (``np.bincount``'s order), and a
claim is checked against the load as it stands at its turn, and a row's ``sum`` and
``mean`` are NumPy's pairwise sums re-stated (:func:`_pairwise_sum`). The generator's
draws (new packets, random choices) stay in NumPy, so random streams are the NumPy
engine's exactly.

Numba compiles each kernel on first use (a few seconds) and caches the machine code in
``$NUMBA_CACHE_DIR``, by default the user's cache folder (``~/.cache/dgn_routing/numba``),
so later processes load it in well under a second. Not next to this file: an installed
package's folder may be read-only, and cache files left there outlive an uninstall and
make a namespace package that shadows a later editable install.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from .features import COMPETES, RELATION_KINDS, SLOT_FEATURES, Own, Relation, Slot, slot_column

__all__ = ["ENGINES", "ENGINE_VARIABLE", "compiled_unavailable", "inject_core", "observe_core", "owned",
           "random_allowed", "random_allowed_words", "relate_core", "row_word", "resolve_engine", "step_core", "warm"]

ENGINES = ("compiled", "numpy")
ENGINE_VARIABLE = "DGN_ROUTING_ENGINE"

numba = None  # imported on first need: every process imports this module, few simulate
_IMPORT_ERROR: str | None = None
_tried = False
_warned: set[str] = set()
_HELPERS = ("_pairwise_block", "_pairwise_sum", "_refusal", "_take_without", "_nth_allowed")  # callees first
# called per packet with whole arrays: inlined into the kernels, where a call cost more than
# the work (most of a neighbourhood's take on Cogentco)
_INLINED = ("_take_without", "_nth_allowed")


def _cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    if base.startswith("~"):  # no home: a folder of this user's in the temporary folder
        import tempfile

        base = os.path.join(tempfile.gettempdir(), f"dgn_routing-{os.getuid()}")
    return os.path.join(base, "dgn_routing", "numba")


def _load():
    """Numba, imported once (None where it cannot be)."""
    global numba, _IMPORT_ERROR, _tried
    if not _tried:
        _tried = True
        os.environ.setdefault("NUMBA_CACHE_DIR", _cache_dir())  # read when numba is imported
        try:
            import numba as nb

            numba = nb
            # helpers the kernels call, compiled before any kernel that names them
            from numba.cpython.unsafe.numbers import trailing_zeros

            globals()["_trailing_zeros"] = trailing_zeros
            globals()["_prefetch"] = _compiled_prefetch(nb)
            for name in _HELPERS:
                inline = "always" if name in _INLINED else "never"
                globals()[name] = nb.njit(cache=True, nogil=True, inline=inline)(globals()[name])
        except Exception as exc:  # noqa: BLE001 - any failure to import means "not available", said once
            _IMPORT_ERROR = f"{type(exc).__name__}: {exc}"
    return numba


def _compiled_prefetch(nb):
    """LLVM's prefetch hint as a Numba intrinsic (Numba has none of its own):
    ``_prefetch(table, row)`` asks the cache for the start of a 2-D table's row. A hint
    only: no result changes with it."""
    from llvmlite import ir
    from numba.core import cgutils
    from numba.extending import intrinsic

    @intrinsic
    def prefetch(typingctx, table, row):
        def codegen(context, builder, signature, args):
            table_type = signature.args[0]
            array = context.make_array(table_type)(context, builder, args[0])
            ptr = cgutils.get_item_pointer2(
                context, builder, data=array.data, shape=cgutils.unpack_tuple(builder, array.shape),
                strides=cgutils.unpack_tuple(builder, array.strides), layout=table_type.layout,
                inds=[args[1], context.get_constant(nb.types.intp, 0)], wraparound=False)
            byte_ptr = ir.IntType(8).as_pointer()
            i32 = ir.IntType(32)
            signature_ir = ir.FunctionType(ir.VoidType(), [byte_ptr, i32, i32, i32])
            fn = cgutils.get_or_insert_function(builder.module, signature_ir, "llvm.prefetch.p0i8")
            # read, high temporal locality, data cache
            builder.call(fn, [builder.bitcast(ptr, byte_ptr), ir.Constant(i32, 0), ir.Constant(i32, 3),
                              ir.Constant(i32, 1)])
            return context.get_dummy_value()

        return nb.types.void(table, row), codegen

    return prefetch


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


def owned(a: np.ndarray) -> np.ndarray:
    """``a`` as a table a kernel takes: C-contiguous and writable (a copy only where it is
    not). A read-only array, as Ray hands a topology over, is another signature, and Numba
    compiled the kernels again for it (seen: a trainer's first generation 8-10 s late)."""
    return a if a.flags.c_contiguous and a.flags.writeable else np.array(a, order="C")


def row_word(width: int) -> type:
    """The widest unsigned int whose size divides ``width``: a row of that many bools (an
    action mask) as whole words, which the kernels copy or compare a word at a time."""
    return next(w for w in (np.uint64, np.uint32, np.uint16, np.uint8) if width % np.dtype(w).itemsize == 0)


class _Kernel:
    """A kernel compiled on its first call (and cached on disk by Numba)."""

    def __init__(self, fn) -> None:
        self.fn, self.compiled = fn, None

    def get(self):
        """The compiled function (callers on a hot path keep it and skip this wrapper)."""
        if self.compiled is None:
            nb = _load()
            self.compiled = self.fn if nb is None else nb.njit(cache=True, nogil=True)(self.fn)
        return self.compiled

    def __call__(self, *args):
        return self.get()(*args)


# ---------------------------------------------------------------------------- step

def _pairwise_block(a, start, n):
    """NumPy's pairwise float sum of ``a[start:start + n]`` for n <= 128: eight
    accumulators, then the rest in order."""
    if n < 8:
        res = -0.0
        for i in range(n):
            res += a[start + i]
        return res
    r0, r1, r2, r3 = a[start], a[start + 1], a[start + 2], a[start + 3]
    r4, r5, r6, r7 = a[start + 4], a[start + 5], a[start + 6], a[start + 7]
    i = 8
    while i < n - n % 8:
        j = start + i
        r0 += a[j]
        r1 += a[j + 1]
        r2 += a[j + 2]
        r3 += a[j + 3]
        r4 += a[j + 4]
        r5 += a[j + 5]
        r6 += a[j + 6]
        r7 += a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[start + i]
        i += 1
    return res


def _pairwise_sum(a, start, n):
    """NumPy's pairwise float sum of ``a[start:start + n]`` in its exact order (blocks of
    at most 128, halves rounded down to eights above), so a row's sum here equals
    ``ndarray.sum`` there bit for bit. The halving runs on an explicit stack: Numba's
    cache does not take recursive functions well."""
    if n <= 128:
        return _pairwise_block(a, start, n)
    starts = np.empty(64, np.int64)
    sizes = np.empty(64, np.int64)
    phase = np.empty(64, np.int64)
    values = np.empty(64, np.float64)
    top = 1
    n_values = 0
    starts[0], sizes[0], phase[0] = start, n, 0
    while top > 0:
        s, m = starts[top - 1], sizes[top - 1]
        half = m // 2
        half -= half % 8
        if m <= 128:
            values[n_values] = _pairwise_block(a, s, m)
            n_values += 1
            top -= 1
        elif phase[top - 1] == 0:
            phase[top - 1] = 1
            starts[top], sizes[top], phase[top] = s, half, 0
            top += 1
        elif phase[top - 1] == 1:
            phase[top - 1] = 2
            starts[top], sizes[top], phase[top] = s + half, m - half, 0
            top += 1
        else:
            values[n_values - 2] = values[n_values - 2] + values[n_values - 1]
            n_values -= 1
            top -= 1
    return values[0]


def _refusal(b, i, actions, node, target, remaining, vacant, degree, usable, max_degree, faulty):
    """Why packet ``i`` of network ``b`` may not take its action: 0 it may (or it does not
    act), 1 beyond its router's degree, 2 on a link that is down (read only for a packet
    that acts, so any action value is safe)."""
    a = actions[b, i]
    here = node[b, i]
    acting = (a > 0) & (remaining[b, i] == 0) & (not vacant[b, i]) & (here != target[b, i])
    over = a - 1 >= degree[here]
    refused = 1 if acting & over else 0
    if faulty and acting and not over:  # faulty is the same for the whole pass
        refused = 0 if usable[here * max_degree + a - 1] else 2
    return refused


def _step_core(t, ring, actions, node, target, size, born, remaining, link, hops, load, count, ghost_load,
               ghost_count, vacant, lost_release, lost_link, link_of, nbr_of, degree, usable, lengths, max_degree,
               true_arrival, ttl, capacity, enforce, reward_delivered, reward_blocked,
               rewards, delivered, dropped, blocked, delays, error, attempts, delivered_total, dropped_total,
               stat_delivered, stat_dropped, stat_lost, stat_delay_sum, stat_blocked, stat_load_sum, stat_reward_sum):
    """One step of every network, in place (see :meth:`BatchedRoutingSim.step`), with the
    step's bookkeeping of :meth:`BatchedRoutingSim._finish` (totals and ``stat_*``, the
    rows of :class:`SimStats`). Returns how many slots end (delivered, dropped or vacant),
    the packets the next draw must replace; ``error`` gets (kind, network, packet, action)
    of the first action a policy should not have sent (kind 1: beyond the degree, 2: on a
    link that is down), checked before anything changes (then nothing does, and -1 is
    returned).

    One pass over each network's packets in index order does what the NumPy engine does in
    phases: a packet's transit, its claim or release (only later packets see the room), its
    admission, reward, TTL and ghost touch its own slot and link alone."""
    b_n, p_n = node.shape
    n_links = load.shape[1]
    faulty = usable.size > 0
    # actions first, as the NumPy engine raises before it settles anything: a pass without
    # a branch on the (random) actions, then, only if one is refused, a search for the first
    any_bad = False
    for b in range(b_n):
        for i in range(p_n):
            any_bad |= _refusal(b, i, actions, node, target, remaining, vacant, degree, usable, max_degree,
                                faulty) > 0
    if any_bad:
        for kind in (1, 2):  # one beyond the degree comes first, as in the NumPy engine
            for b in range(b_n):
                for i in range(p_n):
                    if _refusal(b, i, actions, node, target, remaining, vacant, degree, usable, max_degree,
                                faulty) == kind:
                        error[0] = kind
                        error[1] = b
                        error[2] = i
                        error[3] = actions[b, i]
                        return -1
    slot = t % ring
    current = np.empty(n_links, np.float64)
    change = np.empty(n_links, np.float64)
    n_done = 0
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
        n_del = 0
        n_drop = 0
        n_lost = 0
        n_blocked = 0
        delay_sum = 0
        for i in range(p_n):
            rem = remaining[b, i]
            vac = vacant[b, i]
            moving = rem > 0
            rem -= np.int64(moving)
            arrived = moving & (rem == 0)
            here = node[b, i]
            tgt = target[b, i]
            sz = size[b, i]
            done = (rem == 0) & (here == tgt) & (not vac) & (true_arrival | (not arrived))
            blk = False
            if arrived:  # releases its link at its turn: only later packets see the room
                lk = link[b, i]
                current[lk] -= sz
                change[lk] -= sz
                count[b, lk] -= 1
                link[b, i] = -1
            elif not moving and not done and not vac and actions[b, i] > 0:
                n_claims += 1
                s = here * max_degree + actions[b, i] - 1
                lk = link_of[s]
                if not enforce or current[lk] + sz <= capacity:  # admitted: enters its link
                    current[lk] += sz
                    change[lk] += sz
                    count[b, lk] += 1
                    here = nbr_of[s]
                    node[b, i] = here
                    rem = lengths[lk]
                    link[b, i] = lk
                    hops[b, i] += 1
                    done = (not true_arrival) & (here == tgt)
                else:
                    blk = True
            age = t - born[b, i]
            drop = (not done) & (ttl > 0) & (not vac) & (age >= ttl)
            delivered[b, i] = done
            dropped[b, i] = drop
            blocked[b, i] = blk
            rewards[b, i] = reward_delivered if done else (reward_blocked if blk else 0.0)
            delays[b, i] = age if done else 0
            n_del += done
            n_drop += drop
            n_lost += vac
            n_blocked += blk
            delay_sum += age if done else 0
            # a finished packet still on a link leaves its load there until its transit
            # would have ended (a lost one: as the fault recorded it)
            ends = done | drop
            if ends and rem > 0:
                rel = (t + rem) % ring
                ghost_load[rel, b, link[b, i]] += sz
                ghost_count[rel, b, link[b, i]] += 1
            elif vac and lost_release[b, i] > 0:
                rel = lost_release[b, i] % ring
                ghost_load[rel, b, lost_link[b, i]] += sz
                ghost_count[rel, b, lost_link[b, i]] += 1
            if ends | vac:
                rem = 0
                n_done += 1
            remaining[b, i] = rem
        for lk in range(n_links):
            load[b, lk] += change[lk]
            if count[b, lk] == 0:
                load[b, lk] = 0.0  # no float residue on an empty link
        attempts[b] += n_claims
        delivered_total[b] += n_del
        dropped_total[b] += n_drop
        stat_delivered[b] += n_del
        stat_dropped[b] += n_drop
        stat_lost[b] += n_lost
        stat_delay_sum[b] += delay_sum
        stat_blocked[b] += n_blocked
        # the NumPy engine's load.mean(axis=1) / capacity and rewards.sum(axis=1), in its order
        stat_load_sum[b] += _pairwise_sum(load[b], 0, n_links) / n_links / capacity
        stat_reward_sum[b] += _pairwise_sum(rewards[b], 0, p_n)
    return n_done


step_core = _Kernel(_step_core)


def _inject_core(t, delivered, dropped, vacant, new_node, new_target, new_size, node, target, size, born,
                 remaining, link, hops, packet_id, injected):
    """Fill every slot that ended (delivered, dropped or vacant) with the next drawn packet,
    in (network, slot) order: :meth:`BatchedRoutingSim._inject`."""
    b_n, p_n = node.shape
    k = 0
    for b in range(b_n):
        for i in range(p_n):
            if delivered[b, i] | dropped[b, i] | vacant[b, i]:
                node[b, i] = new_node[k]
                target[b, i] = new_target[k]
                size[b, i] = new_size[k]
                born[b, i] = t
                remaining[b, i] = 0
                link[b, i] = -1
                hops[b, i] = 0
                packet_id[b, i] = injected[b]  # the k-th packet ever injected into network b has id k
                injected[b] += 1
                k += 1


inject_core = _Kernel(_inject_core)


# ---------------------------------------------------------------------------- observation

# The columns the observation kernel writes, compiled into it as constants (measurably
# faster than passing them). Numba's cache follows this file's stamp, not features.py's, so
# they are stated here and checked against the layout on import: a layout change must edit
# this line, which renews the cache, instead of running a stale kernel.
_IN_TRANSIT_COL, _TRANSIT_LEFT_COL, _SIZE_COL, _PRIORITY_COL = 0, 1, 2, 5
_LOAD_COL, _RELEASING_COL, _SLOT_WIDTH = 7, 11, 6  # slot 0's load and releasing, a slot block's width
_PREFETCH_AHEAD, _PREFETCH_ABOVE_BYTES = 8, 1 << 20  # packets ahead; the static tables that pay for it
if (_IN_TRANSIT_COL, _TRANSIT_LEFT_COL, _SIZE_COL, _PRIORITY_COL, _LOAD_COL, _RELEASING_COL, _SLOT_WIDTH) != (
        Own.IN_TRANSIT, Own.TRANSIT_LEFT, Own.SIZE, Own.PRIORITY, slot_column(0, Slot.LOAD),
        slot_column(0, Slot.RELEASING), SLOT_FEATURES):
    raise ImportError("dgn_routing.core.kernels: the observation kernel's feature columns differ from "
                      "dgn_routing.core.features; update them in kernels.py")


def _take_without(b, i, ranked, n, nb, nb_mask, picked):
    """Packet ``i``'s neighbourhood: the first k of ``ranked[:n]`` (its router's packets in
    neighbourhood order, n <= k + 1) without itself, masked after them. In a fixed number
    of turns, without a branch on the (random) list: every entry is written to ``picked``
    (scratch of k + 1 or more), and a kept one moves the next write on."""
    k = nb.shape[2]
    filled = 0
    for c in range(min(ranked.shape[0], k + 1)):
        v = ranked[c]
        picked[filled] = v
        filled += (c < n) & (v != i)
    for c in range(k):
        found = c < filled
        nb[b, i, c] = picked[c] if found else 0
        nb_mask[b, i, c] = found


def _trailing_zeros(m):
    """Index of the lowest set bit of a nonzero uint64 (64 for zero); replaced by the CPU's
    instruction (Numba's intrinsic) when the kernels compile."""
    m = int(m)
    return 64 if m == 0 else (m & -m).bit_length() - 1


def _prefetch(table, row):
    """A hint that ``table[row]`` is read soon: nothing in Python; compiled, LLVM's prefetch
    (:func:`_compiled_prefetch`)."""


def _observe_core(t1_ghost, node, target, size, remaining, link, load, vacant, static_flat, link_of_obs, allowed,
                  next_action, degree_of, closed_nbhd, n_routers, dt, inv_length_scale, inv_capacity, k_nbrs,
                  feats, nb, nb_mask, action_mask, degree_out, next_hop):
    """The per-step part of :class:`~dgn_routing.core.observation.Observer`, in place."""
    b_n, p_n = node.shape
    n_links = load.shape[1]
    n_feat = static_flat.shape[1]
    # a static table larger than a core's cache (Cogentco: 9 MB) makes each packet's row a
    # wait for memory, unless it is asked for a few packets ahead
    far_table = static_flat.size * static_flat.itemsize > _PREFETCH_ABOVE_BYTES
    n_act = allowed.shape[1]
    releasing = np.empty(n_links + 1, np.float64)
    bucket = np.empty(n_routers, np.uint64)
    near = np.empty(n_routers, np.uint64)
    first = np.empty((n_routers, k_nbrs + 2), np.int64)  # the first k + 1, then a spare column
    n_first = np.empty(n_routers, np.int64)
    picked = np.empty(k_nbrs + 1, np.int64)
    one = np.uint64(1)
    zero = np.uint64(0)
    for b in range(b_n):
        # load leaving each link in the coming step: packets one step from the end (in
        # index order), then ghosts
        for lk in range(n_links + 1):
            releasing[lk] = 0.0
        for i in range(p_n):  # without a branch on the (random) transit: + 0.0 leaves a sum as it is
            lk = link[b, i]
            releasing[lk if lk >= 0 else n_links] += size[b, i] * (remaining[b, i] == 1)
        for lk in range(n_links):
            releasing[lk] += t1_ghost[b, lk]
        for i in range(p_n):
            if far_table:  # the static row of a packet a few ahead, asked for before it is read
                ahead = min(i + _PREFETCH_AHEAD, p_n - 1)
                _prefetch(static_flat, node[b, ahead] * n_routers + target[b, ahead])
            here = node[b, i]
            row = here * n_routers + target[b, i]
            for f in range(n_feat):
                feats[b, i, f] = static_flat[row, f]
            feats[b, i, _IN_TRANSIT_COL] = 1.0 if remaining[b, i] > 0 else 0.0
            feats[b, i, _TRANSIT_LEFT_COL] = remaining[b, i] * inv_length_scale
            feats[b, i, _SIZE_COL] = size[b, i]
            feats[b, i, _PRIORITY_COL] = i / p_n
            # slots beyond the degree read the padding column (load 0) over zeros already
            for k in range(degree_of[here]):
                lk = link_of_obs[here, k]
                ld = load[b, lk] if lk < n_links else 0.0
                feats[b, i, _LOAD_COL + _SLOT_WIDTH * k] = ld * inv_capacity
                feats[b, i, _RELEASING_COL + _SLOT_WIDTH * k] = releasing[lk] * inv_capacity
            for a in range(n_act):
                action_mask[b, i, a] = allowed[here, a]
            degree_out[b, i] = degree_of[here]
            next_hop[b, i] = next_action[row]
        if k_nbrs == 0:
            continue
        if p_n <= 64:
            # neighbourhoods as 64-bit sets of packet indices: each router's packets, then the
            # OR over its closed neighbourhood; a packet takes the k lowest set bits of its
            # router's set without its own, without a branch on the (random) bits
            for r in range(n_routers):
                bucket[r] = zero
            for i in range(p_n):
                if not vacant[b, i]:
                    bucket[node[b, i]] |= one << np.uint64(i)
            for r in range(n_routers):
                acc = zero
                for j in range(1 + degree_of[r]):
                    q = closed_nbhd[r, j]
                    if q >= 0:
                        acc |= bucket[q]
                near[r] = acc
            for i in range(p_n):
                m = near[node[b, i]] & ~(one << np.uint64(i))
                if vacant[b, i]:
                    m = zero
                for c in range(k_nbrs):
                    found = m != zero
                    nb[b, i, c] = _trailing_zeros(m) if found else 0
                    nb_mask[b, i, c] = found
                    m &= m - one
            continue
        # more than 64 packets: one pass over the packets in index order, each appended to
        # its router's list and its neighbours' (a closed neighbourhood is symmetric), so
        # each list holds the first k + 1 by index at or next to its router; a full list
        # takes no more (the write lands in a spare column), without a branch on the counts.
        # (Faster at 400 packets than merging per-router lists; below 64 bit sets are, as
        # their loops run the same way each step where this one's trip counts are random.)
        for r in range(n_routers):
            n_first[r] = 0
        for i in range(p_n):
            if vacant[b, i]:
                continue
            q = node[b, i]
            for j in range(1 + degree_of[q]):
                r = closed_nbhd[q, j]
                c = n_first[r]
                first[r, c] = i
                n_first[r] = c + (c <= k_nbrs)
        for i in range(p_n):
            r = node[b, i]
            _take_without(b, i, first[r], 0 if vacant[b, i] else n_first[r], nb, nb_mask, picked)


observe_core = _Kernel(_observe_core)


# The relation codes' constants, stated here for the same reason as the columns above.
_SAME, _ARRIVING, _LEAVING, _FAR, _BEYOND, _COMPETES, _RELATION_KINDS = 1, 2, 3, 4, 5, 8, 16
if (_SAME, _ARRIVING, _LEAVING, _FAR, _BEYOND, _COMPETES, _RELATION_KINDS) != (
        Relation.SAME, Relation.ARRIVING, Relation.LEAVING, Relation.FAR, Relation.BEYOND, COMPETES, RELATION_KINDS):
    raise ImportError("dgn_routing.core.kernels: the relation codes differ from dgn_routing.core.features; "
                      "update them in kernels.py")


def _relate_core(features, transit_col, on_path_cols, node, link, present, link_slot, slot_to, nbr_of, closed_nbhd,
                 degree_of, n_links, dt, by_index, nb, nb_mask, codes):
    """:func:`~dgn_routing.core.observation.relate` after its first lines, in place. With
    ``by_index`` False the neighbourhoods are chosen here: per router, the packets that
    compete for its links in index order (those at it that will claim a link, merged with
    those whose claim ends at it), then the others at or next to it in index order (its
    closed neighbourhood's), the first k + 1 of them; a packet takes its router's without
    itself (up to 64 packets as bit sets, above by appending each packet to the lists of the
    routers around it). A packet's next slot at its router is its first on-path column
    (``dt``: none)."""
    b_n, p_n = node.shape
    k_nbrs = nb.shape[2]
    n_routers = closed_nbhd.shape[0]
    first = min(k_nbrs + 1, p_n)
    transit = np.empty(p_n, np.bool_)
    hop = np.empty(p_n, np.int64)
    wants = np.empty(p_n, np.bool_)
    ahead = np.empty(p_n, np.int64)
    comp_list = np.empty((n_routers, first + 1), np.int64)  # and a spare column
    other_list = np.empty((n_routers, first + 1), np.int64)
    n_comp = np.empty(n_routers, np.int64)
    n_other = np.empty(n_routers, np.int64)
    listed = np.empty((n_routers, first), np.int64)
    n_listed = np.zeros(n_routers, np.int64)
    picked = np.empty(k_nbrs + 1, np.int64)
    at_bits = np.empty(n_routers, np.uint64)
    competing = np.empty(n_routers, np.uint64)
    one = np.uint64(1)
    zero = np.uint64(0)
    for b in range(b_n):
        for i in range(p_n):
            transit[i] = features[b, i, transit_col] > 0.5
            hop[i] = dt
            for c in range(on_path_cols.shape[0]):
                if features[b, i, on_path_cols[c]] > 0.5:
                    hop[i] = c
                    break
            wants[i] = (not transit[i]) and hop[i] < dt and present[b, i]
            ahead[i] = nbr_of[node[b, i], min(hop[i], dt)]
        if not by_index and p_n <= 64:
            # as 64-bit sets of packet indices (as the observation kernel's): those that
            # compete for each router's links, and those at or next to it; a packet takes
            # the lowest bits of the first without itself, then of the second without the first
            for r in range(n_routers):
                at_bits[r] = zero
                competing[r] = zero
            for i in range(p_n):
                bit = one << np.uint64(i)
                if present[b, i]:
                    at_bits[node[b, i]] |= bit
                if wants[i]:
                    competing[node[b, i]] |= bit
                    if ahead[i] >= 0:
                        competing[ahead[i]] |= bit
            for i in range(p_n):
                filled = 0
                if present[b, i]:
                    u = node[b, i]
                    near = zero
                    for j in range(1 + degree_of[u]):
                        near |= at_bits[closed_nbhd[u, j]]
                    me = ~(one << np.uint64(i))
                    first_bits = competing[u] & me
                    then_bits = near & ~competing[u] & me
                    while filled < k_nbrs and first_bits != zero:
                        nb[b, i, filled] = _trailing_zeros(first_bits)
                        nb_mask[b, i, filled] = True
                        first_bits &= first_bits - one
                        filled += 1
                    while filled < k_nbrs and then_bits != zero:
                        nb[b, i, filled] = _trailing_zeros(then_bits)
                        nb_mask[b, i, filled] = True
                        then_bits &= then_bits - one
                        filled += 1
                for c in range(filled, k_nbrs):
                    nb[b, i, c] = 0
                    nb_mask[b, i, c] = False
        elif not by_index:
            # more than 64 packets: one pass over the packets in index order (as the
            # observation kernel's), each appended to the competitors' list of the routers it
            # competes at (its own and its claim's far end) and to the others' list of the rest
            # of its closed neighbourhood; a full list takes no more (a spare column)
            for r in range(n_routers):
                n_comp[r] = 0
                n_other[r] = 0
            for i in range(p_n):
                if not present[b, i]:
                    continue
                q = node[b, i]
                w = wants[i]
                for j in range(1 + degree_of[q]):
                    r = closed_nbhd[q, j]
                    comp = w and (r == q or r == ahead[i])
                    c = n_comp[r] if comp else n_other[r]
                    if comp:
                        comp_list[r, c] = i
                        n_comp[r] = c + (c < first)
                    else:
                        other_list[r, c] = i
                        n_other[r] = c + (c < first)
            # a router's list: its competitors, then the others, the first k + 1 of them
            for u in range(n_routers):
                taken = n_comp[u]
                for c in range(taken):
                    listed[u, c] = comp_list[u, c]
                for c in range(min(n_other[u], first - taken)):
                    listed[u, taken] = other_list[u, c]
                    taken += 1
                n_listed[u] = taken
            for i in range(p_n):
                u = node[b, i]
                _take_without(b, i, listed[u], n_listed[u] if present[b, i] else 0, nb, nb_mask, picked)
        # the members' relations to the packet
        for i in range(p_n):
            u = node[b, i]
            for c in range(k_nbrs):
                if not nb_mask[b, i, c]:
                    codes[b, i, c] = 0
                    continue
                j = nb[b, i, c]
                v = node[b, j]
                tr = transit[j]
                slot_transit = link_slot[u, link[b, j] if tr else n_links]
                same = v == u
                comp = wants[j] and (same or ahead[j] == u)
                if same:
                    kind = _ARRIVING if tr else _SAME
                    slot = slot_transit if tr else (hop[j] if comp else -1)
                elif tr:
                    kind = _LEAVING if slot_transit >= 0 else _BEYOND
                    slot = slot_transit
                else:
                    kind = _FAR
                    slot = slot_to[u, v]
                codes[b, i, c] = kind + _COMPETES * comp + _RELATION_KINDS * (slot + 1)


relate_core = _Kernel(_relate_core)


# ---------------------------------------------------------------------------- policies

def _nth_allowed(allowed, b, i, pick):
    """The pick-th allowed action of packet ``i`` (counting from 0): the number of allowed
    prefixes with at most ``pick`` allowed actions, without a branch."""
    seen = 0
    chosen = 0
    for a in range(allowed.shape[2]):
        seen += allowed[b, i, a]
        chosen += seen <= pick
    return chosen


def _random_allowed(u, allowed, out):
    """The pick-th allowed action, pick = floor(u * number allowed): RandomPolicy's rule,
    without branches (a random pick would mispredict every one): the chosen action is
    the number of allowed prefixes with at most ``pick`` allowed actions."""
    b_n, p_n, n_act = allowed.shape
    for b in range(b_n):
        for i in range(p_n):
            n = 0
            for a in range(n_act):
                n += allowed[b, i, a]
            out[b, i] = _nth_allowed(allowed, b, i, np.int64(u[b, i] * n))


random_allowed = _Kernel(_random_allowed)


def _random_allowed_words(u, allowed, words, out):
    """:func:`_random_allowed` for masks whose row is one word (``words``: the rows of
    ``allowed`` as one unsigned int each, 1, 2, 4 or 8 bools). A row that allows exactly
    its first n actions (no link down: stay, then every link) is told by one compare, and
    the choice is the pick itself; any other row takes the general rule."""
    b_n, p_n, n_act = allowed.shape
    ones = np.uint64(0x0101010101010101) >> np.uint64(8 * (8 - n_act))  # one 1 per bool of a row
    top = np.uint64(8 * (n_act - 1))
    for b in range(b_n):
        for i in range(p_n):
            w = np.uint64(words[b, i])
            n = np.int64(((w * ones) >> top) & np.uint64(0xFF))  # the allowed ones: the bytes' sum
            pick = np.int64(u[b, i] * n)
            if n > 0 and w == ones >> np.uint64(8 * (n_act - n)):
                out[b, i] = pick
            else:
                out[b, i] = _nth_allowed(allowed, b, i, pick)


random_allowed_words = _Kernel(_random_allowed_words)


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
