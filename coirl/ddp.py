"""Plain DDP (no ``find_unused_parameters``) with strategies that train a subset of the parameters.

Every iteration does ONE backward of the sum of the active losses. Plain DDP needs every
trainable parameter to take part in it, so the module builds only what a loss reads (the
stochastic head only on the actor an RL loss reads, the waypoint attention only with a mask, the
critic only for the RL methods that read it). Iterations that train a subset (``interval``,
``two_stage``, RL off before ``rl_start_step``) touch the idle parameters with a zero-weighted
term and clear their gradients again before the optimiser step, so every rank, and a single
process, steps exactly the same parameters.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def reached_leaves(loss: Tensor) -> set[int]:
    """``id``s of the leaf tensors (parameters) into which ``loss``'s backward accumulates
    gradients: a walk over its autograd graph."""
    seen: set = set()
    stack = [loss.grad_fn]
    leaves: set[int] = set()
    while stack:
        fn = stack.pop()
        if fn is None or fn in seen:
            continue
        seen.add(fn)
        var = getattr(fn, "variable", None)  # AccumulateGrad nodes hold their leaf
        if var is not None:
            leaves.add(id(var))
        stack.extend(nxt for nxt, _ in fn.next_functions)
    return leaves


class IdleParameters:
    """The parameters of a module that a loss does not reach, cached per kind of loss.

    ``touch(module, total, kind)`` returns ``total + 0 * sum_p p.sum()`` over the idle parameters (so DDP
    sees them all) and the list of those parameters: the caller sets their ``grad`` back to None
    after the backward, so AdamW skips them exactly as in a single process. ``kind`` (the names
    of the iteration's loss parts) keys the cache: the same parts build the same graph (the walk
    costs tens of ms). :meth:`reset` drops the cache (after a callback built or dropped modules).
    """

    def __init__(self) -> None:
        self.cache: dict[tuple[str, ...], list[nn.Parameter]] = {}

    def reset(self) -> None:
        self.cache = {}

    def touch(self, module: nn.Module, total: Tensor, kind: tuple[str, ...] | None = None) -> tuple[Tensor, list[nn.Parameter]]:
        idle = self.cache.get(kind) if kind is not None else None
        if idle is None:
            reached = reached_leaves(total)
            idle = [p for p in module.parameters() if p.requires_grad and id(p) not in reached]
            if kind is not None:
                self.cache[kind] = idle
        if idle:
            total = total + 0.0 * torch.stack([p.sum() for p in idle]).sum()
        return total, idle
