"""The historical action memory bank: per sample, fixed capacity, three update strategies.

State is two tensors, so any batch size works and samples never interact: ``entries`` (B, C, D) and
``count`` (B,), the number of valid entries (the first ``count`` rows, oldest first). When a full bank
receives an entry:

- ``similarity`` (the paper): append, then average the most cosine-similar ADJACENT pair into one;
- ``fifo``: drop the oldest;
- ``random``: drop a uniformly drawn old entry (from the given generator), keep the new one.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from hgar_env.errors import UserError
from hgar_policy.diffusion import randint


class MemoryBank:
    """A batch of fixed-capacity banks of action-chunk embeddings, one per sample (the module docstring):
    ``insert`` one entry per sample, ``extend`` a sequence, ``reset`` some samples, ``mask`` the valid
    entries; IAAR attends over ``entries`` (B, C, D) where ``mask`` is True."""

    def __init__(self, batch: int, capacity: int, dim: int, strategy: str = "similarity",
                 device=None, dtype=torch.float32, generator=None):
        """``generator`` (the ``random`` strategy's draws): None, one ``torch.Generator``, or a list with one
        per sample, so that a sample's bank does not depend on the samples beside it."""
        if strategy not in ("similarity", "fifo", "random"):
            raise UserError(f"unknown bank strategy {strategy!r}; valid: similarity, fifo, random")
        self.capacity, self.strategy, self.generator = capacity, strategy, generator
        self.entries = torch.zeros(batch, capacity, dim, device=device, dtype=dtype)  # (B, C, D)
        self.count = torch.zeros(batch, dtype=torch.long, device=device)  # (B,)

    @property
    def mask(self) -> torch.Tensor:
        """(B, C) True where an entry is valid."""
        return torch.arange(self.capacity, device=self.count.device)[None] < self.count[:, None]

    def reset(self, which: torch.Tensor | None = None) -> None:
        """Empty the banks of the samples where ``which`` (B,) is True (all when None)."""
        if which is None:
            self.count.zero_()
            self.entries.zero_()
        else:
            self.count[which] = 0
            self.entries[which] = 0.0

    def insert(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> None:
        """Add one entry ``x`` (B, D) to each bank where ``valid`` (B,) is True."""
        B, C, _ = self.entries.shape
        x = x.to(self.entries.dtype)  # the bank stores float32, also under bf16 autocast
        valid = torch.ones(B, dtype=torch.bool, device=x.device) if valid is None else valid
        full = self.count >= C
        rows = torch.arange(B, device=x.device)
        # not full: write at position count
        appended = self.entries.clone()
        appended[rows, self.count.clamp(max=C - 1)] = x
        # full: C + 1 entries, remove one by the strategy
        grown = torch.cat([self.entries, x[:, None]], dim=1)  # (B, C + 1, D)
        if self.strategy == "similarity":
            sim = F.cosine_similarity(grown[:, :-1], grown[:, 1:], dim=-1)  # (B, C): pair (j, j + 1)
            j = sim.argmax(dim=1)  # (B,)
            merged = 0.5 * (grown[rows, j] + grown[rows, j + 1])  # (B, D)
            drop = j + 1
        elif self.strategy == "fifo":
            drop = torch.zeros(B, dtype=torch.long, device=x.device)
        else:
            drop = self._random_drop(valid).to(x.device)
        keep = torch.arange(C, device=x.device)[None] + (torch.arange(C, device=x.device)[None] >= drop[:, None]).long()
        reduced = grown.gather(1, keep[..., None].expand(-1, -1, grown.shape[-1]))  # (B, C, D)
        if self.strategy == "similarity":
            reduced[rows, j] = merged
        new = torch.where(full[:, None, None], reduced, appended)
        self.entries = torch.where(valid[:, None, None], new, self.entries)
        self.count = torch.where(valid & ~full, self.count + 1, self.count)

    def _random_drop(self, valid: torch.Tensor) -> torch.Tensor:
        """Which of the C + 1 entries each full bank drops under the ``random`` strategy: (B,)."""
        B, C = self.entries.shape[:2]
        g = self.generator
        if g is None or isinstance(g, torch.Generator):
            return randint(C, B, g)
        # one generator per sample, drawn from only where an entry goes in
        return torch.tensor([int(randint(C, 1, gi)) if v else 0 for gi, v in zip(g, valid.tolist())])

    def extend(self, x: torch.Tensor, valid: torch.Tensor) -> None:
        """Insert a sequence ``x`` (B, P, D), oldest first, where ``valid`` (B, P) is True; the valid
        entries of each sample must be its last ones (padding before an episode's start). Into an empty
        bank the first ``capacity`` entries go in at once; only the rest are inserted one by one."""
        B, P, D = x.shape
        if bool((self.count > 0).any()):
            for k in range(P):
                self.insert(x[:, k], valid[:, k])
            return
        n = valid.sum(1)  # (B,)
        # shift each sample's valid entries to the front: position i holds x[P - n + i]
        src = (P - n)[:, None] + torch.arange(P, device=x.device)[None]  # (B, P)
        seq = x.gather(1, src.clamp(max=P - 1)[..., None].expand(-1, -1, D))
        C = self.capacity
        direct = min(C, P)
        keep = torch.arange(direct, device=x.device)[None] < n[:, None]  # (B, direct)
        self.entries = torch.cat([torch.where(keep[..., None], seq[:, :direct], 0.0), self.entries[:, direct:]], dim=1)
        self.count = n.clamp(max=C)
        for k in range(C, P):
            self.insert(seq[:, k], k < n)

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        self.entries, self.count = state["entries"].clone(), state["count"].clone()

    @classmethod
    def from_state(cls, entries: torch.Tensor, count: torch.Tensor, strategy: str = "similarity") -> "MemoryBank":
        """The banks that a saved state holds: ``entries`` (B, C, D), stored as float32, and ``count`` (B,)
        or (B, 1) valid entries each (a chunk env's ``bank_entries`` and ``bank_count``, or rows of a live
        bank). The one way back from a bank's state."""
        bank = cls(entries.shape[0], entries.shape[1], entries.shape[2], strategy, device=entries.device)
        bank.load_state({"entries": entries.float(), "count": count.reshape(-1).long()})
        return bank
