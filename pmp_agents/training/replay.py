"""The replay memories of phase 1: named columns of detached float64 tensors, FIFO."""

from __future__ import annotations

import torch

__all__ = ["ReplayMemory"]


class ReplayMemory:
    """A FIFO memory of rows with named columns (``{"q": [B, n], "u": [B, m], ...}``).

    :param capacity: rows kept (the oldest go first).
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._cols: dict[str, torch.Tensor] = {}

    def __len__(self) -> int:
        return 0 if not self._cols else int(next(iter(self._cols.values())).shape[0])

    def push(self, **cols: torch.Tensor) -> int:
        """Append rows (every column the same length; the same names every time)."""
        sizes = {int(v.shape[0]) for v in cols.values()}
        if len(sizes) != 1:
            raise ValueError(
                f"columns of different lengths: { {k: v.shape for k, v in cols.items()} }"
            )
        if self._cols and set(cols) != set(self._cols):
            raise ValueError(
                f"columns {sorted(cols)} differ from the memory's {sorted(self._cols)}"
            )
        for name, value in cols.items():
            value = value.detach().reshape(value.shape[0], -1)
            old = self._cols.get(name)
            both = value if old is None else torch.cat([old, value])
            self._cols[name] = both[-self.capacity :]
        return sizes.pop()

    def column(self, name: str) -> torch.Tensor:
        return self._cols[name]

    def sample(self, size: int) -> dict[str, torch.Tensor]:
        """``size`` rows drawn uniformly with replacement (torch's global generator)."""
        idx = torch.randint(0, len(self), (min(int(size), len(self)),))
        return {name: value[idx] for name, value in self._cols.items()}
