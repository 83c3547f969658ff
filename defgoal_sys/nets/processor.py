"""Pre- and post-processing kept outside the networks, and the DefGoalNet inference pipeline.

**Normalisation** (:class:`CloudNormalizer`). Every cloud of a sample is expressed in a frame
fixed by the sample's *current* object cloud ``P_c``:

* centre ``mu`` = mean of the current cloud's points (m, world frame);
* scale ``s`` = isotropic standard deviation of the current cloud,
  ``s = sqrt(mean_i |x_i - mu|^2 / 3)`` (m), i.e. the per-axis standard deviation pooled
  over the three axes, floored at ``min_scale_m``.

``normalize(x) = (x - mu) / s`` is applied to the current and the context cloud, and
``denormalize(y) = y * s + mu`` to the network output. Why the current cloud: it is the one
input that is always the object itself, so the goal is predicted relative to the object's
own position and size (a translated scene gives a translated goal, exactly as a
demonstration would). Why one isotropic scale rather than a per-axis std: a per-axis scale
would stretch thin tissue layers along their thin axis, distort angles, and change with the
object's orientation; one scalar keeps shapes and angles intact and makes the map a
similarity transform. The statistics are computed in float64; outputs keep the input's dtype,
so a float64 round trip is exact to float64 precision and a float32 one to float32 rounding.

**Downsampling** (:func:`downsample_cloud`). Raw clouds of any size ``M >= 1`` become exactly
``num_points`` points: ``M > num_points`` -> farthest point sampling starting at index 0;
``M == num_points`` -> unchanged (FPS would only reorder); ``M < num_points`` -> sampling
with replacement, deterministically: the FPS ordering of all ``M`` points repeated
cyclically (``order[i % M]``), so every point appears ``floor`` or ``ceil`` of
``num_points / M`` times and the earliest repeats are the most spread-out points. With
``any_start=True`` (:func:`downsample_indices`; the servo's per-step inference) the FPS is
exact from a start point the kernel picks instead of index 0
(:func:`~defgoal_sys.ops.farthest_point_sample.farthest_point_sample_any_start`, ~5x
faster for 2,048 -> 1,024 points): another equally spread subset of the same cloud.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import torch

from defgoal_sys.constants import CLOUD_SIZE
from defgoal_sys.nets.defgoalnet import DefGoalNet
from defgoal_sys.ops.errors import PointCloudError, check_points
from defgoal_sys.ops.farthest_point_sample import farthest_point_sample_any_start, farthest_point_sample_numpy

# Smallest scale (m) used for normalisation; a degenerate current cloud (e.g. a single
# point) would otherwise divide by zero.
MIN_SCALE_M = 1e-4


def validate_raw_cloud(cloud: object, name: str) -> np.ndarray:
    """Checks a raw world-frame cloud handed to a pipeline.

    Args:
        cloud: Candidate ``(M, 3)`` float32 NumPy array in metres, ``M >= 1``.
        name: Argument name for messages (e.g. ``"current_W"``).

    Returns:
        The same array (not copied).

    Raises:
        PointCloudError: If it is not a NumPy array, not ``(M, 3)``, not float32, empty or
            holds NaN/inf.
    """
    if not isinstance(cloud, np.ndarray):
        raise PointCloudError(f"{name}: expected a numpy.ndarray (M, 3) float32, got {type(cloud).__name__}")
    if cloud.dtype != np.float32:
        raise PointCloudError(f"{name}: expected dtype float32, got {cloud.dtype}")
    check_points(cloud, name, expected_batched=False, min_points=1)
    return cloud


def downsample_indices(cloud: np.ndarray, num_points: int, *, any_start: bool = False) -> np.ndarray:
    """Indices that turn an ``(M, 3)`` cloud into exactly ``num_points`` points.

    See the module docstring for the rule (FPS, identity, or cyclic FPS order).

    Args:
        cloud: ``(M, 3)`` float32 array, ``M >= 1`` (validated by the caller).
        num_points: Target size ``N >= 1``.
        any_start: For ``M > N``, exact FPS from a start the kernel picks (faster)
            instead of from index 0.

    Returns:
        ``(N,)`` int64 indices into ``M``.
    """
    size = cloud.shape[0]
    if size == num_points:
        return np.arange(size, dtype=np.int64)
    if size > num_points:
        if any_start:
            return farthest_point_sample_any_start(cloud, num_points)
        return farthest_point_sample_numpy(cloud, num_points)
    order = farthest_point_sample_numpy(cloud, size)
    return order[np.arange(num_points) % size]


def downsample_cloud(cloud: np.ndarray, num_points: int = CLOUD_SIZE) -> np.ndarray:
    """Downsamples (or resamples with replacement) a raw cloud to ``num_points`` points.

    Args:
        cloud: ``(M, 3)`` float32 array in metres, ``M >= 1``.
        num_points: Target size ``N`` (512 for DefGoalNet, 1024 for DeformerNet).

    Returns:
        ``(N, 3)`` float32 array (a new array).

    Raises:
        PointCloudError: On an invalid cloud.
    """
    validate_raw_cloud(cloud, "cloud")
    return cloud[downsample_indices(cloud, num_points)]


@dataclasses.dataclass(frozen=True)
class CloudNormalizer:
    """Similarity transform fixed by a batch of current clouds (see the module docstring).

    Attributes:
        centre: ``(B, 1, 3)`` float64 tensor, metres (mean of each current cloud).
        scale: ``(B, 1, 1)`` float64 tensor, metres (isotropic std, or the fixed scale
            when built with ``fixed_scale_m``).
    """

    centre: torch.Tensor
    scale: torch.Tensor

    @classmethod
    def from_current(
        cls,
        current: torch.Tensor,
        *,
        fixed_scale_m: float | None = None,
        min_scale_m: float = MIN_SCALE_M,
    ) -> CloudNormalizer:
        """Computes the transform from current clouds.

        Args:
            current: ``(B, N, 3)`` float tensor, metres, world frame.
            fixed_scale_m: If given, this scale (m) for every sample instead of the
                current cloud's std (DeformerNet: lengths keep a fixed metric unit, so the
                network can output millimetres).
            min_scale_m: Floor for the scale (m).

        Returns:
            The normaliser for those ``B`` samples.

        Raises:
            PointCloudError: On an invalid cloud.
        """
        check_points(current, "current")
        current64 = current.detach().to(torch.float64)
        centre = current64.mean(dim=1, keepdim=True)
        if fixed_scale_m is None:
            spread = (current64 - centre).square().sum(dim=-1).mean(dim=1) / 3.0
            scale = spread.sqrt().clamp_min(min_scale_m).view(-1, 1, 1)
        else:
            if not fixed_scale_m > 0:
                raise ValueError(f"fixed_scale_m: expected > 0, got {fixed_scale_m}")
            scale = torch.full((current.shape[0], 1, 1), float(fixed_scale_m), dtype=torch.float64)
        return cls(centre=centre, scale=scale)

    @property
    def batch_size(self) -> int:
        """Number of samples ``B``."""
        return self.centre.shape[0]

    def normalize(self, cloud: torch.Tensor) -> torch.Tensor:
        """World frame -> normalised frame.

        Args:
            cloud: ``(B, M, 3)`` float tensor in metres (any ``M``).

        Returns:
            ``(B, M, 3)`` tensor of the same dtype, ``(x - mu) / s`` (unitless).
        """
        self._check(cloud, "cloud")
        result = (cloud.to(torch.float64) - self.centre) / self.scale
        return result.to(cloud.dtype)

    def denormalize(self, cloud: torch.Tensor) -> torch.Tensor:
        """Normalised frame -> world frame (inverse of :meth:`normalize`).

        Args:
            cloud: ``(B, M, 3)`` float tensor in the normalised frame.

        Returns:
            ``(B, M, 3)`` tensor of the same dtype, ``y * s + mu`` in metres.
        """
        self._check(cloud, "cloud")
        result = cloud.to(torch.float64) * self.scale + self.centre
        return result.to(cloud.dtype)

    def select(self, index: torch.Tensor) -> CloudNormalizer:
        """Normaliser for a subset of samples.

        Args:
            index: ``(K,)`` int64 sample indices into ``B``.

        Returns:
            A normaliser with batch size ``K``.
        """
        return CloudNormalizer(centre=self.centre[index], scale=self.scale[index])

    def _check(self, cloud: torch.Tensor, name: str) -> None:
        check_points(cloud, name, expected_batch_size=self.batch_size)


def prepare_goal_inputs(
    current_W: np.ndarray, context_W: np.ndarray, num_points: int
) -> tuple[torch.Tensor, torch.Tensor, CloudNormalizer]:
    """Validation, downsampling and normalisation of one DefGoalNet input pair.

    Args:
        current_W: ``(M_c, 3)`` float32 object cloud, metres, world frame, ``M_c >= 1``.
        context_W: ``(M_t, 3)`` float32 context cloud, metres, world frame, ``M_t >= 1``.
        num_points: Network cloud size ``N``.

    Returns:
        ``current_n (1, N, 3)``, ``context_n (1, N, 3)`` float32 in the normalised frame
        and the normaliser (batch size 1).

    Raises:
        PointCloudError: On an invalid cloud.
    """
    validate_raw_cloud(current_W, "current_W")
    validate_raw_cloud(context_W, "context_W")
    current = torch.from_numpy(current_W[downsample_indices(current_W, num_points)]).unsqueeze(0)
    context = torch.from_numpy(context_W[downsample_indices(context_W, num_points)]).unsqueeze(0)
    normalizer = CloudNormalizer.from_current(current)
    return normalizer.normalize(current), normalizer.normalize(context), normalizer


class GoalPredictorPipeline:
    """DefGoalNet + processor: raw world-frame clouds in, world-frame goal cloud out.

    This is the object the Drake LeafSystem and the Zenoh goal service call. It owns the
    model (always in eval mode) and applies, per call: input validation, downsampling to
    ``num_points`` (FPS), normalisation by the current cloud, the network under
    ``torch.inference_mode()`` (no autograd at all), and de-normalisation.

    Args:
        model: A trained :class:`DefGoalNet` (moved to eval mode, not copied).
        num_threads: If given, ``torch.set_num_threads`` is called with it once here.
    """

    def __init__(self, model: DefGoalNet, *, num_threads: int | None = None) -> None:
        if not isinstance(model, DefGoalNet):
            raise TypeError(f"model: expected DefGoalNet, got {type(model).__name__}")
        self.model = model.eval()
        if num_threads is not None:
            torch.set_num_threads(num_threads)

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike[str], *, num_threads: int | None = None
    ) -> GoalPredictorPipeline:
        """Loads a DefGoalNet checkpoint (see :mod:`defgoal_sys.nets.checkpoint`).

        Raises:
            CheckpointError: If the file is not a valid DefGoalNet checkpoint.
        """
        from defgoal_sys.nets.checkpoint import load_checkpoint

        model, _, _ = load_checkpoint(path, "defgoalnet")
        return cls(model, num_threads=num_threads)

    @property
    def num_points(self) -> int:
        """Points per cloud ``N`` the network consumes and produces (512 shipped)."""
        return self.model.config.num_points

    def prepare(
        self, current_W: np.ndarray, context_W: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, CloudNormalizer]:
        """Validation, downsampling and normalisation (no network); see
        :func:`prepare_goal_inputs`."""
        return prepare_goal_inputs(current_W, context_W, self.num_points)

    def predict(self, current_W: np.ndarray, context_W: np.ndarray) -> np.ndarray:
        """Predicts the goal cloud.

        Args:
            current_W: ``(M_c, 3)`` float32 current object cloud, metres, world frame,
                ``M_c >= 1``.
            context_W: ``(M_t, 3)`` float32 context cloud, metres, world frame,
                ``M_t >= 1``.

        Returns:
            ``(N, 3)`` float32 goal cloud, metres, world frame (``N = 512`` shipped).

        Raises:
            PointCloudError: On an invalid cloud (type, shape, dtype, empty, NaN/inf).
        """
        current_n, context_n, normalizer = self.prepare(current_W, context_W)
        if self.model.training:
            self.model.eval()
        with torch.inference_mode():
            goal_n = self.model(current_n, context_n)
            goal_W = normalizer.denormalize(goal_n)
        return goal_W[0].numpy().astype(np.float32, copy=False)
