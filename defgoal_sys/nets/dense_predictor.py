"""Dense grasp predictor: per-point segmentation of the current cloud into grasp regions.

Architecture: one PointConv encoder with **shared** weights encodes the current cloud
(keeping every level) and the goal cloud (global vector only). Feature propagation then
climbs back from the global level to every current point: at each step the coarser
level's features are interpolated onto the finer level's points (inverse squared-distance
weights over the 3 nearest coarser points; a single-point level is broadcast), concatenated
with the finer level's own features (the normalised coordinates at the input level) and
passed through a Linear + GroupNorm(1, C) + ReLU stack. The goal's global vector is
concatenated to the global level before propagation and again before the per-point head.
The goal is also propagated onto the current points: each current point gets the goal's
first-level features interpolated at its position and its offset to the interpolated goal
surface (interpolated goal coordinates minus its own), so the head can see *where* the goal
departs from the current shape. The head ends in a Linear layer giving ``num_classes``
logits per point.

Classes:

* single arm (2 classes): 0 background, 1 grasp region;
* bimanual (4 classes): 0 background, 1 arm-1 region only, 2 arm-2 region only, 3 in both
  arms' regions. The probability that a point belongs to arm 1's region is
  ``P(1) + P(3)``, for arm 2 ``P(2) + P(3)``.

Labels (:func:`grasp_labels`): a point is in arm ``a``'s region when it is among the
``grasp_neighbours`` (50) points nearest to the demonstrated grasp point of arm ``a``.

Inputs are normalised like DefGoalNet's (centre and isotropic scale of the current cloud);
the grasp point is read off the current cloud itself, so no de-normalisation is involved.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from defgoal_sys.constants import MANIPULATION_POINT_NEIGHBOURS, SERVO_CLOUD_SIZE
from defgoal_sys.nets.config import (
    ConfigDictMixin,
    PointConvLayerConfig,
    check_float,
    check_int,
    check_int_tuple,
    default_encoder_layers,
    scaled_encoder_layers,
    validate_encoder_layers,
)
from defgoal_sys.nets.errors import ConfigError, NetInputError
from defgoal_sys.nets.layers import (
    materialise_and_initialise,
    meta_construction,
    mlp_stack,
)
from defgoal_sys.nets.pointconv import PointConvEncoder
from defgoal_sys.nets.processor import (
    CloudNormalizer,
    downsample_indices,
    validate_raw_cloud,
)
from defgoal_sys.ops.errors import PointCloudError, check_points
from defgoal_sys.ops.knn import knn_gather, knn_points

GRASP_MODES = ("argmax", "weighted", "region")
INTERPOLATION_NEIGHBOURS = 3


@dataclasses.dataclass(frozen=True)
class DensePredictorConfig(ConfigDictMixin):
    """Dense predictor sizes and training hyper-parameters.

    Attributes:
        num_arms: 1 (2 classes) or 2 (4 classes, see the module docstring).
        num_points: Points per current and goal cloud ``N`` (1024 shipped).
        encoder_layers: PointConv layers of the shared encoder.
        propagation_mlps: One width tuple per encoder layer, applied from the coarsest
            level down to the input points.
        head_hidden: Hidden widths of the per-point head.
        grasp_neighbours: Points labelled per demonstrated grasp point (50).
        region_class_weight: Cross-entropy weight of the grasp-region classes (background
            1), or ``None`` for the balanced ``(N - K) / K``
            (:func:`balanced_class_weights`); regions are ~5% of the points.
        learning_rate: Adam learning rate.
        weight_decay: Adam weight decay.
        batch_size: Samples per training step.
        seed: Parameter-initialisation seed.
        grad_clip_norm: Max global gradient norm, or ``None``.
        grasp_selection: How :class:`GraspPipeline` reads the grasp point off the
            probabilities by default, one of :data:`GRASP_MODES`
            (:func:`select_grasp_points`); post-processing, not part of the network.
    """

    num_arms: int = 1
    num_points: int = SERVO_CLOUD_SIZE
    encoder_layers: tuple[PointConvLayerConfig, ...] = dataclasses.field(
        default_factory=default_encoder_layers
    )
    propagation_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 128), (128, 128))
    head_hidden: tuple[int, ...] = (128,)
    grasp_neighbours: int = MANIPULATION_POINT_NEIGHBOURS
    region_class_weight: float | None = None
    learning_rate: float = 1e-3
    weight_decay: float = 0.0
    batch_size: int = 8
    seed: int = 0
    grad_clip_norm: float | None = None
    grasp_selection: str = "argmax"

    _TUPLE_FIELDS: ClassVar[tuple[str, ...]] = ("head_hidden",)
    _LEGACY_DEFAULTS: ClassVar[dict[str, object]] = {"grasp_selection": "argmax"}

    def __post_init__(self) -> None:
        check_int(self.num_arms, "num_arms", minimum=1)
        if self.num_arms not in (1, 2):
            raise ConfigError(f"num_arms: expected 1 or 2, got {self.num_arms}")
        check_int(self.num_points, "num_points", minimum=1)
        validate_encoder_layers(self.encoder_layers, self.num_points)
        if not isinstance(self.propagation_mlps, tuple) or len(self.propagation_mlps) != len(
            self.encoder_layers
        ):
            raise ConfigError(
                f"propagation_mlps: expected a tuple of {len(self.encoder_layers)} width "
                f"tuples (one per encoder layer), got {self.propagation_mlps!r}"
            )
        for position, widths in enumerate(self.propagation_mlps):
            check_int_tuple(widths, f"propagation_mlps[{position}]")
        check_int_tuple(self.head_hidden, "head_hidden", allow_empty=True)
        check_int(self.grasp_neighbours, "grasp_neighbours", minimum=1)
        if self.grasp_neighbours > self.num_points:
            raise ConfigError(
                f"grasp_neighbours: expected <= num_points = {self.num_points}, got {self.grasp_neighbours}"
            )
        if self.region_class_weight is not None:
            check_float(self.region_class_weight, "region_class_weight", strictly_positive=True)
        check_float(self.learning_rate, "learning_rate", strictly_positive=True)
        check_float(self.weight_decay, "weight_decay", minimum=0.0)
        check_int(self.batch_size, "batch_size", minimum=1)
        check_int(self.seed, "seed", minimum=0)
        if self.grad_clip_norm is not None:
            check_float(self.grad_clip_norm, "grad_clip_norm", strictly_positive=True)
        if self.grasp_selection not in GRASP_MODES:
            raise ConfigError(f"grasp_selection: expected one of {GRASP_MODES}, got {self.grasp_selection!r}")

    def class_weights(self) -> torch.Tensor:
        """``(num_classes,)`` cross-entropy weights (background 1)."""
        if self.region_class_weight is None:
            return balanced_class_weights(self.num_classes, self.num_points, self.grasp_neighbours)
        weights = torch.full((self.num_classes,), float(self.region_class_weight))
        weights[0] = 1.0
        return weights

    @property
    def num_classes(self) -> int:
        """2 for one arm, 4 for two."""
        return 2 if self.num_arms == 1 else 4

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python dict (nested lists for ``propagation_mlps``)."""
        result = super().to_dict()
        result["propagation_mlps"] = [list(widths) for widths in self.propagation_mlps]
        return result

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DensePredictorConfig:
        """Inverse of :meth:`to_dict`.

        Raises:
            ConfigError: On missing/unknown keys or invalid values.
        """
        values = dict(data)
        mlps = values.get("propagation_mlps")
        if isinstance(mlps, (list, tuple)):
            values["propagation_mlps"] = tuple(
                tuple(widths) if isinstance(widths, (list, tuple)) else widths for widths in mlps
            )
        return super().from_dict(values)

    @classmethod
    def for_num_points(cls, num_points: int, **overrides: object) -> DensePredictorConfig:
        """A config whose encoder is scaled to ``num_points`` (for tests).

        Raises:
            ConfigError: On invalid values.
        """
        if "encoder_layers" in overrides:
            raise ConfigError("for_num_points: expected no encoder_layers override, got one")
        return cls(num_points=num_points, encoder_layers=scaled_encoder_layers(num_points), **overrides)


