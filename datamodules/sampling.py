"""The training order and its augmentation draws, as functions of (seed, epoch): exact resume.

A ``RandomSampler`` with a seeded generator draws each epoch's permutation from the generator's
running state. A run resumed mid-epoch restores the loader's position but not that state as the
uninterrupted run had it at the next epoch boundary, so the two runs part at the next epoch
(issue 29: a demo resumed at iteration 219 matched through the epoch that ended at 274 and
differed from 279 on). :class:`EpochShuffle` instead draws epoch ``e``'s permutation from a
generator seeded by ``mix_seed(seed, e)``: Lightning calls ``set_epoch(e)`` at every epoch start
and the sampler's own state (epoch, keys yielded) is saved with the loader's, so a resumed run
continues inside that permutation.

Loader workers: each key it yields is ``(index, sample_seed)`` with
``sample_seed = mix_seed(seed, epoch, index)``, and the Dataset draws that sample's augmentation
(photometric switches and values, GridMask) from a generator seeded by it. What a sample looks
like is then a function of (seed, epoch, sample), whichever worker loads it and whatever the
workers' base seeds are.

It is a ``DistributedSampler`` (rank ``r`` of ``R`` takes every R-th key of the padded
permutation, as torch's own), so Lightning does not wrap it again under DDP.
"""

from __future__ import annotations

from collections.abc import Iterator, Sized
from typing import Any

import torch
from torch.utils.data import DistributedSampler
from torchdata.stateful_dataloader.sampler import StatefulDistributedSampler

_MASK = 2**64 - 1


def mix_seed(*values: int) -> int:
    """A 63-bit seed from integers (splitmix64 over their sequence): neighbouring epochs, seeds
    and samples get unrelated streams (``seed + epoch`` would give seed 1's epoch 0 the order of
    seed 0's epoch 1)."""
    x = 0x9E3779B97F4A7C15
    for v in values:
        x = (x ^ (int(v) & _MASK)) * 0xBF58476D1CE4E5B9 & _MASK
        x ^= x >> 31
        x = x * 0x94D049BB133111EB & _MASK
        x ^= x >> 29
    return x >> 1


class _EpochPermutation(DistributedSampler):
    """Rank ``rank``'s share of epoch ``e``'s permutation, drawn from ``mix_seed(seed, e)``, as
    ``(index, mix_seed(seed, e, index))`` keys."""

    def permutation(self, epoch: int) -> list[int]:
        """Epoch ``epoch``'s order of all samples (before the ranks' split), ``[N]``."""
        g = torch.Generator().manual_seed(mix_seed(self.seed, epoch))
        return torch.randperm(len(self.dataset), generator=g).tolist()

    def __iter__(self) -> Iterator[tuple[int, int]]:
        order = self.permutation(self.epoch)
        pad = self.total_size - len(order)
        order += (order * (pad // max(len(order), 1) + 1))[:pad]  # as DistributedSampler pads
        mine = order[self.rank:self.total_size:self.num_replicas]
        return iter([(i, mix_seed(self.seed, self.epoch, i)) for i in mine])


class EpochShuffle(StatefulDistributedSampler, _EpochPermutation):
    """Rank ``rank``'s share of epoch ``e``'s permutation of ``range(len(dataset))``, drawn from
    ``mix_seed(seed, e)``; yields ``(index, mix_seed(seed, e, index))``.

    Its state (torchdata's ``Stateful``: the loader saves it in every checkpoint) is the epoch and
    the keys already yielded: the loader's iterator is created before Lightning's ``set_epoch``
    of a resumed epoch, so the epoch must come back with the position.

    Args:
        dataset: anything with a length.
        num_replicas, rank: DDP world size and this process's rank (1 and 0 on one device).
        seed: the run's data seed (``--data.seed``).
    """

    def __init__(self, dataset: Sized, num_replicas: int = 1, rank: int = 0, seed: int = 0) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed, drop_last=False)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "epoch": self.epoch}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.epoch = int(state_dict["epoch"])
        super().load_state_dict(state_dict)
