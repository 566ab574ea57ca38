"""Data-parallel training under ``torchrun`` (DDP): process group, rank, batch statistics.

``torchrun --nproc_per_node N -m exaug.cli train CONFIG`` starts N processes with RANK,
WORLD_SIZE and LOCAL_RANK in their environment; :func:`setup` joins them into one process
group (NCCL on CUDA, gloo on the CPU).  The global batch ``batch_size`` is split evenly, rank r
taking the r-th slice of every step's samples of the one seeded stream, so N processes train on
exactly the samples one process would (``trainer.train._StreamSampler``).

BatchNorm needs the statistics of the whole global batch for that equivalence; torch's
SyncBatchNorm runs on GPUs only, so :class:`GlobalBatchNorm2d` all-reduces the per-channel sums
(through autograd) on any device.  It is a ``BatchNorm2d`` (same parameters, buffers and
state-dict keys): checkpoints load into the plain policy.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup(device: str) -> tuple[Dist, str]:
    """Join the torchrun process group when WORLD_SIZE > 1; returns (Dist, this rank's device)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(), device
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    cuda = device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if cuda else "gloo")
    if cuda:
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    return Dist(rank, world, local), device


def teardown(d: Dist) -> None:
    if d.world > 1 and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def mean_over_ranks(x: torch.Tensor, d: Dist) -> torch.Tensor:
    """The mean of a scalar over the ranks (each rank's mean over equally many samples: the
    global batch's mean), for logging."""
    if d.world <= 1:
        return x
    y = x.detach().clone()
    dist.all_reduce(y)
    return y / d.world


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training statistics are those of the global batch over all ranks."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce  # only under torchrun with several processes

        n_local = torch.tensor([x.shape[0] * x.shape[2] * x.shape[3]], dtype=x.dtype, device=x.device)
        s = torch.cat([x.sum(dim=(0, 2, 3)), (x * x).sum(dim=(0, 2, 3)), n_local])
        s = all_reduce(s)  # differentiable: gradients flow to every rank's samples
        C = x.shape[1]
        n = s[2 * C]
        mean = s[:C] / n
        var = (s[C:2 * C] / n - mean * mean).clamp_min(0)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * (n / (n - 1).clamp_min(1)), alpha=m)
        y = (x - mean[None, :, None, None]) / torch.sqrt(var[None, :, None, None] + self.eps)
        if self.affine:
            y = y * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        return y


def convert_batchnorm(module: nn.Module) -> nn.Module:
    """Every BatchNorm2d of ``module`` (in place) as a :class:`GlobalBatchNorm2d` with its state."""
    for name, child in module.named_children():
        if type(child) is nn.BatchNorm2d:
            g = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine,
                                  child.track_running_stats).to(next(child.parameters(), child.running_mean).device)
            g.load_state_dict(child.state_dict())
            setattr(module, name, g)
        else:
            convert_batchnorm(child)
    return module