def interpolate_features(
    fine_xyz: torch.Tensor, coarse_xyz: torch.Tensor, coarse_features: torch.Tensor
) -> torch.Tensor:
    """Interpolates coarse-level features onto finer points.

    Args:
        fine_xyz: ``(B, N, 3)`` target points.
        coarse_xyz: ``(B, S, 3)`` points carrying features.
        coarse_features: ``(B, S, C)`` features.

    Returns:
        ``(B, N, C)``: broadcast when ``S == 1``, else the inverse squared-distance weighted
        mean over the ``min(3, S)`` nearest coarse points.
    """
    if coarse_xyz.shape[1] == 1:
        return coarse_features.expand(-1, fine_xyz.shape[1], -1)
    neighbours = min(INTERPOLATION_NEIGHBOURS, coarse_xyz.shape[1])
    with torch.no_grad():
        sq_dists, index = knn_points(fine_xyz, coarse_xyz, neighbours)
        weights = (sq_dists + 1e-8).reciprocal()
        weights = weights / weights.sum(dim=-1, keepdim=True)  # (B, N, k)
    gathered = knn_gather(coarse_features, index)  # (B, N, k, C)
    return (gathered * weights.unsqueeze(-1)).sum(dim=2)


class DensePredictor(nn.Module):
    """Per-point grasp-region classifier (see the module docstring).

    Args:
        config: Network configuration.
    """

    def __init__(self, config: DensePredictorConfig) -> None:
        super().__init__()
        if not isinstance(config, DensePredictorConfig):
            raise ConfigError(f"config: expected DensePredictorConfig, got {type(config).__name__}")
        self.config = config
        with meta_construction():
            self.encoder = PointConvEncoder(config.encoder_layers)
            level_channels = [3] + [layer.out_channels for layer in config.encoder_layers]
            goal_width = self.encoder.out_channels
            coarse_width = level_channels[-1] + goal_width
            propagation = []
            for level in range(len(config.encoder_layers) - 1, -1, -1):
                widths = config.propagation_mlps[len(config.encoder_layers) - 1 - level]
                propagation.append(mlp_stack(coarse_width + level_channels[level], widths))
                coarse_width = widths[-1]
            self.propagation = nn.ModuleList(propagation)
            head_width = coarse_width + goal_width + level_channels[1] + 3
            self.head = mlp_stack(head_width, config.head_hidden)
            last = config.head_hidden[-1] if config.head_hidden else head_width
            self.head_out = nn.Linear(last, config.num_classes)
        materialise_and_initialise(self, config.seed)

    def forward(self, current: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Per-point class logits for the current cloud.

        Args:
            current: ``(B, N, 3)`` float32 current clouds (normalised frame).
            goal: ``(B, N, 3)`` float32 goal clouds (same frame).

        Returns:
            ``(B, N, num_classes)`` logits.

        Raises:
            PointCloudError: On wrong shapes/dtypes or non-finite values.
        """
        for name, cloud in (("current", current), ("goal", goal)):
            check_points(cloud, name, expected_batch_size=current.shape[0] if name == "goal" else None)
            if cloud.shape[1] != self.config.num_points or cloud.dtype != torch.float32:
                raise PointCloudError(
                    f"{name}: expected (B, {self.config.num_points}, 3) float32, got "
                    f"{tuple(cloud.shape)} {cloud.dtype}"
                )
        levels = self.encoder.forward_levels(current)
        goal_levels = self.encoder.forward_levels(goal)
        goal_global = goal_levels[-1][1]  # (B, 1, C_g)
        goal_local = interpolate_features(current, *goal_levels[1])  # (B, N, C_1)
        goal_offset = interpolate_features(current, goal, goal) - current  # (B, N, 3)
        coarse_xyz, coarse_features = levels[-1]
        coarse_features = torch.cat([coarse_features, goal_global], dim=-1)
        for step, mlp in enumerate(self.propagation):
            fine_xyz, fine_features = levels[len(levels) - 2 - step]
            if fine_features is None:
                fine_features = fine_xyz
            interpolated = interpolate_features(fine_xyz, coarse_xyz, coarse_features)
            coarse_features = mlp(torch.cat([interpolated, fine_features], dim=-1))
            coarse_xyz = fine_xyz
        head_input = torch.cat(
            [coarse_features, goal_global.expand(-1, current.shape[1], -1), goal_local, goal_offset], dim=-1
        )
        return self.head_out(self.head(head_input))


def grasp_region_masks(cloud: torch.Tensor, grasp_points: torch.Tensor, num_neighbours: int) -> torch.Tensor:
    """Per-arm membership of every point in its grasp region.

    Args:
        cloud: ``(B, N, 3)`` clouds.
        grasp_points: ``(B, A, 3)`` demonstrated grasp points (same frame).
        num_neighbours: Region size per arm.

    Returns:
        ``(B, N, A)`` bool masks.
    """
    with torch.no_grad():
        _, index = knn_points(grasp_points.to(cloud.dtype), cloud, num_neighbours)  # (B, A, K)
        masks = torch.zeros(cloud.shape[0], grasp_points.shape[1], cloud.shape[1], dtype=torch.bool)
        masks.scatter_(2, index, True)
    return masks.transpose(1, 2)


def grasp_labels(cloud: torch.Tensor, grasp_points: torch.Tensor, num_neighbours: int) -> torch.Tensor:
    """Per-point class labels from demonstrated grasp points.

    Args:
        cloud: ``(B, N, 3)`` clouds.
        grasp_points: ``(B, A, 3)``, ``A`` in {1, 2}.
        num_neighbours: Region size per arm (50).

    Returns:
        ``(B, N)`` int64 labels: one arm 0/1; two arms 0 none, 1 arm 1, 2 arm 2, 3 both.

    Raises:
        NetInputError: If ``A`` is not 1 or 2.
    """
    if grasp_points.ndim != 3 or grasp_points.shape[1] not in (1, 2) or grasp_points.shape[2] != 3:
        raise NetInputError(f"grasp_points: expected (B, 1 or 2, 3), got {tuple(grasp_points.shape)}")
    masks = grasp_region_masks(cloud, grasp_points, num_neighbours).long()
    if grasp_points.shape[1] == 1:
        return masks[..., 0]
    return masks[..., 0] + 2 * masks[..., 1]


def arm_probabilities(logits: torch.Tensor, num_arms: int) -> torch.Tensor:
    """Probability that each point lies in each arm's grasp region.

    Args:
        logits: ``(B, N, num_classes)`` network output.
        num_arms: 1 or 2.

    Returns:
        ``(B, N, A)`` probabilities.
    """
    probabilities = logits.softmax(dim=-1)
    if num_arms == 1:
        return probabilities[..., 1:2]
    both = probabilities[..., 3]
    return torch.stack([probabilities[..., 1] + both, probabilities[..., 2] + both], dim=-1)


def dense_predictor_loss(
    logits: torch.Tensor, labels: torch.Tensor, class_weights: torch.Tensor | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """Per-point cross entropy (weighted mean over points).

    Args:
        logits: ``(B, N, num_classes)``.
        labels: ``(B, N)`` int64 labels.
        class_weights: ``(num_classes,)`` weights, or ``None`` for uniform.

    Returns:
        Scalar loss and floats ``loss``, ``accuracy`` (share of points classified right).
    """
    loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1), weight=class_weights)
    accuracy = (logits.argmax(dim=-1) == labels).float().mean()
    return loss, {"loss": float(loss.detach()), "accuracy": float(accuracy)}


def balanced_class_weights(num_classes: int, num_points: int, grasp_neighbours: int) -> torch.Tensor:
    """Class weights that give the grasp regions as much total weight as the background.

    A region holds ``grasp_neighbours`` of ``num_points`` points, so region classes get
    ``(N - K) / K`` and the background 1.

    Returns:
        ``(num_classes,)`` float32 weights.
    """
    weights = torch.full((num_classes,), (num_points - grasp_neighbours) / grasp_neighbours)
    weights[0] = 1.0
    return weights


def select_grasp_points(
    cloud: torch.Tensor, probabilities: torch.Tensor, mode: str, num_neighbours: int
) -> torch.Tensor:
    """Grasp point per arm from per-point probabilities.

    Args:
        cloud: ``(B, N, 3)`` cloud the probabilities refer to (any frame; the result is in
            the same frame).
        probabilities: ``(B, N, A)`` per-arm region probabilities.
        mode: ``"argmax"`` (the most probable point itself), ``"weighted"``
            (probability-weighted mean of the ``num_neighbours`` most probable points) or
            ``"region"`` (:func:`region_grasp_points`: the point whose region holds the
            most probability).
        num_neighbours: Points averaged in ``"weighted"`` mode; the region size in
            ``"region"`` mode (the labels' ``grasp_neighbours``).

    Returns:
        ``(B, A, 3)`` grasp points.

    Raises:
        NetInputError: On an unknown mode.
    """
    if mode not in GRASP_MODES:
        raise NetInputError(f"mode: expected one of {GRASP_MODES}, got {mode!r}")
    if mode == "region":
        return region_grasp_points(cloud, probabilities, num_neighbours)
    per_arm = probabilities.transpose(1, 2)  # (B, A, N)
    count = 1 if mode == "argmax" else min(num_neighbours, cloud.shape[1])
    top_probabilities, top_index = per_arm.topk(count, dim=-1)  # (B, A, count)
    points = knn_gather(cloud, top_index)  # (B, A, count, 3)
    weights = top_probabilities / top_probabilities.sum(dim=-1, keepdim=True).clamp_min(1e-12)
    return (points * weights.unsqueeze(-1)).sum(dim=2)


def region_grasp_points(cloud: torch.Tensor, probabilities: torch.Tensor, num_neighbours: int) -> torch.Tensor:
    """Grasp point per arm: the cloud point whose grasp region holds the most probability.

    A label region is the ``num_neighbours`` points nearest the demonstrated grasp
    (:func:`grasp_labels`), so the point whose own ``num_neighbours`` nearest points (itself
    included) have the largest summed probability is the one whose region best matches
    the predicted one. Unlike the argmax, which may be any point of a confidently predicted
    region (on the wrapping task's 1024-point clouds a half disc of about 2.4 cm radius at
    the tissue's edge), it is the region's centre; unlike the probability-weighted mean it
    stays on the cloud, and at an edge it is not pulled inward by the half disc's centroid.

    Args:
        cloud: ``(B, N, 3)`` cloud the probabilities refer to (any frame; the result is in
            the same frame).
        probabilities: ``(B, N, A)`` per-arm region probabilities.
        num_neighbours: Region size ``K`` (clipped to ``N``).

    Returns:
        ``(B, A, 3)`` grasp points, points of ``cloud``.
    """
    count = min(int(num_neighbours), cloud.shape[1])
    _, neighbours = knn_points(cloud, cloud, count)  # (B, N, K)
    best = knn_gather(probabilities, neighbours).sum(dim=2).argmax(dim=1)  # (B, N, K, A) -> (B, A)
    return knn_gather(cloud, best.unsqueeze(-1))[:, :, 0]


class GraspPipeline:
    """Dense predictor + processor: raw world-frame clouds in, grasp point(s) out.

    Args:
        model: A trained :class:`DensePredictor` (put in eval mode, not copied).
    """

    def __init__(self, model: DensePredictor) -> None:
        if not isinstance(model, DensePredictor):
            raise TypeError(f"model: expected DensePredictor, got {type(model).__name__}")
        self.model = model.eval()

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike[str]) -> GraspPipeline:
        """Loads a dense-predictor checkpoint.

        Raises:
            CheckpointError: If the file is not a valid dense-predictor checkpoint.
        """
        from defgoal_sys.nets.checkpoint import load_checkpoint

        model, _, _ = load_checkpoint(path, "dense_predictor")
        return cls(model)

    def probabilities(self, current_W: np.ndarray, goal_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-point grasp-region probabilities on the downsampled current cloud.

        Args:
            current_W: ``(M_c, 3)`` float32 current cloud, metres, world frame.
            goal_W: ``(M_g, 3)`` float32 goal cloud, metres, world frame.

        Returns:
            ``points_W (N, 3)`` float32 downsampled current cloud (metres) and
            ``probabilities (N, A)`` float32.

        Raises:
            PointCloudError: On invalid clouds.
        """
        num_points = self.model.config.num_points
        validate_raw_cloud(current_W, "current_W")
        validate_raw_cloud(goal_W, "goal_W")
        current = torch.from_numpy(current_W[downsample_indices(current_W, num_points)])[None]
        goal = torch.from_numpy(goal_W[downsample_indices(goal_W, num_points)])[None]
        normalizer = CloudNormalizer.from_current(current)
        if self.model.training:
            self.model.eval()
        with torch.inference_mode():
            logits = self.model(normalizer.normalize(current), normalizer.normalize(goal))
            probabilities = arm_probabilities(logits, self.model.config.num_arms)
        return current[0].numpy(), probabilities[0].numpy()

    def predict(self, current_W: np.ndarray, goal_W: np.ndarray, mode: str | None = None) -> np.ndarray:
        """Grasp point of every arm.

        Args:
            current_W: ``(M_c, 3)`` float32 current cloud, metres, world frame.
            goal_W: ``(M_g, 3)`` float32 goal cloud, metres, world frame.
            mode: ``"argmax"`` (most probable current point), ``"weighted"``
                (probability-weighted mean of the 50 most probable points) or
                ``"region"`` (the point whose 50-point region holds the most probability;
                :func:`select_grasp_points`); ``None``: the model's
                ``config.grasp_selection`` (what the checkpoint was trained to be read with).

        Returns:
            ``(A, 3)`` float64 grasp points, metres, world frame.

        Raises:
            PointCloudError: On invalid clouds.
            NetInputError: On an unknown mode.
        """
        if mode is None:
            mode = self.model.config.grasp_selection
        if mode not in GRASP_MODES:
            raise NetInputError(f"mode: expected one of {GRASP_MODES}, got {mode!r}")
        points_W, probabilities = self.probabilities(current_W, goal_W)
        selected = select_grasp_points(
            torch.from_numpy(points_W).double()[None],
            torch.from_numpy(probabilities).double()[None],
            mode,
            self.model.config.grasp_neighbours,
        )
        return selected[0].numpy()
