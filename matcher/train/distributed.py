"""Device and process set-up: the distributed context (torchrun's RANK / WORLD_SIZE / LOCAL_RANK,
NCCL on CUDA, gloo on CPU), reductions, and the end-of-run check that all ranks agree.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import torch
import torch.distributed as tdist
from torch import Tensor, nn

from endomix.errors import InputError
from endomix.features.device import resolve_device as one_device

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistContext:
    """This process's place in the run: rank, world size and device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """This rank's torch device by :func:`endomix.features.device.resolve_device` (``auto``, ``cpu`` or
    ``cuda``); on CUDA, GPU ``local_rank`` is selected."""
    if device not in ("auto", "cpu", "cuda"):
        raise InputError(f"--device must be auto, cpu or cuda, got {device!r}")
    if one_device(device) == "cuda":
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def init_distributed(device: str) -> DistContext:
    """Read torchrun's RANK/WORLD_SIZE/LOCAL_RANK; start NCCL (CUDA) or gloo (CPU) when there are several."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local)
    if world > 1 and not tdist.is_initialized():
        tdist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return DistContext(rank=rank, world_size=world, local_rank=local, device=dev)


def shutdown_distributed(ctx: DistContext) -> None:
    """Tear the process group down once every rank is done. Left to interpreter exit, gloo's threads
    can be destroyed while still joinable ("terminate called without an active exception", SIGABRT)."""
    if ctx.distributed and tdist.is_initialized():
        tdist.barrier()
        tdist.destroy_process_group()


def all_reduce_sum(t: Tensor, ctx: DistContext) -> Tensor:
    """Sum a tensor over ranks (in place; a no-op in a single process)."""
    if ctx.distributed:
        tdist.all_reduce(t, op=tdist.ReduceOp.SUM)
    return t


def parameter_fingerprint(model: nn.Module) -> Tensor:
    """(3,) float64 summary of every parameter (sum, sum of squares, position-weighted sum): equal
    parameters give bitwise-equal fingerprints."""
    acc = torch.zeros(3, dtype=torch.float64)
    for i, p in enumerate(model.parameters()):
        v = p.detach().double().cpu().flatten()
        acc += torch.stack([v.sum(), (v * v).sum(), (v * ((i % 7) + 1)).sum() / (1 + i)])
    return acc


def check_ranks_agree(model: nn.Module, dist: DistContext) -> None:
    """Raise if the ranks of a distributed run ended with different parameters (a broken sync)."""
    fp = parameter_fingerprint(model).to(dist.device)
    allfp = [torch.zeros_like(fp) for _ in range(dist.world_size)]
    tdist.all_gather(allfp, fp)
    if any(not torch.equal(allfp[0], f) for f in allfp[1:]):
        raise RuntimeError("the ranks ended with different parameters: gradient synchronisation failed")
    log.info("parameters identical on all %d ranks (fingerprint %.12g)", dist.world_size, float(allfp[0][0]))
