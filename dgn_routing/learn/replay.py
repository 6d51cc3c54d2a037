"""Compact replay of whole network-steps.

One record is one network at one step: the features, neighbourhoods, actions, rewards
and done flags of all P packets. A transition's next state is not copied: it is the
record of the same network's next step, found through ``next_index``. Neighbours are
indices into the same record, never copies of their observations, and action masks are
read back from the features (the "slot exists" columns). Features are stored as float16
(they are flags and quantities in [0, ~3]; float16 keeps 3 significant digits).

Bytes per record: P * (2F + 2K + 1 + 4 + 1) + 8; 200000 records at 60 packets and F = 20
(dgn20, max degree 3) take 200000 * 60 * 52 B = 625 MB (``bytes_for``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.features import Slot, slot_columns

__all__ = ["ReplaySample", "StepReplay"]


@dataclass
class ReplaySample:
    features: np.ndarray  # (N, P, F) float32
    neighbours: np.ndarray  # (N, P, K) int64, 0 where masked
    neighbour_mask: np.ndarray  # (N, P, K) bool
    action_mask: np.ndarray  # (N, P, A) bool
    actions: np.ndarray  # (N, P) int64
    rewards: np.ndarray  # (N, P) float32
    done: np.ndarray  # (N, P) bool: the packet ended, no bootstrap
    next_features: np.ndarray
    next_neighbours: np.ndarray
    next_neighbour_mask: np.ndarray
    next_action_mask: np.ndarray


class StepReplay:
    """Ring buffer of network-step records. ``add`` takes a batch of B networks' step;
    ``link(prev, new)`` records that ``new`` follows ``prev`` in time."""

    def __init__(self, capacity: int, packets: int, n_features: int, neighbours: int, max_degree: int) -> None:
        if capacity < 2:
            raise ValueError(f"replay capacity must be >= 2 records, got {capacity}")
        self.capacity, self.packets, self.k, self.max_degree = capacity, packets, neighbours, max_degree
        c, p = capacity, packets
        self.features = np.zeros((c, p, n_features), np.float16)
        self.neighbours = np.full((c, p, neighbours), -1, np.int16)
        self.actions = np.zeros((c, p), np.uint8)
        self.rewards = np.zeros((c, p), np.float32)
        self.done = np.zeros((c, p), bool)
        self.next_index = np.full(c, -1, np.int64)
        self.cursor = 0
        self.size = 0

    @staticmethod
    def bytes_for(capacity: int, packets: int, n_features: int, neighbours: int) -> int:
        return capacity * (packets * (2 * n_features + 2 * neighbours + 1 + 4 + 1) + 8)

    @property
    def nbytes(self) -> int:
        arrays = (self.features, self.neighbours, self.actions, self.rewards, self.done, self.next_index)
        return sum(a.nbytes for a in arrays)

    def add(self, features, neighbours, neighbour_mask, actions, rewards, done) -> np.ndarray:
        """Store B records (arrays with a leading batch axis); returns their indices."""
        b = features.shape[0]
        idx = (self.cursor + np.arange(b)) % self.capacity
        self.features[idx] = features
        self.neighbours[idx] = np.where(neighbour_mask, neighbours, -1)
        self.actions[idx] = actions
        self.rewards[idx] = rewards
        self.done[idx] = done
        # A successor is always written after its record, so in this FIFO ring it is also
        # overwritten after it: no live record can point at an overwritten one.
        self.next_index[idx] = -1
        self.cursor = int((self.cursor + b) % self.capacity)
        self.size = min(self.size + b, self.capacity)
        return idx

    def link(self, prev: np.ndarray, new: np.ndarray) -> None:
        self.next_index[prev] = new

    def valid(self) -> np.ndarray:
        return np.flatnonzero(self.next_index[: self.size] >= 0)

    def _read(self, idx: np.ndarray):
        f = self.features[idx].astype(np.float32)
        nb = self.neighbours[idx].astype(np.int64)
        mask = nb >= 0
        nb[~mask] = 0
        exists = f[:, :, slot_columns(self.max_degree, Slot.EXISTS)] > 0.5
        am = np.concatenate([np.ones(exists.shape[:2] + (1,), bool), exists], axis=2)
        return f, nb, mask, am

    def sample(self, n: int, rng: np.random.Generator) -> ReplaySample:
        valid = self.valid()
        if valid.size == 0:
            raise ValueError("the replay holds no complete transition yet")
        idx = valid[rng.integers(0, valid.size, n)]
        nxt = self.next_index[idx]
        f, nb, mask, am = self._read(idx)
        nf, nnb, nmask, nam = self._read(nxt)
        return ReplaySample(
            f, nb, mask, am, self.actions[idx].astype(np.int64), self.rewards[idx], self.done[idx],
            nf, nnb, nmask, nam,
        )

    _ARRAYS = ("features", "neighbours", "actions", "rewards", "done", "next_index")

    def state_arrays(self) -> dict[str, np.ndarray]:
        """The filled part of the buffer and its cursor (saved without pickle)."""
        meta = np.array([self.cursor, self.size, self.capacity], np.int64)
        return {**{k: getattr(self, k)[: self.size] for k in self._ARRAYS}, "meta": meta}

    def load_state_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        cursor, size, capacity = (int(x) for x in arrays["meta"])
        if capacity != self.capacity:
            raise ValueError(f"replay: saved capacity {capacity}, this run has {self.capacity}")
        for key in self._ARRAYS:
            target = getattr(self, key)
            if arrays[key].shape[1:] != target.shape[1:] or arrays[key].shape[0] != size:
                raise ValueError(f"replay {key}: saved shape {arrays[key].shape} does not fit {target.shape}")
            target[:size] = arrays[key]
        self.cursor, self.size = cursor, size
