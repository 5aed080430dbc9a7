"""Data-parallel training under ``torchrun``: the process group from the environment, and the DDP objective.

torchrun sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT in every process; with WORLD_SIZE > 1
``findernet train`` joins a process group (gloo on CPU, nccl on CUDA, one GPU per process: cuda:LOCAL_RANK),
each process trains on its share of every global batch, and DistributedDataParallel averages the gradients.
Without those variables (or with WORLD_SIZE 1) it is one process and nothing here communicates.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from torch import distributed as dist
from torch import nn
from torch.nn import functional as F

from findernet.errors import ConfigError


@dataclass(frozen=True)
class Ranks:
    """This process's place among the training processes (rank 0 writes the outputs and validates)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    def __post_init__(self):
        if self.world_size < 1 or not 0 <= self.rank < self.world_size or self.local_rank < 0:
            raise ConfigError(
                f"distributed: need 0 <= RANK < WORLD_SIZE and LOCAL_RANK >= 0, got RANK {self.rank}, "
                f"WORLD_SIZE {self.world_size}, LOCAL_RANK {self.local_rank}"
            )

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def share(self, batch_size: int) -> slice:
        """This rank's part of a global batch of ``batch_size`` items: the same global batch as one process."""
        if batch_size % self.world_size:
            raise ConfigError(
                f"distributed: the batch size ({batch_size}) is global and must be divisible by the "
                f"number of processes ({self.world_size})"
            )
        local = batch_size // self.world_size
        return slice(self.rank * local, (self.rank + 1) * local)


def ranks_from_env(environ: Mapping[str, str] = os.environ) -> Ranks:
    """The launcher's RANK / WORLD_SIZE / LOCAL_RANK (a single process when WORLD_SIZE is unset)."""
    if "WORLD_SIZE" not in environ:
        return Ranks()
    missing = [name for name in ("RANK", "MASTER_ADDR", "MASTER_PORT") if name not in environ]
    if int(environ["WORLD_SIZE"]) > 1 and missing:
        raise ConfigError(f"distributed: WORLD_SIZE is set but {', '.join(missing)} is not; launch with torchrun")
    try:
        return Ranks(int(environ.get("RANK", 0)), int(environ["WORLD_SIZE"]), int(environ.get("LOCAL_RANK", 0)))
    except ValueError as exc:
        raise ConfigError(f"distributed: RANK, WORLD_SIZE and LOCAL_RANK must be integers: {exc}") from exc


@contextmanager
def process_group(device: str) -> Iterator[tuple[Ranks, torch.device]]:
    """(ranks, this process's device); joins the launcher's process group for the block when there is one.

    A group the caller already initialized is used as it is (and left open).
    """
    device = torch.device(device)
    external = dist.is_available() and dist.is_initialized()
    if external:
        ranks = Ranks(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))
    else:
        ranks = ranks_from_env()
    owned = ranks.distributed and not external
    if owned and not dist.is_available():
        raise ConfigError("distributed: this torch build has no torch.distributed; train in one process")
    if ranks.distributed and device.type == "cuda":
        device = torch.device("cuda", ranks.local_rank)
        torch.cuda.set_device(device)
    if owned:
        dist.init_process_group(
            "nccl" if device.type == "cuda" else "gloo",
            init_method="env://",
            rank=ranks.rank,
            world_size=ranks.world_size,
        )
    try:
        yield ranks, device
    finally:
        if owned:
            dist.destroy_process_group()


def barrier(ranks: Ranks) -> None:
    """Wait until every process gets here (nothing to wait for in a single process)."""
    if ranks.distributed:
        dist.barrier()


@contextmanager
def main_first(ranks: Ranks) -> Iterator[None]:
    """Rank 0 runs the block first (it writes the caches), the other ranks after it (they read them)."""
    if not ranks.main:
        barrier(ranks)
    yield
    if ranks.main:
        barrier(ranks)


def mean_over_ranks(values: np.ndarray, ranks: Ranks) -> np.ndarray:
    """The mean of ``values`` over the processes (each rank's loss sums over equal shares of every batch)."""
    if not ranks.distributed:
        return values
    backend_device = "cuda" if dist.get_backend() == "nccl" else "cpu"
    tensor = torch.as_tensor(values, dtype=torch.float64, device=backend_device)
    dist.all_reduce(tensor)
    return tensor.cpu().numpy() / ranks.world_size


class TrainingObjective(nn.Module):
    """Triplet margin + weighted reconstruction loss of a batch, the step DistributedDataParallel wraps; with
    ``descriptor_weight`` > 0 also a triplet term on the global descriptors (squared L2 of the unit vectors,
    margin ``descriptor_margin``, divided by it), so that the candidate stage learns to rank places too;
    ``distance_only``: the latents come from the frozen autoencoder and only the triplet term is learned.

    Every term is a mean over the batch, so averaging the ranks' gradients of their equal shares gives the
    gradient of the global batch's loss, the same as one process (the model has GroupNorm, no BatchNorm).
    """

    def __init__(
        self,
        model: nn.Module,
        margin: float,
        recon_weight: float,
        descriptor_weight: float = 0.0,
        descriptor_margin: float = 0.02,
        distance_only: bool = False,
    ):
        super().__init__()
        self.model, self.margin, self.recon_weight = model, margin, recon_weight
        self.descriptor_weight, self.descriptor_margin = descriptor_weight, descriptor_margin
        self.distance_only = distance_only

    def forward(self, anchors: torch.Tensor, positives: torch.Tensor, negatives: torch.Tensor):
        """(loss, triplet loss, reconstruction loss) of the batch; the loss includes the descriptor term."""
        model = self.model
        dems = torch.cat([anchors, positives, negatives])
        if self.distance_only:  # the autoencoder is frozen: no reconstruction to learn
            with torch.no_grad():
                latents = model.encode(dems)
            recon = torch.zeros((), device=dems.device)
        else:
            latents = model.encode(dems)
            recon = F.mse_loss(model.decode(latents), dems) / model.config.height_scale**2
        la, lp, ln = latents.split(len(anchors))
        d_ap, d_an = model.distance(torch.cat([la, la]), torch.cat([lp, ln])).split(len(anchors))
        triplet = F.relu(d_ap - d_an + self.margin).mean()
        loss = triplet + self.recon_weight * recon
        if self.descriptor_weight > 0:
            da, dp, dn = model.global_descriptor(latents).split(len(anchors))
            gap = ((da - dp) ** 2).sum(1) - ((da - dn) ** 2).sum(1)
            hinge = F.relu(gap + self.descriptor_margin) / self.descriptor_margin
            loss = loss + self.descriptor_weight * hinge.mean()
        return loss, triplet, recon


def parallel(objective: TrainingObjective, ranks: Ranks, device: torch.device) -> nn.Module:
    """The objective wrapped in DistributedDataParallel when there are several processes (else unchanged).

    DDP broadcasts rank 0's weights and buffers on construction; the buffers are constant grids, not synced again.
    """
    if not ranks.distributed:
        return objective
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(
        objective, device_ids=[device.index] if device.type == "cuda" else None, forward_sync_buffers=False
    )
