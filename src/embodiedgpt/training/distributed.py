"""One process or many, the same code: `torchrun` sets RANK / WORLD_SIZE and each process takes its share of
every global batch. Gradients are summed over processes once per optimiser step (after all accumulation steps),
and the loss is normalised by the global number of answer tokens, so W processes compute exactly the update of one
process with the whole batch."""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Distributed:
    rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def all_sum(self, value: torch.Tensor) -> torch.Tensor:
        if self.world_size > 1:
            value = value.clone()
            dist.all_reduce(value, op=dist.ReduceOp.SUM)
        return value

    def sum_gradients(self, parameters: Iterable[torch.nn.Parameter], scale: float = 1.0) -> None:
        """Sum the gradients of all processes (times `scale`) in one flat buffer per dtype (a missing gradient
        counts as zero)."""
        if self.world_size == 1:
            return
        by_dtype: dict[torch.dtype, list[torch.nn.Parameter]] = {}
        for parameter in parameters:
            if parameter.grad is None:
                parameter.grad = torch.zeros_like(parameter)
            by_dtype.setdefault(parameter.grad.dtype, []).append(parameter)
        for group in by_dtype.values():
            flat = torch.cat([p.grad.reshape(-1) for p in group])  # type: ignore[union-attr]
            dist.all_reduce(flat, op=dist.ReduceOp.SUM)
            if scale != 1.0:
                flat *= scale
            offset = 0
            for p in group:
                size = p.numel()
                p.grad.copy_(flat[offset : offset + size].view_as(p))  # type: ignore[union-attr]
                offset += size

    def clip_grad_norm(self, parameters: Iterable[torch.nn.Parameter], max_norm: float) -> float:
        """Scale the gradients to a global L2 norm of at most `max_norm` (0: measure only); returns the norm before.
        FSDP gradients are shards (DTensors): their squares are summed over ranks, the rest counted once."""
        from torch.distributed.tensor import DTensor

        grads = [p.grad for p in parameters if p.grad is not None]
        shards = [g.to_local() for g in grads if isinstance(g, DTensor)]
        whole = [g for g in grads if not isinstance(g, DTensor)]
        norm = float((self.all_sum(_sum_of_squares(shards)) + _sum_of_squares(whole)).sqrt())
        if max_norm > 0 and norm > max_norm:
            torch._foreach_mul_(shards + whole, max_norm / (norm + 1e-6))
        return norm

    def barrier(self) -> None:
        if self.world_size > 1:
            dist.barrier()


def _sum_of_squares(tensors: list[torch.Tensor]) -> torch.Tensor:
    """Sum of squares of every element, in float64: per-tensor norms in one multi-tensor kernel per device."""
    if not tensors:
        return torch.zeros((), dtype=torch.float64)
    return torch.stack([n.double().cpu() for n in torch._foreach_norm(tensors)]).pow(2).sum()


def init_distributed() -> Distributed:
    """From torchrun's environment: gloo on CPU, NCCL on GPUs (one per local rank); a single process otherwise."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size == 1:
        return Distributed(device=torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank)
        device, backend = torch.device("cuda", local_rank), "nccl"
    else:
        device, backend = torch.device("cpu"), "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend)
    return Distributed(rank, world_size, device)


def shutdown_distributed() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()
