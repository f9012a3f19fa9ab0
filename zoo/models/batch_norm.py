r"""Batch normalisation over the global batch of every process of a run.

Under ``torchrun`` each process holds a share of the global batch, and a plain batch norm would
normalise each share by its own moments: N processes would then compute something else than one
process on the whole batch. ``torch.nn.SyncBatchNorm`` joins the moments on accelerators only;
this one joins them with whatever backend the process group has, gloo on CPUs included.

References:
    | Batch Normalization (Ioffe et al., 2015)
    | MegDet: A Large Mini-Batch Object Detector (Peng et al., 2018), cross-GPU batch norm
"""

__all__ = ["GlobalBatchNorm2d"]

import torch
import torch.distributed as dist
import torch.distributed.nn.functional as distributed
from torch import Tensor, nn


class GlobalBatchNorm2d(nn.BatchNorm2d):
    r"""A :class:`torch.nn.BatchNorm2d` whose training moments are those of the global batch.

    In one process, or in evaluation mode, it is the plain batch norm. In training under a
    process group of several processes, the per-channel sums of the shares are summed over the
    processes, differentiably, so the output, the gradients and the running statistics are those
    of one process given the whole batch. Its parameters and buffers are the plain batch norm's,
    so checkpoints and exported graphs do not change.
    """

    def forward(self, x: Tensor) -> Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        channels = x.shape[1]
        wide = x.double()
        count = torch.tensor([x.numel() / channels], dtype=torch.float64)
        local = torch.cat([wide.sum((0, 2, 3)), wide.square().sum((0, 2, 3)), count])
        total = distributed.all_reduce(local)
        rows = total[-1]
        mean = total[:channels] / rows
        variance = (total[channels : 2 * channels] / rows - mean.square()).clamp_min(0.0)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                factor = (
                    1.0 / float(self.num_batches_tracked)
                    if self.momentum is None
                    else self.momentum
                )
                unbiased = variance * rows / (rows - 1).clamp_min(1.0)
                self.running_mean.mul_(1 - factor).add_(factor * mean.float())
                self.running_var.mul_(1 - factor).add_(factor * unbiased.float())
        shape = (1, channels, 1, 1)
        scale = torch.rsqrt(variance + self.eps).float().view(shape)
        y = (x - mean.float().view(shape)) * scale
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y
