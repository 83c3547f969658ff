"""DeformerNet: (current cloud, goal cloud, manipulation points) -> end-effector pose delta.

Architecture: two PointConv encoder towers with separate weights. The current-cloud tower
takes ``num_arms`` extra per-point channels: channel ``a`` is 1 on the
``MANIPULATION_POINT_NEIGHBOURS`` (50) current points nearest to arm ``a``'s manipulation
point and 0 elsewhere. The goal tower sees bare coordinates. The towers' concatenated
vectors (with a short geometric summary, below) go through a head FC 512-256-128-64
(Linear + ReLU each) and a final Linear to ``9 * num_arms`` numbers: per arm a translation
(3) and a 6-D rotation (two 3-vectors, turned into a rotation matrix by Gram-Schmidt,
:func:`gram_schmidt_6d_to_matrix`).

Four parts keep the output tied to the inputs; without them the first networks answered
every input with one action (``docs/servo.md`` has the measurements). Each is a config
flag, and configs stored before the flags existed load with the first networks' values:

* ``head_norm=False``: the head's blocks are ``Linear -> ReLU``. With ``GroupNorm(1, C)``
  normalising each sample's head vector, training drove the output to one constant within
  ~50 steps: a component common to every input dominates the vector, and the
  normalisation maps every input to nearly the same unit vector;
* ``standardize_head_input``: the head input is standardised per channel with a mean and
  standard deviation measured on training samples before training starts
  (:meth:`DeformerNet.fit_head_input_statistics`; buffers saved with the weights and fixed
  afterwards, so a sample's output never depends on the rest of its batch);
* ``geometry_features``: the head also gets :func:`pair_geometry` (the goal's centroid and
  per-axis spread relative to the current cloud's, the flagged manipulation points' mean),
  in units of ``input_scale_m``;
* ``rotation_residual``: the 6-D rotation output is added to the identity's, so a fresh
  network predicts "no rotation" and the rotation term does not dominate the early loss;
* ``linear_skip``: the translation is a least-squares linear map of :func:`pair_geometry`
  (fitted on the training pairs before training, :meth:`DeformerNet.fit_linear_skip`,
  fixed afterwards) plus the head's output, so the head learns what the centroid map
  misses and a goal moved along any axis moves the action with it.
* ``patch_features`` (off by default): :func:`pair_geometry` also carries, per arm, the mean displacement
  from the flagged current points (the grasped patch), and from a patch four times wider,
  to their nearest goal points: a correspondence-free estimate of where the goal puts the
  grasped part of the layer. With two arms the centroids alone cannot say which arm moves
  how, so each arm also gets the change of the centroid and spread of its side of the
  cloud (the points nearer its grasp than the other's).

Action units and frames:

* network translation output: **millimetres, world frame** (the clouds are only centred on
  the current cloud's mean, never rotated or scaled, so directions and lengths are world
  ones); :class:`ServoPipeline` converts to **metres**;
* rotation: ``delta_R_W = R_WE_final * R_WE_current^T``, a world-frame rotation matrix;
* input clouds: centred on the current cloud's mean and divided by a *fixed* length
  ``input_scale_m`` (5 cm by default), never by a per-sample scale, so that the mm output
  stays tied to the metric size of the object while the network sees coordinates of order
  one (the kernel bandwidths 0.1/0.2/0.4 are in these units: 5/10/20 mm).

Loss (:func:`deformernet_loss`): MSE of the translation in mm^2 plus ``rotation_weight``
times the mean geodesic angle in radians between predicted and true rotations.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from typing import ClassVar, NamedTuple

import numpy as np
import torch
from torch import nn

from defgoal_sys.constants import MANIPULATION_POINT_NEIGHBOURS, SERVO_CLOUD_SIZE
from defgoal_sys.nets.config import (
    LR_SCHEDULES,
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
    channel_statistics,
    materialise_and_initialise,
    meta_construction,
    mlp_stack,
)
from defgoal_sys.nets.pointconv import LayerGeometry, PointConvEncoder
from defgoal_sys.nets.processor import (
    CloudNormalizer,
    downsample_indices,
    validate_raw_cloud,
)
from defgoal_sys.ops.errors import PointCloudError, check_points
from defgoal_sys.ops.knn import knn_points

MM_PER_M = 1000.0
# Per arm 3 numbers (the manipulation point), plus 6 per pair (goal centroid, spread).
PAIR_GEOMETRY_PER_PAIR = 6
PAIR_GEOMETRY_PER_ARM = 3
PATCH_FEATURES_PER_ARM = 6
# With two arms the patch features also say how each arm's side of the cloud changes.
SIDE_FEATURES_PER_ARM = 6
# The wider patch of pair_geometry(patch=True): this many times the flagged points.
PATCH_SCALE = 4
# The 6-D representation of the identity rotation (its first two columns).
IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
ROTATION_ANGLE_FLOOR_RAD = 0.02


@dataclasses.dataclass(frozen=True)
class DeformerNetConfig(ConfigDictMixin):
    """DeformerNet sizes and training hyper-parameters.

    Attributes:
        num_arms: 1 (single arm) or 2 (bimanual).
        num_points: Points per current and goal cloud ``N`` (1024 shipped).
        encoder_layers: PointConv layers of each tower.
        head_hidden: FC widths of the head (512-256-128-64).
        manipulation_neighbours: Current points flagged per manipulation point (50).
        input_scale_m: Fixed length (m) the centred clouds are divided by.
        translation_unit_mm: The head's raw translation outputs are multiplied by this
            (mm), so that unit-sized outputs of a freshly initialised head already span
            typical steps of a centimetre; the network's translation output is in mm.
        rotation_weight: Weight ``w`` of the geodesic-angle term (mm^2 per rad), or ``None``
            to calibrate it from the training labels so that the position term of a
            zero-translation prediction is 10x the rotation term of an identity prediction.
        learning_rate: Adam learning rate (3e-4: with 1e-3 the small synthetic sets often
            collapsed to a constant prediction for hundreds of steps).
        weight_decay: Adam weight decay.
        batch_size: Samples per training step.
        seed: Parameter-initialisation seed.
        grad_clip_norm: Max global gradient norm, or ``None``.
        geometry_features: Feed :func:`pair_geometry` to the head beside the encoders'
            vectors.
        standardize_head_input: Standardise the head input per channel with statistics
            fitted on training samples (:meth:`DeformerNet.fit_head_input_statistics`).
        rotation_residual: The 6-D rotation output is an offset from the identity's.
        linear_skip: Add a fixed least-squares linear map of :func:`pair_geometry` to the
            translation output (needs ``geometry_features``).
        patch_features: :func:`pair_geometry` includes each arm's patch displacements
            (needs ``geometry_features``; off by default: they lower the validation error
            but not the closed loop's, ``docs/servo.md``).
        lr_schedule: ``"constant"`` or ``"cosine"`` (decay from ``learning_rate`` to 1 % of
            it over the run's steps).
        head_norm: Whether the head's blocks normalise each sample's vector
            (``GroupNorm(1, C)``, the first networks) before their ReLU.
    """

    num_arms: int = 1
    num_points: int = SERVO_CLOUD_SIZE
    encoder_layers: tuple[PointConvLayerConfig, ...] = dataclasses.field(
        default_factory=default_encoder_layers
    )
    head_hidden: tuple[int, ...] = (512, 256, 128, 64)
    manipulation_neighbours: int = MANIPULATION_POINT_NEIGHBOURS
    input_scale_m: float = 0.05
    translation_unit_mm: float = 10.0
    rotation_weight: float | None = None
    learning_rate: float = 3e-4
    weight_decay: float = 0.0
    batch_size: int = 8
    seed: int = 0
    grad_clip_norm: float | None = None
    geometry_features: bool = True
    standardize_head_input: bool = True
    rotation_residual: bool = True
    linear_skip: bool = True
    patch_features: bool = False
    lr_schedule: str = "cosine"
    head_norm: bool = False

    _TUPLE_FIELDS = ("head_hidden",)
    # Values of fields added later, for configs stored before they existed (the first
    # DeformerNet checkpoints): the architecture those checkpoints were trained with.
    _LEGACY_DEFAULTS: ClassVar[dict[str, object]] = {
        "geometry_features": False, "standardize_head_input": False, "rotation_residual": False,
        "lr_schedule": "constant", "head_norm": True, "linear_skip": False, "patch_features": False,
    }

    def __post_init__(self) -> None:
        check_int(self.num_arms, "num_arms", minimum=1)
        if self.num_arms not in (1, 2):
            raise ConfigError(f"num_arms: expected 1 or 2, got {self.num_arms}")
        check_int(self.num_points, "num_points", minimum=1)
        validate_encoder_layers(self.encoder_layers, self.num_points)
        check_int_tuple(self.head_hidden, "head_hidden", allow_empty=True)
        check_int(self.manipulation_neighbours, "manipulation_neighbours", minimum=1)
        if self.manipulation_neighbours > self.num_points:
            raise ConfigError(
                f"manipulation_neighbours: expected <= num_points = {self.num_points}, got "
                f"{self.manipulation_neighbours}"
            )
        check_float(self.input_scale_m, "input_scale_m", strictly_positive=True)
        check_float(self.translation_unit_mm, "translation_unit_mm", strictly_positive=True)
        if self.rotation_weight is not None:
            check_float(self.rotation_weight, "rotation_weight", minimum=0.0)
        check_float(self.learning_rate, "learning_rate", strictly_positive=True)
        check_float(self.weight_decay, "weight_decay", minimum=0.0)
        check_int(self.batch_size, "batch_size", minimum=1)
        check_int(self.seed, "seed", minimum=0)
        if self.grad_clip_norm is not None:
            check_float(self.grad_clip_norm, "grad_clip_norm", strictly_positive=True)
        for name in ("geometry_features", "standardize_head_input", "rotation_residual", "head_norm", "linear_skip",
                     "patch_features"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name}: expected a bool, got {type(getattr(self, name)).__name__}")
        if self.linear_skip and not self.geometry_features:
            raise ConfigError("linear_skip: needs geometry_features=True (the map reads pair_geometry)")
        if self.patch_features and not self.geometry_features:
            raise ConfigError("patch_features: needs geometry_features=True (they are part of pair_geometry)")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"lr_schedule: expected one of {list(LR_SCHEDULES)}, got {self.lr_schedule!r}")

    @classmethod
    def for_num_points(cls, num_points: int, **overrides: object) -> DeformerNetConfig:
        """A config whose encoder is scaled to ``num_points`` (for tests).

        Raises:
            ConfigError: On invalid values.
        """
        if "encoder_layers" in overrides:
            raise ConfigError("for_num_points: expected no encoder_layers override, got one")
        return cls(num_points=num_points, encoder_layers=scaled_encoder_layers(num_points), **overrides)


class DeformerNetOutput(NamedTuple):
    """DeformerNet prediction for ``B`` samples and ``A`` arms.

    Attributes:
        translation_mm: ``(B, A, 3)`` end-effector translation delta, mm, world frame.
        rotation_6d: ``(B, A, 6)`` raw 6-D rotation (first two matrix columns, unnormalised).
        rotation: ``(B, A, 3, 3)`` rotation delta ``R_final R_current^T`` (world frame).
    """

    translation_mm: torch.Tensor
    rotation_6d: torch.Tensor
    rotation: torch.Tensor


def gram_schmidt_6d_to_matrix(six_d: torch.Tensor) -> torch.Tensor:
    """Turns 6-D rotation representations into rotation matrices by Gram-Schmidt.

    The input's first three numbers are the first column direction ``a1`` and the last three
    a second direction ``a2``: ``b1 = a1 / |a1|``, ``b2`` = ``a2`` minus its ``b1`` part,
    normalised, ``b3 = b1 x b2``; the result has columns ``[b1 b2 b3]`` (orthonormal,
    determinant +1).

    Args:
        six_d: ``(..., 6)`` float tensor with finite values.

    Returns:
        ``(..., 3, 3)`` rotation matrices, same dtype.

    Raises:
        NetInputError: If the last dimension is not 6 or values are not finite.
    """
    if not isinstance(six_d, torch.Tensor) or six_d.ndim < 1 or six_d.shape[-1] != 6:
        got = tuple(six_d.shape) if isinstance(six_d, torch.Tensor) else type(six_d).__name__
        raise NetInputError(f"six_d: expected a tensor of shape (..., 6), got {got}")
    if not bool(torch.isfinite(six_d).all()):
        raise NetInputError("six_d: expected finite values, got NaN or inf")
    eps = torch.finfo(six_d.dtype).eps
    first, second = six_d[..., :3], six_d[..., 3:]
    b1 = first / first.norm(dim=-1, keepdim=True).clamp_min(eps)
    second = second - (b1 * second).sum(dim=-1, keepdim=True) * b1
    b2 = second / second.norm(dim=-1, keepdim=True).clamp_min(eps)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def geodesic_angle(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """Rotation angle (radians) of ``first^T second`` for batches of rotation matrices.

    Uses ``atan2(|v|, trace - 1)`` with ``v`` the skew part's axis vector (``|v| = 2 sin``,
    ``trace - 1 = 2 cos``), which is accurate near 0 and pi; a tiny floor under the square
    root keeps the gradient finite at identical rotations.

    Args:
        first: ``(..., 3, 3)`` rotation matrices.
        second: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(...)`` angles in ``[0, pi]`` radians.
    """
    relative = first.transpose(-1, -2) @ second
    axis = torch.stack(
        [
            relative[..., 2, 1] - relative[..., 1, 2],
            relative[..., 0, 2] - relative[..., 2, 0],
            relative[..., 1, 0] - relative[..., 0, 1],
        ],
        dim=-1,
    )
    sin_twice = (axis.square().sum(-1) + 1e-12).sqrt()
    cos_twice = relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0
    return torch.atan2(sin_twice, cos_twice)


def manipulation_channels(
    cloud: torch.Tensor, manipulation_points: torch.Tensor, num_neighbours: int
) -> torch.Tensor:
    """Binary per-point flags marking the points nearest to each manipulation point.

    Args:
        cloud: ``(B, N, 3)`` float cloud.
        manipulation_points: ``(B, A, 3)`` manipulation points, same frame and dtype.
        num_neighbours: Points flagged per manipulation point (``<= N``).

    Returns:
        ``(B, N, A)`` tensor of ``cloud``'s dtype: 1 on the ``num_neighbours`` nearest
        points to manipulation point ``a`` in channel ``a``, else 0.
    """
    with torch.no_grad():
        _, index = knn_points(manipulation_points, cloud, num_neighbours)  # (B, A, K)
        flags = torch.zeros(cloud.shape[0], manipulation_points.shape[1], cloud.shape[1], dtype=cloud.dtype)
        flags.scatter_(2, index, 1.0)
    return flags.transpose(1, 2).contiguous()


def _patch_weights(current: torch.Tensor, centres: torch.Tensor, count: int) -> torch.Tensor:
    """``(B, N, A)`` weights averaging the ``count`` current points nearest each centre."""
    with torch.no_grad():
        _, index = knn_points(centres, current, min(count, current.shape[1]))  # (B, A, K)
        flags = torch.zeros(current.shape[0], centres.shape[1], current.shape[1], dtype=current.dtype)
        flags.scatter_(2, index, 1.0)
    return (flags / flags.sum(dim=2, keepdim=True)).transpose(1, 2)


def pair_geometry(
    current: torch.Tensor, goal: torch.Tensor, manipulation: torch.Tensor, *, patch: bool = False
) -> torch.Tensor:
    """A geometric summary of one (current, goal, manipulation points) sample per row.

    Args:
        current: ``(B, N, 3)`` current clouds (the network's frame: centred on the
            current cloud's mean, units of ``input_scale_m``).
        goal: ``(B, N, 3)`` goal clouds, same frame.
        manipulation: ``(B, N, A)`` manipulation-point flags (:func:`manipulation_channels`).
        patch: Append each arm's patch displacements.

    Returns:
        ``(B, 6 + 3 A)``, or with ``patch`` ``(B, 15)`` for one arm and ``(B, 6 + 15 A)``
        for more: goal centroid minus current centroid (3), goal minus current per-axis
        standard deviation (3), per arm the flagged current points' mean minus the current
        centroid (3 each); with ``patch`` then per arm the mean of (nearest goal point
        minus the point) over its ``K`` flagged current points (3 each), then over the
        ``PATCH_SCALE * K`` current points nearest their mean (3 each), and with two or
        more arms :func:`_side_change` of those means (6 each); all in the clouds' units.
    """
    centre = current.mean(dim=1)
    spread = goal.std(dim=1) - current.std(dim=1)
    weights = manipulation / manipulation.sum(dim=1, keepdim=True).clamp_min(1.0)
    grasped_mean = torch.einsum("bna,bnc->bac", weights, current)
    parts = [goal.mean(dim=1) - centre, spread, (grasped_mean - centre[:, None, :]).flatten(1)]
    if patch:
        with torch.no_grad():
            _, index = knn_points(current, goal, 1)  # (B, N, 1)
        displacement = torch.gather(goal, 1, index.expand(-1, -1, 3)) - current
        count = int(manipulation[0].sum(dim=0).max()) if manipulation.shape[0] else 1
        wide = _patch_weights(current, grasped_mean, PATCH_SCALE * max(count, 1))
        parts.append(torch.einsum("bna,bnc->bac", weights, displacement).flatten(1))
        parts.append(torch.einsum("bna,bnc->bac", wide, displacement).flatten(1))
        if manipulation.shape[2] > 1:
            parts.append(_side_change(current, goal, grasped_mean))
    return torch.cat(parts, dim=-1)


def _side_change(current: torch.Tensor, goal: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Per arm, how the cloud's part nearest that arm's grasp centre changes (``A >= 2``).

    Each cloud's points are split by their nearest centre of ``centres`` ``(B, A, 3)``.

    Returns:
        ``(B, 6 A)``: per arm the goal part's centroid minus the current part's (3), then
        the goal part's per-axis standard deviation minus the current part's (3).
    """
    def moments(cloud: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            nearest = torch.cdist(cloud, centres).argmin(dim=2)  # (B, N)
        member = torch.nn.functional.one_hot(nearest, centres.shape[1]).to(cloud.dtype)  # (B, N, A)
        share = member / member.sum(dim=1, keepdim=True).clamp_min(1.0)
        mean = torch.einsum("bna,bnc->bac", share, cloud)
        offset = cloud[:, :, None, :] - mean[:, None, :, :]  # (B, N, A, 3)
        spread = (torch.einsum("bna,bnac->bac", share, offset.square()) + 1e-12).sqrt()
        return mean, spread

    current_mean, current_spread = moments(current)
    goal_mean, goal_spread = moments(goal)
    return torch.cat([goal_mean - current_mean, goal_spread - current_spread], dim=-1).flatten(1)


class DeformerNet(nn.Module):
    """Shape-servo policy ``pi(P_c, P_g, p_m) = A`` (see the module docstring).

    Args:
        config: Network configuration.
    """

    def __init__(self, config: DeformerNetConfig) -> None:
        super().__init__()
        if not isinstance(config, DeformerNetConfig):
            raise ConfigError(f"config: expected DeformerNetConfig, got {type(config).__name__}")
        self.config = config
        with meta_construction():
            self.current_encoder = PointConvEncoder(config.encoder_layers, config.num_arms)
            self.goal_encoder = PointConvEncoder(config.encoder_layers)
            width = self.current_encoder.out_channels + self.goal_encoder.out_channels
            patch_per_arm = PATCH_FEATURES_PER_ARM + (SIDE_FEATURES_PER_ARM if config.num_arms > 1 else 0)
            geometry_width = (PAIR_GEOMETRY_PER_PAIR + PAIR_GEOMETRY_PER_ARM * config.num_arms
                              + (patch_per_arm * config.num_arms if config.patch_features else 0))
            if config.geometry_features:
                width += geometry_width
            self.head = mlp_stack(width, config.head_hidden, norm=config.head_norm)
            last = config.head_hidden[-1] if config.head_hidden else width
            self.head_out = nn.Linear(last, 9 * config.num_arms)
        materialise_and_initialise(self, config.seed)
        if config.standardize_head_input:
            self.register_buffer("head_input_mean", torch.zeros(width))
            self.register_buffer("head_input_std", torch.ones(width))
        if config.linear_skip:
            self.register_buffer("skip_weight_mm", torch.zeros(geometry_width, 3 * config.num_arms))
            self.register_buffer("skip_bias_mm", torch.zeros(3 * config.num_arms))
        self.register_buffer("rotation_offset", torch.tensor(
            IDENTITY_6D if config.rotation_residual else (0.0,) * 6), persistent=False)

    def pair_geometry(self, current: torch.Tensor, goal: torch.Tensor, manipulation: torch.Tensor) -> torch.Tensor:
        """:func:`pair_geometry` with this config's ``patch_features``; inputs as :meth:`forward`."""
        return pair_geometry(current, goal, manipulation.to(current.dtype), patch=self.config.patch_features)

    def head_input(
        self, current: torch.Tensor, goal: torch.Tensor, manipulation: torch.Tensor,
        goal_geometries: Sequence[LayerGeometry] | None = None,
    ) -> torch.Tensor:
        """The head's ``(B, D)`` input before standardisation (encoders' vectors, then
        :func:`pair_geometry` when ``geometry_features``); inputs as :meth:`forward`."""
        parts = [self.current_encoder(current, manipulation.to(current.dtype)),
                 self.goal_encoder(goal, geometries=goal_geometries)]
        if self.config.geometry_features:
            parts.append(self.pair_geometry(current, goal, manipulation))
        return torch.cat(parts, dim=-1)

    def fit_head_input_statistics(
        self, current: torch.Tensor, goal: torch.Tensor, manipulation: torch.Tensor, batch_size: int = 32
    ) -> None:
        """Sets the head-input standardisation from training samples (before training).

        Each channel's mean and standard deviation over the samples, the deviation floored
        (:func:`~defgoal_sys.nets.layers.channel_statistics`).

        Args:
            current, goal, manipulation: ``(S, N, 3)``, ``(S, N, 3)``, ``(S, N, A)``
                samples in the network's frame, ``S >= 2``.
            batch_size: Samples per forward pass.

        Raises:
            ConfigError: If the config does not standardise the head input.
            NetInputError: If fewer than two samples are given.
        """
        if not self.config.standardize_head_input:
            raise ConfigError("fit_head_input_statistics: the config has standardize_head_input=False")
        if current.shape[0] < 2:
            raise NetInputError(f"fit_head_input_statistics: expected >= 2 samples, got {current.shape[0]}")
        with torch.no_grad():
            inputs = torch.cat([
                self.head_input(current[i:i + batch_size], goal[i:i + batch_size], manipulation[i:i + batch_size])
                for i in range(0, current.shape[0], batch_size)])
            mean, std = channel_statistics(inputs)
            self.head_input_mean.copy_(mean)
            self.head_input_std.copy_(std)

    def fit_linear_skip(
        self, current: torch.Tensor, goal: torch.Tensor, manipulation: torch.Tensor,
        translation_mm: torch.Tensor, ridge: float = 1e-6,
    ) -> None:
        """Fits the translation's linear map of :func:`pair_geometry` (before training).

        Least squares with a bias and a small ridge term (``ridge`` times the trace of the
        features' Gram matrix over its size), in float64.

        Args:
            current, goal, manipulation: ``(S, N, 3)``, ``(S, N, 3)``, ``(S, N, A)``
                samples in the network's frame, ``S >= 2``.
            translation_mm: ``(S, A, 3)`` target translations, mm.
            ridge: Relative ridge weight.

        Raises:
            ConfigError: If the config has ``linear_skip=False``.
            NetInputError: On fewer than two samples or mismatched shapes.
        """
        if not self.config.linear_skip:
            raise ConfigError("fit_linear_skip: the config has linear_skip=False")
        count, num_arms = current.shape[0], self.config.num_arms
        if count < 2 or tuple(translation_mm.shape) != (count, num_arms, 3):
            raise NetInputError(
                f"fit_linear_skip: expected >= 2 samples and translation_mm of shape ({count}, {num_arms}, 3), "
                f"got {tuple(translation_mm.shape)}")
        with torch.no_grad():
            features = self.pair_geometry(current, goal, manipulation).double()
            design = torch.cat([features, torch.ones(count, 1, dtype=torch.float64)], dim=1)
            gram = design.T @ design
            gram = gram + ridge * torch.trace(gram) / gram.shape[0] * torch.eye(gram.shape[0], dtype=torch.float64)
            solution = torch.linalg.solve(gram, design.T @ translation_mm.reshape(count, -1).double())
            self.skip_weight_mm.copy_(solution[:-1])
            self.skip_bias_mm.copy_(solution[-1])

    def forward(
        self, current: torch.Tensor, goal: torch.Tensor, manipulation: torch.Tensor,
        goal_geometries: Sequence[LayerGeometry] | None = None,
    ) -> DeformerNetOutput:
        """Predicts per-arm pose deltas.

        Args:
            current: ``(B, N, 3)`` float32 current clouds (centred, in units of
                ``input_scale_m``).
            goal: ``(B, N, 3)`` float32 goal clouds (same frame).
            manipulation: ``(B, N, A)`` float32 manipulation-point flags
                (:func:`manipulation_channels`).
            goal_geometries: Optional groupings of ``goal`` for the goal encoder
                (:meth:`~defgoal_sys.nets.pointconv.PointConvEncoder.compute_geometries`;
                the servo pipeline reuses them while the goal is unchanged).

        Returns:
            :class:`DeformerNetOutput` with translation in mm.

        Raises:
            PointCloudError: On wrong cloud shapes/dtypes or non-finite values.
            NetInputError: On a wrong manipulation-channel tensor.
        """
        num_points, num_arms = self.config.num_points, self.config.num_arms
        for name, cloud in (("current", current), ("goal", goal)):
            check_points(cloud, name, expected_batch_size=current.shape[0] if name == "goal" else None)
            if cloud.shape[1] != num_points or cloud.dtype != torch.float32:
                raise PointCloudError(
                    f"{name}: expected (B, {num_points}, 3) float32, got {tuple(cloud.shape)} {cloud.dtype}"
                )
        expected = (current.shape[0], num_points, num_arms)
        if not isinstance(manipulation, torch.Tensor) or tuple(manipulation.shape) != expected:
            got = (
                tuple(manipulation.shape)
                if isinstance(manipulation, torch.Tensor)
                else type(manipulation).__name__
            )
            raise NetInputError(f"manipulation: expected shape {expected}, got {got}")
        features = self.head_input(current, goal, manipulation, goal_geometries)
        # linear_skip implies geometry_features: pair_geometry is the head input's last columns.
        geometry = features[:, -self.skip_weight_mm.shape[0]:] if self.config.linear_skip else None
        if self.config.standardize_head_input:
            features = (features - self.head_input_mean) / self.head_input_std
        raw = self.head_out(self.head(features)).view(-1, num_arms, 9)
        rotation_6d = raw[..., 3:] + self.rotation_offset
        translation_mm = raw[..., :3] * self.config.translation_unit_mm
        if geometry is not None:
            skip = geometry @ self.skip_weight_mm + self.skip_bias_mm
            translation_mm = translation_mm + skip.view(-1, num_arms, 3)
        return DeformerNetOutput(
            translation_mm=translation_mm,
            rotation_6d=rotation_6d,
            rotation=gram_schmidt_6d_to_matrix(rotation_6d),
        )


def deformernet_loss(
    output: DeformerNetOutput,
    target_translation_mm: torch.Tensor,
    target_rotation: torch.Tensor,
    rotation_weight: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """MSE(translation, mm^2) + ``rotation_weight`` * mean geodesic angle (rad).

    Args:
        output: Network output for ``B`` samples, ``A`` arms.
        target_translation_mm: ``(B, A, 3)`` true translation deltas, mm, world frame.
        target_rotation: ``(B, A, 3, 3)`` true rotation deltas.
        rotation_weight: Weight ``w`` (mm^2 per rad).

    Returns:
        Scalar loss and floats ``loss``, ``position_mse_mm2``, ``rotation_rad``.
    """
    position = (output.translation_mm - target_translation_mm).square().mean()
    rotation = geodesic_angle(output.rotation, target_rotation).mean()
    loss = position + rotation_weight * rotation
    parts = {
        "loss": float(loss.detach()),
        "position_mse_mm2": float(position.detach()),
        "rotation_rad": float(rotation.detach()),
    }
    return loss, parts


def calibrate_rotation_weight(translation_mm: torch.Tensor, rotation: torch.Tensor) -> float:
    """Rotation weight making the position term ~10x the rotation term at the start.

    ``w = MSE(0, t) / (10 * max(mean angle(I, R), ROTATION_ANGLE_FLOOR_RAD))``: the position
    loss of predicting no motion over ten times the rotation loss of predicting no rotation.
    The floor (0.02 rad) keeps labels that hardly rotate (the retraction paths hold the
    tool's orientation: 0.003 rad on average) from weighting the rotation term 10^4-10^5
    mm^2/rad. Falls back to 1.0 when the labels hold no rotation.

    Args:
        translation_mm: ``(S, A, 3)`` translation labels, mm.
        rotation: ``(S, A, 3, 3)`` rotation labels.

    Returns:
        The weight (mm^2 per rad), > 0.
    """
    position_term = float(translation_mm.double().square().mean())
    identity = torch.eye(3, dtype=torch.float64).expand_as(rotation)
    rotation_term = float(geodesic_angle(identity, rotation.double()).mean())
    if rotation_term <= 1e-5 or position_term <= 0.0:  # 1e-6 rad is the angle floor
        return 1.0
    return position_term / (10.0 * max(rotation_term, ROTATION_ANGLE_FLOOR_RAD))


def validate_manipulation_points(points: object, num_arms: int, name: str) -> np.ndarray:
    """Checks ``(num_arms, 3)`` float32/float64 finite manipulation points (metres).

    Returns:
        The points as float64.

    Raises:
        PointCloudError: On a wrong type, shape, dtype or non-finite value.
    """
    if not isinstance(points, np.ndarray) or points.dtype not in (np.float32, np.float64):
        got = points.dtype if isinstance(points, np.ndarray) else type(points).__name__
        raise PointCloudError(f"{name}: expected a numpy float32/float64 array, got {got}")
    if points.shape != (num_arms, 3):
        raise PointCloudError(f"{name}: expected shape ({num_arms}, 3), got {points.shape}")
    if not np.isfinite(points).all():
        raise PointCloudError(f"{name}: expected finite coordinates, got NaN or inf")
    return points.astype(np.float64)


class ServoPipeline:
    """DeformerNet + processor: raw world-frame inputs in, world-frame pose delta out.

    Per call: validation, downsampling of both clouds to ``num_points`` (FPS; the goal's is
    kept while the same goal comes again, see :meth:`_downsampled_goal`), centring on
    the current cloud's mean and division by ``input_scale_m``, manipulation-point flags, the network under
    ``torch.inference_mode()`` in eval mode, mm -> m conversion and a float64
    re-orthonormalisation of the rotation.

    Args:
        model: A trained :class:`DeformerNet` (put in eval mode, not copied).
        cache_goal: Keep the last goal's downsampling (default); ``False`` downsamples
            every call (the behaviour before the cache, for benchmarks).
        fast_downsampling: Downsample the current cloud (and a new goal) by exact FPS from
            a start the kernel picks (default; ~1 ms instead of ~4 ms for 2,048 -> 1,024
            points, see :func:`~defgoal_sys.nets.processor.downsample_indices`);
            ``False`` starts at index 0 like the training pairs (and as before).
    """

    def __init__(self, model: DeformerNet, *, cache_goal: bool = True, fast_downsampling: bool = True) -> None:
        if not isinstance(model, DeformerNet):
            raise TypeError(f"model: expected DeformerNet, got {type(model).__name__}")
        self.model = model.eval()
        self._cache_goal = bool(cache_goal)
        self._any_start = bool(fast_downsampling)
        # (copy of the last goal cloud, its downsampled points): the servo sends the same
        # goal every control step, so its FPS is done once per goal. One tuple, replaced
        # whole, so concurrent callers see either the old or the new pair.
        self._goal_cache: tuple[np.ndarray, np.ndarray] | None = None
        # (downsampled goal, its own mean (1, 1, 3) float64, the goal encoder's geometries
        # of the goal centred on that mean): the goal's FPS/kNN/density work, once per goal;
        # every step moves the centroids to its own centring (see _goal_geometries).
        self._geometry_cache: tuple[np.ndarray, torch.Tensor, list] | None = None

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike[str]) -> ServoPipeline:
        """Loads a DeformerNet checkpoint.

        Raises:
            CheckpointError: If the file is not a valid DeformerNet checkpoint.
        """
        from defgoal_sys.nets.checkpoint import load_checkpoint

        model, _, _ = load_checkpoint(path, "deformernet")
        return cls(model)

    @property
    def num_arms(self) -> int:
        """Number of arms ``A``."""
        return self.model.config.num_arms

    def prepare(
        self, current_W: np.ndarray, goal_W: np.ndarray, p_manip_W: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Validation, downsampling, centring and flags (no network).

        Returns:
            ``current (1, N, 3)``, ``goal (1, N, 3)`` float32 centred clouds (units of
            ``input_scale_m``) and ``flags (1, N, A)``.

        Raises:
            PointCloudError: On invalid inputs.
        """
        current_c, goal_c, flags, _, _ = self._prepare(current_W, goal_W, p_manip_W)
        return current_c, goal_c, flags

    def _prepare(self, current_W: np.ndarray, goal_W: np.ndarray, p_manip_W: np.ndarray):
        """:meth:`prepare`, plus the normaliser and the downsampled goal (world frame)."""
        num_points = self.model.config.num_points
        validate_raw_cloud(current_W, "current_W")
        validate_raw_cloud(goal_W, "goal_W")
        manip = validate_manipulation_points(p_manip_W, self.num_arms, "p_manip_W")
        current_index = downsample_indices(current_W, num_points, any_start=self._any_start)
        current = torch.from_numpy(current_W[current_index])[None]
        goal_sampled = self._downsampled_goal(goal_W, num_points)
        goal = torch.from_numpy(goal_sampled)[None]
        normalizer = CloudNormalizer.from_current(current, fixed_scale_m=self.model.config.input_scale_m)
        current_c = normalizer.normalize(current)
        manip_c = normalizer.normalize(torch.from_numpy(manip)[None]).to(torch.float32)
        flags = manipulation_channels(current_c, manip_c, self.model.config.manipulation_neighbours)
        return current_c, normalizer.normalize(goal), flags, normalizer, goal_sampled

    def _goal_geometries(self, goal_sampled: np.ndarray, goal_c: torch.Tensor, normalizer: CloudNormalizer):
        """The goal encoder's geometries of this step's centred goal (inference mode).

        Computed once per goal (while ``cache_goal``) from the goal centred on its own mean
        ``mu_g``, then moved by ``(mu_g - mu_now) / s`` to this step's centring (FPS, kNN and
        densities are translation invariant). The first step of a goal takes the same path
        as the later ones, so the action is a function of this call's inputs alone, bit for
        bit, whatever goals and clouds came before (an episode's result does not depend on
        the one run before it in the same process). The outputs agree with computing the
        geometries from ``goal_c`` to float rounding (``tests/nets/test_deformernet.py``).
        """
        if not self._cache_goal:
            return None
        cached = self._geometry_cache
        if cached is None or cached[0].shape != goal_sampled.shape or not np.array_equal(cached[0], goal_sampled):
            goal64 = torch.from_numpy(goal_sampled).to(torch.float64)[None]
            anchor = goal64.mean(dim=1, keepdim=True)
            own = ((goal64 - anchor) / normalizer.scale).to(goal_c.dtype)
            cached = (goal_sampled.copy(), anchor, self.model.goal_encoder.compute_geometries(own))
            self._geometry_cache = cached
        offset = ((cached[1] - normalizer.centre) / normalizer.scale).to(torch.float32)
        return [geometry.translated(offset) for geometry in cached[2]]

    def _downsampled_goal(self, goal_W: np.ndarray, num_points: int) -> np.ndarray:
        """``goal_W`` downsampled to ``num_points`` (FPS), reused while the goal is unchanged.

        The cache holds a copy and compares values (``np.array_equal``, microseconds for
        a 512-point goal against ~1-3 ms of FPS), so an edited or different goal array is
        always downsampled afresh; the result is the same as without the cache. Callers get
        their own copy.
        """
        if not self._cache_goal:
            return goal_W[downsample_indices(goal_W, num_points, any_start=self._any_start)]
        cached = self._goal_cache
        if cached is not None and cached[0].shape == goal_W.shape and np.array_equal(cached[0], goal_W):
            return cached[1].copy()
        sampled = goal_W[downsample_indices(goal_W, num_points, any_start=self._any_start)]
        self._goal_cache = (goal_W.copy(), sampled.copy())
        return sampled

    def predict(
        self, current_W: np.ndarray, goal_W: np.ndarray, p_manip_W: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicts the end-effector pose delta of every arm.

        Args:
            current_W: ``(M_c, 3)`` float32 current object cloud, metres, world frame.
            goal_W: ``(M_g, 3)`` float32 goal cloud, metres, world frame.
            p_manip_W: ``(A, 3)`` float32/float64 manipulation (grasp) points, metres.

        Returns:
            ``delta_p_W (A, 3)`` float64 translation in **metres**, world frame, and
            ``delta_R_W (A, 3, 3)`` float64 rotation matrices (orthonormal to float64
            precision, det +1), ``R_WE_next = delta_R_W @ R_WE``.

        Raises:
            PointCloudError: On invalid inputs.
        """
        current, goal, flags, normalizer, goal_sampled = self._prepare(current_W, goal_W, p_manip_W)
        if self.model.training:
            self.model.eval()
        with torch.inference_mode():
            geometries = self._goal_geometries(goal_sampled, goal, normalizer)
            output = self.model(current, goal, flags, goal_geometries=geometries)
        delta_p_W = output.translation_mm[0].double().numpy() / MM_PER_M
        rotation = gram_schmidt_6d_to_matrix(output.rotation_6d[0].double())
        return delta_p_W, rotation.numpy()
