r"""Condition encoders shared by every family, as the paper demands for a fair comparison.

References:
    | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
"""

__all__ = ["ImageEncoder", "VectorEncoder", "make_encoder"]

import math

from torch import Tensor, nn

from zoo.models.batch_norm import GlobalBatchNorm2d


class VectorEncoder(nn.Sequential):
    r"""An MLP from standardised vector conditions :math:`(B, F)` to features :math:`(B, W)`.

    Arguments:
        in_features: Condition length :math:`F`.
        width: Hidden and output width :math:`W`.
        depth: Hidden layers.
    """

    def __init__(self, in_features: int, width: int = 128, depth: int = 3) -> None:
        layers: list[nn.Module] = []
        for index in range(depth):
            layers += [nn.Linear(in_features if index == 0 else width, width), nn.SiLU()]
        super().__init__(*layers)


class ImageEncoder(nn.Module):
    r"""Convolution / batch-norm / ReLU blocks, each halving the resolution, then a linear layer:
    from standardised images :math:`(B, H, W)` to features :math:`(B, W_f)`. The batch norm
    takes the moments of the global batch under ``torchrun`` (:class:`GlobalBatchNorm2d`).

    Arguments:
        shape: Image shape :math:`(H, W)`.
        width: Output width.
        depth: Blocks; channels double from 16 at each.
    """

    def __init__(self, shape: tuple[int, int], width: int = 128, depth: int = 3) -> None:
        super().__init__()
        blocks: list[nn.Module] = []
        channels, size = 1, list(shape)
        for index in range(depth):
            out = 16 * 2**index
            blocks += [
                nn.Conv2d(channels, out, 3, stride=2, padding=1),
                GlobalBatchNorm2d(out),
                nn.ReLU(),
            ]
            channels, size = out, [math.ceil(s / 2) for s in size]
        self.blocks = nn.Sequential(*blocks)
        self.head = nn.Sequential(
            nn.Flatten(), nn.Linear(channels * size[0] * size[1], width), nn.SiLU()
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.blocks(x.unsqueeze(1)))


def make_encoder(condition_shape: tuple[int, ...], width: int, depth: int) -> nn.Module:
    r"""The encoder for a condition shape: :class:`VectorEncoder` for ``(F,)``,
    :class:`ImageEncoder` for ``(H, W)``."""
    if len(condition_shape) == 1:
        return VectorEncoder(condition_shape[0], width, depth)
    if len(condition_shape) == 2:
        return ImageEncoder(condition_shape, width, depth)
    raise ValueError(f"conditions must be vectors or images, got shape {condition_shape}")
