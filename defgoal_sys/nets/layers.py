"""Small building blocks: channels-last GroupNorm(1, C), Linear-GroupNorm-ReLU blocks and
seeded parameter initialisation that never touches torch's global RNG."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence

import torch
import torch.nn.functional as F
from torch import nn


class GroupNorm1(nn.GroupNorm):
    """``GroupNorm(1, C)`` for channels-last tensors ``(B, ..., C)``.

    Identical in value to ``nn.GroupNorm(1, C)`` applied to the channels-first permutation
    ``(B, C, ...)``: statistics over every non-batch element of one sample (biased
    variance, ``eps`` inside the square root), then a per-channel affine transform. Working
    channels-last lets every Linear layer act on the last dimension without permutes.
    """

    def __init__(self, num_channels: int, eps: float = 1e-5) -> None:
        super().__init__(1, num_channels, eps=eps)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Normalises ``(B, ..., C)`` features per sample.

        Args:
            features: ``(B, ..., C)`` tensor with ``C == num_channels``.

        Returns:
            ``(B, ..., C)`` normalised tensor.
        """
        normed = F.layer_norm(features, features.shape[1:], eps=self.eps)
        return torch.addcmul(self.bias, normed, self.weight)


class LinearNormReLU(nn.Module):
    """``Linear -> GroupNorm(1, C) -> ReLU`` on channels-last ``(B, ..., C_in)`` tensors
    (``Linear -> ReLU`` with ``norm=False``)."""

    def __init__(self, in_channels: int, out_channels: int, norm: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels)
        self.norm = GroupNorm1(out_channels) if norm else nn.Identity()

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Maps ``(B, ..., C_in)`` to ``(B, ..., C_out)``."""
        return F.relu(self.norm(self.linear(features)))


# Floor of a channel's standard deviation in :func:`channel_statistics`, as a share of the
# median channel's.
STD_FLOOR_FRACTION = 0.05


def channel_statistics(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and standard deviation of ``(S, C)`` samples, for standardising.

    The deviation is floored at ``STD_FLOOR_FRACTION`` of the median channel's (and at
    1e-6), so that a channel that is nearly constant on every sample is not amplified.

    Returns:
        ``(mean (C,), std (C,))`` float64.
    """
    values = values.double()
    std = values.std(dim=0)
    floor = max(float(std.median()) * STD_FLOOR_FRACTION, 1e-6)
    return values.mean(dim=0), std.clamp_min(floor)


def mlp_stack(in_channels: int, widths: Sequence[int], norm: bool = True) -> nn.Sequential:
    """A sequence of :class:`LinearNormReLU` blocks with the given output widths.

    Args:
        in_channels: Input channel count ``C_in``.
        widths: Output width of every block, e.g. ``(256, 256)``.
        norm: Whether each block normalises (``GroupNorm(1, C)``) before its ReLU.

    Returns:
        ``nn.Sequential`` mapping ``(B, ..., C_in)`` to ``(B, ..., widths[-1])`` (identity
        for empty ``widths``).
    """
    blocks = []
    for width in widths:
        blocks.append(LinearNormReLU(in_channels, width, norm))
        in_channels = width
    return nn.Sequential(*blocks)


@contextlib.contextmanager
def meta_construction() -> Iterator[None]:
    """Builds modules on the ``meta`` device so that construction draws no random numbers.

    Modules created inside hold shapeless-storage parameters; call
    :func:`materialise_and_initialise` on the root module afterwards.
    """
    with torch.device("meta"):
        yield


def materialise_and_initialise(module: nn.Module, seed: int) -> None:
    """Allocates a meta-built module on the CPU and initialises it from ``seed``.

    The scheme equals torch's defaults (Kaiming-uniform Linear weights with ``a=sqrt(5)``,
    uniform biases in ``+-1/sqrt(fan_in)``, GroupNorm weight 1 and bias 0) but draws from a
    private ``torch.Generator`` seeded with ``seed``, so two models built with the same seed
    are bit-identical and the global RNG is untouched.

    Args:
        module: Root module, possibly holding meta tensors.
        seed: Non-negative integer seed.
    """
    module.to_empty(device="cpu")
    generator = torch.Generator(device="cpu").manual_seed(seed)
    with torch.no_grad():
        for submodule in module.modules():
            if isinstance(submodule, nn.Linear):
                nn.init.kaiming_uniform_(submodule.weight, a=math.sqrt(5), generator=generator)
                if submodule.bias is not None:
                    bound = 1.0 / math.sqrt(submodule.in_features)
                    nn.init.uniform_(submodule.bias, -bound, bound, generator=generator)
            elif isinstance(submodule, nn.GroupNorm):
                nn.init.ones_(submodule.weight)
                nn.init.zeros_(submodule.bias)
    unhandled = [
        name
        for name, submodule in module.named_modules()
        if next(submodule.parameters(recurse=False), None) is not None
        and not isinstance(submodule, (nn.Linear, nn.GroupNorm))
    ]
    if unhandled:
        raise TypeError(f"materialise_and_initialise: no init rule for modules {unhandled}")


class PointwiseMLP(nn.Module):
    """``Linear -> GroupNorm(1, C) -> ReLU`` blocks on channels-first ``(B, C, L)`` tensors.

    Used for the small per-neighbour nets (weight net, density net) whose widths (1-16) make
    channels-last Linear layers inefficient; channels-first lets ``F.group_norm`` normalise
    and apply the affine transform in one pass.

    Args:
        in_channels: Input channel count ``C_in``.
        widths: Output width of every block.
    """

    def __init__(self, in_channels: int, widths: Sequence[int]) -> None:
        super().__init__()
        linears, norms = [], []
        for width in widths:
            linears.append(nn.Linear(in_channels, width))
            norms.append(nn.GroupNorm(1, width))
            in_channels = width
        self.linears = nn.ModuleList(linears)
        self.norms = nn.ModuleList(norms)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Maps ``(B, C_in, L)`` to ``(B, widths[-1], L)``."""
        batch_size = features.shape[0]
        for linear, norm in zip(self.linears, self.norms, strict=True):
            weight = linear.weight.expand(batch_size, -1, -1)
            features = torch.baddbmm(linear.bias.view(1, -1, 1), weight, features)
            features = F.group_norm(features, 1, norm.weight, norm.bias, norm.eps).relu_()
        return features
