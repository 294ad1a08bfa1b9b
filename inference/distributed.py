"""Data-parallel SVI with ``torch.distributed`` and ``DistributedDataParallel``, launched by ``torchrun``.

``torchrun --nproc_per_node N -m inference.svi --distributed [--device cuda] ...``

* Every rank holds the whole model; DDP broadcasts rank 0's parameters when a phase starts.
* A global batch is ``batch_size`` windows (or agents, phase 0) drawn by the same seeded permutation on
  every rank; rank ``r`` takes the ``r``-th contiguous slice of ``batch_size / N`` (:func:`shard`). Each
  rank's ELBO keeps the global subsampling scale (dataset size / its slice), so the average of the ranks'
  losses is the single-process ELBO of the global batch, and DDP's averaged gradient is its gradient.
  With the same random draws the result equals one process on the same global batch (``tests/test_distributed.py``
  checks it with every latent at its guide mean); with random draws each rank draws its own noise.
* Rank 0 validates and broadcasts the score, so early stopping and best-model selection agree; rank 0
  alone writes checkpoints (with every rank's RNG state, for ``--resume``), logs and the test outputs.
* CPU uses the ``gloo`` backend, CUDA ``nccl`` with one GPU per rank (``LOCAL_RANK``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as tdist
from torch import nn

from bnsp_pyro.errors import DataError


@dataclass(frozen=True)
class DistInfo:
    rank: int
    world: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0


_STATE: dict = {}


def current() -> DistInfo | None:
    """The process group of this run (None when not distributed)."""
    return _STATE.get("info")


def rank() -> int:
    info = current()
    return 0 if info is None else info.rank


def is_main() -> bool:
    return rank() == 0


def init(device: str = "cpu") -> DistInfo:
    """Join the process group ``torchrun`` describes in the environment (``RANK``, ``WORLD_SIZE``,
    ``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``)."""
    missing = [k for k in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise DataError(f"--distributed: {', '.join(missing)} not set; launch with "
                        "`torchrun --nproc_per_node N -m inference.svi --distributed ...`")
    local = int(os.environ.get("LOCAL_RANK", 0))
    if device == "cuda":
        if torch.cuda.device_count() <= local:
            raise DataError(f"--distributed --device cuda: rank needs GPU {local}, this node has "
                            f"{torch.cuda.device_count()}")
        torch.cuda.set_device(local)
        dev, backend = torch.device("cuda", local), "nccl"
    else:
        dev, backend = torch.device("cpu"), "gloo"
    if not tdist.is_initialized():
        tdist.init_process_group(backend)
    info = DistInfo(tdist.get_rank(), tdist.get_world_size(), local, dev)
    _STATE["info"] = info
    return info


def shutdown() -> None:
    if tdist.is_initialized():
        tdist.destroy_process_group()
    _STATE.pop("info", None)


def shard(idx: torch.Tensor) -> torch.Tensor:
    """This rank's contiguous slice of a global batch of indices (all of it when not distributed)."""
    info = current()
    if info is None or info.world == 1:
        return idx
    n = idx.shape[0]
    if n % info.world:
        raise DataError(f"--distributed: the batch of {n} does not split evenly over {info.world} processes; "
                        f"use a batch size divisible by {info.world}")
    per = n // info.world
    return idx[info.rank * per:(info.rank + 1) * per]


def barrier() -> None:
    if current() is not None:
        tdist.barrier()


def broadcast(obj):
    """Rank 0's ``obj`` on every rank (any picklable object)."""
    if current() is None:
        return obj
    box = [obj]
    tdist.broadcast_object_list(box, src=0)
    return box[0]


def all_gather(obj) -> list:
    if current() is None:
        return [obj]
    out = [None] * current().world
    tdist.all_gather_object(out, obj)
    return out


class _ELBOLoss(nn.Module):
    """``forward(*args)`` = the differentiable ELBO loss of ``model``/``guide`` on this rank's batch; holds
    the trained module so that DDP sees (and averages the gradients of) its parameters."""

    def __init__(self, module: nn.Module, model, guide, elbo):
        super().__init__()
        self.module = module
        self._fns = (model, guide, elbo)

    def forward(self, *args, **kwargs):
        model, guide, elbo = self._fns
        return elbo.differentiable_loss(model, guide, *args, **kwargs)


def ddp_loss_and_grads(module: nn.Module, model, guide, elbo):
    """A ``loss_and_grads`` for ``pyro.infer.SVI`` that runs the ELBO through DDP (gradients averaged over
    the ranks during backward). Call with every parameter this phase may train set to ``requires_grad``;
    groups frozen later (Algorithm 1's alternation) count as unused and keep ``grad = None``."""
    info = current()
    wrapped = nn.parallel.DistributedDataParallel(
        _ELBOLoss(module, model, guide, elbo), find_unused_parameters=True,
        device_ids=[info.local_rank] if info.device.type == "cuda" else None)

    def loss_and_grads(_model, _guide, *args, **kwargs):
        loss = wrapped(*args, **kwargs)
        loss.backward()
        total = loss.detach().clone()
        tdist.all_reduce(total)  # report the global batch's ELBO (the mean of the ranks' estimates)
        return float(total) / info.world

    return loss_and_grads
