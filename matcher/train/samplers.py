"""Batch samplers of training: :class:`DomainBalancedBatchSampler` draws, for every slot of a batch, a
domain (uniformly or with configured weights) and then the next pair of that domain from a per-epoch
shuffle; every rank of a distributed run generates the same global batches and keeps its own slice
of each. :class:`ShardedSequentialSampler` splits validation pairs over ranks in order.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Literal

import numpy as np
import torch
from torch.utils.data import Sampler

from endomix.errors import InputError


def torch_seed(*parts: int) -> int:
    """A torch seed (63 bits) that is a pure function of ``parts`` (a run's seed, epoch, step, rank...)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint64)[0] >> 1)


class DomainBalancedBatchSampler(Sampler):
    """Global batches that balance domains; each rank yields its slice of every global batch.

    For every slot of a global batch of ``batch_size`` items, a domain is drawn (``mode="balanced"``:
    uniformly or with ``weights`` per domain; ``"proportional"``: pairs uniformly, so domains by
    size) and then the next pair of that domain from a per-domain shuffle that restarts when used
    up. Draws come from a ``torch.Generator`` seeded with ``(seed, epoch)``, so all ranks build the
    same batches; rank ``r`` of ``world_size`` keeps items ``[r*b, (r+1)*b)`` with
    ``b = batch_size // world_size``. Yields lists of ``(position, draw)`` keys for :class:`PairDataset`.
    """

    def __init__(
        self,
        domain_of: Sequence[int],
        batch_size: int,
        num_batches: int,
        seed: int = 0,
        weights: Sequence[float] | None = None,
        mode: Literal["balanced", "proportional"] = "balanced",
        rank: int = 0,
        world_size: int = 1,
    ):
        self.domain_of = np.asarray(domain_of, dtype=np.int64)
        if len(self.domain_of) == 0:
            raise InputError("no training pairs to sample from")
        if batch_size % world_size:
            raise InputError(
                f"batch size {batch_size} is not divisible by the {world_size} processes; "
                "choose a batch size that is a multiple of --nproc_per_node"
            )
        self.batch_size = int(batch_size)
        self.num_batches = int(num_batches)
        self.seed = int(seed)
        self.mode = mode
        self.rank, self.world_size = int(rank), int(world_size)
        n_dom = int(self.domain_of.max()) + 1
        self.members = [np.flatnonzero(self.domain_of == d) for d in range(n_dom)]
        w = np.ones(n_dom) if weights is None else np.asarray(weights, dtype=np.float64)
        if len(w) != n_dom:
            raise InputError(f"{len(w)} domain weights given for {n_dom} domains")
        w = np.where([len(m) > 0 for m in self.members], w, 0.0)
        if w.sum() <= 0:
            raise InputError(
                "every domain with training pairs has weight 0; give at least one a positive weight"
            )
        self.weights = torch.tensor(w / w.sum(), dtype=torch.float64)
        self.epoch = 0
        self.start_batch = 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        """Select the epoch, and skip its first ``start_batch`` batches (to resume mid-epoch)."""
        self.epoch, self.start_batch = int(epoch), int(start_batch)

    def __len__(self) -> int:
        return max(0, self.num_batches - self.start_batch)

    def global_batches(self) -> Iterator[list[tuple[int, int]]]:
        """Every global batch of the current epoch, as (position, draw) keys."""
        g = torch.Generator().manual_seed(torch_seed(self.seed, self.epoch, 0x5A4D))
        perms: list[torch.Tensor | None] = [None] * len(self.members)
        cursor = [0] * len(self.members)
        all_perm = None
        all_cursor = 0
        for b in range(self.num_batches):
            keys = []
            if self.mode == "balanced":
                doms = torch.multinomial(
                    self.weights, self.batch_size, replacement=True, generator=g
                ).tolist()
            for j in range(self.batch_size):
                if self.mode == "balanced":
                    d = doms[j]
                    if perms[d] is None or cursor[d] >= len(self.members[d]):
                        perms[d] = torch.randperm(len(self.members[d]), generator=g)
                        cursor[d] = 0
                    pos = int(self.members[d][int(perms[d][cursor[d]])])
                    cursor[d] += 1
                else:
                    if all_perm is None or all_cursor >= len(self.domain_of):
                        all_perm = torch.randperm(len(self.domain_of), generator=g)
                        all_cursor = 0
                    pos = int(all_perm[all_cursor])
                    all_cursor += 1
                keys.append((pos, b * self.batch_size + j))
            yield keys

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        per = self.batch_size // self.world_size
        lo = self.rank * per
        for b, keys in enumerate(self.global_batches()):
            if b < self.start_batch:
                continue
            yield keys[lo : lo + per]


class ShardedSequentialSampler(Sampler):
    """Validation batches: positions ``rank, rank + world_size, ...`` in order, ``batch_size`` at a time."""

    def __init__(self, n: int, batch_size: int, rank: int = 0, world_size: int = 1):
        self.positions = list(range(rank, n, world_size))
        self.batch_size = int(batch_size)

    def __len__(self) -> int:
        return (len(self.positions) + self.batch_size - 1) // self.batch_size

    def __iter__(self) -> Iterator[list[int]]:
        for i in range(0, len(self.positions), self.batch_size):
            yield self.positions[i : i + self.batch_size]
