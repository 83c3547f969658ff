"""The grouping of one PointConv layer (:class:`LayerGeometry`) and the sizes of its small nets.

Shared by the reference layers (:mod:`defgoal_sys.nets.pointconv`) and the inference path
(:mod:`defgoal_sys.nets.pointconv_fast`); coordinates are in the units of the cloud.
"""

from __future__ import annotations

import dataclasses

import torch

WEIGHT_NET_HIDDEN = (8, 8)
WEIGHT_NET_OUT = 16
DENSITY_NET_HIDDEN = (16, 8)


def index_rows(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Batched row lookup (``index_select`` on the flattened batch; faster than ``gather``).

    Args:
        values: ``(B, N, C)`` tensor.
        index: ``(B, ...)`` int64 indices into ``N``.

    Returns:
        ``(B, ..., C)`` tensor with ``result[b, ...] = values[b, index[b, ...]]``;
        differentiable w.r.t. ``values``.
    """
    batch_size, num_rows, channels = values.shape
    offsets = torch.arange(batch_size, device=index.device).mul_(num_rows)
    flat = (index + offsets.view(-1, *([1] * (index.ndim - 1)))).reshape(-1)
    rows = values.reshape(batch_size * num_rows, channels).index_select(0, flat)
    return rows.view(*index.shape, channels)


@dataclasses.dataclass(frozen=True)
class LayerGeometry:
    """Weight-independent grouping of one set-abstraction layer (no gradient).

    Attributes:
        new_xyz: ``(B, S, 3)`` centroids.
        centroid_index: ``(B, S)`` indices of the centroids in the input, or ``None`` when
            the centroids are all input points in order (or the group-all mean).
        neighbour_index: ``(B, S, K)`` kNN indices into the input, or ``None`` for
            group-all (the group is every input point in order).
        relative_xyz: ``(B, S, K, 3)`` neighbour minus centroid coordinates.
        density_input: ``(B, S, K, 1)`` inverse density over its group maximum, in (0, 1].
    """

    new_xyz: torch.Tensor
    centroid_index: torch.Tensor | None
    neighbour_index: torch.Tensor | None
    relative_xyz: torch.Tensor
    density_input: torch.Tensor

    def translated(self, offset: torch.Tensor) -> LayerGeometry:
        """The geometry of the same cloud moved by ``offset``.

        FPS, kNN groups, densities and relative coordinates depend only on differences of
        coordinates, so a translated cloud has the same ones (to float rounding) and only
        the centroids move.

        Args:
            offset: ``(B, 1, 3)`` translation (units of the coordinates).

        Returns:
            A new geometry with ``new_xyz + offset`` and every other field shared.
        """
        return dataclasses.replace(self, new_xyz=self.new_xyz + offset.to(self.new_xyz.dtype))
