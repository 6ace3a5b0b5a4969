"""The replay-style buffer of (state, full Q-vector) pairs, with bounded memory.

The paper's Fig. 1 loop collects visited states and the teacher's Q-vectors into a buffer that feeds
the forest. :class:`TransitionBuffer` is a fixed-capacity FIFO ring: memory is allocated once
(``capacity * (n_features + n_actions) * 8`` bytes) and never grows, whatever the stream length.
The forest's own re-cutting window (``QBSPForest(window=...)``) is one of these.
"""
from __future__ import annotations

import numpy as np

__all__ = ["TransitionBuffer"]


class TransitionBuffer:
    """Fixed-capacity FIFO of ``(state, q_values)`` rows.

    Parameters
    ----------
    capacity : int
        Maximum number of rows kept; adding more drops the oldest.
    n_features, n_actions : int, optional
        Row widths. Inferred from the first :meth:`add` when not given.

    Examples
    --------
    >>> import numpy as np
    >>> buf = TransitionBuffer(capacity=3)
    >>> buf.add(np.arange(8.0).reshape(4, 2), np.zeros((4, 2)))
    >>> len(buf), buf.states[:, 0].tolist()
    (3, [2.0, 4.0, 6.0])
    """

    def __init__(self, capacity: int, n_features: int | None = None, n_actions: int | None = None):
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
            raise ValueError(f"The 'capacity' parameter of TransitionBuffer must be an int >= 1. Got {capacity!r} instead.")
        self.capacity = int(capacity)
        self.n_features = None if n_features is None else int(n_features)
        self.n_actions = None if n_actions is None else int(n_actions)
        self._x = None
        self._q = None
        self._start = 0  # index of the oldest row
        self._size = 0
        self.n_seen = 0  # rows ever added (for stream statistics)
        if self.n_features is not None and self.n_actions is not None:
            self._allocate()

    def _allocate(self):
        self._x = np.empty((self.capacity, self.n_features), dtype=np.float64)
        self._q = np.empty((self.capacity, self.n_actions), dtype=np.float64)

    def __len__(self) -> int:
        return self._size

    @property
    def nbytes(self) -> int:
        """Bytes held by the ring arrays (fixed once allocated)."""
        return 0 if self._x is None else int(self._x.nbytes + self._q.nbytes)

    def add(self, states, q_values) -> None:
        """Append rows (oldest rows are dropped beyond ``capacity``). Shapes (n, d) and (n, m)."""
        states = np.asarray(states, dtype=np.float64)
        q_values = np.asarray(q_values, dtype=np.float64)
        if states.ndim == 1:
            states = states[None, :]
        if q_values.ndim == 1:
            q_values = q_values[None, :]
        if states.ndim != 2 or q_values.ndim != 2 or states.shape[0] != q_values.shape[0]:
            raise ValueError(
                "TransitionBuffer.add expects states (n, d) and q_values (n, m) with the same n. "
                f"Got {states.shape} and {q_values.shape} instead."
            )
        if self.n_features is None:
            self.n_features = states.shape[1]
        if self.n_actions is None:
            self.n_actions = q_values.shape[1]
        if states.shape[1] != self.n_features or q_values.shape[1] != self.n_actions:
            raise ValueError(
                f"TransitionBuffer holds rows of {self.n_features} features and {self.n_actions} actions. "
                f"Got {states.shape[1]} and {q_values.shape[1]} instead."
            )
        if self._x is None:
            self._allocate()
        n = states.shape[0]
        self.n_seen += n
        if n >= self.capacity:
            self._x[:] = states[-self.capacity:]
            self._q[:] = q_values[-self.capacity:]
            self._start, self._size = 0, self.capacity
            return
        end = (self._start + self._size) % self.capacity
        idx = (end + np.arange(n)) % self.capacity
        self._x[idx] = states
        self._q[idx] = q_values
        overflow = max(0, self._size + n - self.capacity)
        self._start = (self._start + overflow) % self.capacity
        self._size = min(self.capacity, self._size + n)

    def _order(self) -> np.ndarray:
        return (self._start + np.arange(self._size)) % self.capacity

    @property
    def states(self) -> np.ndarray:
        """Rows in arrival order (a copy), shape (len, n_features)."""
        if self._x is None:
            return np.empty((0, self.n_features or 0))
        return self._x[self._order()]

    @property
    def q_values(self) -> np.ndarray:
        """Q-vectors in arrival order (a copy), shape (len, n_actions)."""
        if self._q is None:
            return np.empty((0, self.n_actions or 0))
        return self._q[self._order()]

    def clear(self) -> None:
        """Drop every row (memory stays allocated)."""
        self._start = 0
        self._size = 0

    def copy(self) -> "TransitionBuffer":
        new = TransitionBuffer(self.capacity, self.n_features, self.n_actions)
        if self._x is not None:
            new._x = self._x.copy()
            new._q = self._q.copy()
        new._start, new._size, new.n_seen = self._start, self._size, self.n_seen
        return new
