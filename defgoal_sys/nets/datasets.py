"""Training samples of the three networks, validated and normalised once.

The training loops (:mod:`defgoal_sys.nets.training`) and the baselines
(:mod:`defgoal_sys.nets.baselines`) both read their samples through these classes. Inputs
are dicts of arrays keyed by the :mod:`defgoal_sys.constants` batch keys, world frame,
metres, already downsampled (FPS) to the network's ``num_points``:

* :class:`GoalDataset` (DefGoalNet): ``BATCH_CURRENT``, ``BATCH_CONTEXT``, ``BATCH_GOAL``,
  each ``(S, N, 3)``; every sample is normalised by its own current cloud (see
  :mod:`defgoal_sys.nets.processor`).
* :class:`ServoDataset` (DeformerNet): ``BATCH_CURRENT``, ``BATCH_GOAL`` ``(S, N, 3)``,
  ``BATCH_MANIPULATION_POINT`` ``(S, A, 3)``, ``BATCH_TRANSLATION`` ``(S, A, 3)`` in
  **metres** (stored in mm for the network), ``BATCH_ROTATION`` ``(S, A, 3, 3)``.
* :class:`GraspDataset` (dense predictor): ``BATCH_CURRENT``, ``BATCH_GOAL`` ``(S, N, 3)``
  and either ``BATCH_MANIPULATION_POINT`` ``(S, A, 3)`` (demonstrated grasp points; labels
  derived) or ``BATCH_GRASP_LABEL`` ``(S, N)`` int labels.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from defgoal_sys.constants import (
    BATCH_CONTEXT,
    BATCH_CURRENT,
    BATCH_GOAL,
    BATCH_GRASP_LABEL,
    BATCH_MANIPULATION_POINT,
    BATCH_ROTATION,
    BATCH_TRANSLATION,
)
from defgoal_sys.nets.deformernet import MM_PER_M, DeformerNetConfig, manipulation_channels
from defgoal_sys.nets.dense_predictor import DensePredictorConfig, grasp_labels
from defgoal_sys.nets.errors import NetInputError
from defgoal_sys.nets.processor import CloudNormalizer

Batch = dict[str, torch.Tensor]


def as_float_tensor(value: object, name: str, shape_tail: tuple[int, ...], count: int | None) -> torch.Tensor:
    """Converts an array to a float32 tensor after checking its shape and values.

    Args:
        value: NumPy array or tensor of shape ``(S, *shape_tail)``.
        name: Key name for messages.
        shape_tail: Required trailing shape.
        count: Required ``S`` (``None``: any ``S >= 1``).

    Returns:
        A float32 tensor (a copy; the caller's array is never modified).

    Raises:
        NetInputError: On a wrong type, shape, dtype or non-finite value.
    """
    if isinstance(value, np.ndarray):
        tensor = torch.from_numpy(np.array(value, copy=True))
    elif isinstance(value, torch.Tensor):
        tensor = value.detach().clone()
    else:
        raise NetInputError(f"{name}: expected a numpy array or tensor, got {type(value).__name__}")
    expected = ("S" if count is None else count, *shape_tail)
    if tensor.ndim != 1 + len(shape_tail) or tuple(tensor.shape[1:]) != shape_tail or tensor.shape[0] < 1:
        raise NetInputError(f"{name}: expected shape {expected}, got {tuple(tensor.shape)}")
    if count is not None and tensor.shape[0] != count:
        raise NetInputError(
            f"{name}: expected shape {expected} (same S as the other keys), got {tuple(tensor.shape)}"
        )
    if not tensor.is_floating_point():
        raise NetInputError(f"{name}: expected a float dtype, got {tensor.dtype}")
    if not bool(torch.isfinite(tensor).all()):
        raise NetInputError(f"{name}: expected finite values, got NaN or inf")
    return tensor.to(torch.float32)


def _require_keys(data: Mapping[str, Any], keys: tuple[str, ...], what: str) -> None:
    if not isinstance(data, Mapping):
        raise NetInputError(f"{what}: expected a dict of arrays, got {type(data).__name__}")
    missing = [key for key in keys if key not in data]
    if missing:
        raise NetInputError(f"{what}: expected keys {list(keys)}, missing {missing}")


@dataclasses.dataclass(frozen=True)
class GoalDataset:
    """DefGoalNet samples, normalised per sample by the current cloud.

    Attributes:
        current: ``(S, N, 3)`` normalised current clouds.
        context: ``(S, N, 3)`` normalised context clouds.
        goal: ``(S, N, 3)`` normalised goal clouds.
        goal_world: ``(S, N, 3)`` goal clouds in metres (for validation metrics).
        normalizer: Per-sample normaliser (batch size ``S``).
    """

    current: torch.Tensor
    context: torch.Tensor
    goal: torch.Tensor
    goal_world: torch.Tensor
    normalizer: CloudNormalizer

    @classmethod
    def from_arrays(cls, data: Mapping[str, Any], num_points: int, what: str = "data") -> GoalDataset:
        """Validates and normalises a dict of world-frame arrays.

        Args:
            data: ``BATCH_CURRENT``/``BATCH_CONTEXT``/``BATCH_GOAL`` -> ``(S, N, 3)``.
            num_points: Required ``N``.
            what: Name for messages.

        Raises:
            NetInputError: On missing keys, wrong shapes or non-finite values.
        """
        _require_keys(data, (BATCH_CURRENT, BATCH_CONTEXT, BATCH_GOAL), what)
        current = as_float_tensor(data[BATCH_CURRENT], f"{what}[{BATCH_CURRENT}]", (num_points, 3), None)
        count = current.shape[0]
        context = as_float_tensor(data[BATCH_CONTEXT], f"{what}[{BATCH_CONTEXT}]", (num_points, 3), count)
        goal = as_float_tensor(data[BATCH_GOAL], f"{what}[{BATCH_GOAL}]", (num_points, 3), count)
        normalizer = CloudNormalizer.from_current(current)
        return cls(
            current=normalizer.normalize(current),
            context=normalizer.normalize(context),
            goal=normalizer.normalize(goal),
            goal_world=goal,
            normalizer=normalizer,
        )

    def __len__(self) -> int:
        return self.current.shape[0]

    def batch(self, index: torch.Tensor) -> Batch:
        """Samples at ``index`` ``(K,)``: dict of ``(K, N, 3)`` normalised tensors."""
        return {
            BATCH_CURRENT: self.current[index],
            BATCH_CONTEXT: self.context[index],
            BATCH_GOAL: self.goal[index],
        }


@dataclasses.dataclass(frozen=True)
class ServoDataset:
    """DeformerNet samples, centred per sample on the current cloud's mean and divided by
    the fixed ``config.input_scale_m``.

    Attributes:
        current: ``(S, N, 3)`` centred, scaled current clouds.
        goal: ``(S, N, 3)`` centred, scaled goal clouds.
        flags: ``(S, N, A)`` manipulation-point flags.
        translation_mm: ``(S, A, 3)`` labels, mm.
        rotation: ``(S, A, 3, 3)`` labels.
    """

    current: torch.Tensor
    goal: torch.Tensor
    flags: torch.Tensor
    translation_mm: torch.Tensor
    rotation: torch.Tensor

    @classmethod
    def from_arrays(
        cls, data: Mapping[str, Any], config: DeformerNetConfig, what: str = "data"
    ) -> ServoDataset:
        """Validates, centres and flags a dict of world-frame arrays (see module docstring).

        Raises:
            NetInputError: On missing keys, wrong shapes or non-finite values.
        """
        keys = (BATCH_CURRENT, BATCH_GOAL, BATCH_MANIPULATION_POINT, BATCH_TRANSLATION, BATCH_ROTATION)
        _require_keys(data, keys, what)
        n, a = config.num_points, config.num_arms
        current = as_float_tensor(data[BATCH_CURRENT], f"{what}[{BATCH_CURRENT}]", (n, 3), None)
        count = current.shape[0]
        goal = as_float_tensor(data[BATCH_GOAL], f"{what}[{BATCH_GOAL}]", (n, 3), count)
        manip = as_float_tensor(
            data[BATCH_MANIPULATION_POINT], f"{what}[{BATCH_MANIPULATION_POINT}]", (a, 3), count
        )
        translation = as_float_tensor(data[BATCH_TRANSLATION], f"{what}[{BATCH_TRANSLATION}]", (a, 3), count)
        rotation = as_float_tensor(data[BATCH_ROTATION], f"{what}[{BATCH_ROTATION}]", (a, 3, 3), count)
        normalizer = CloudNormalizer.from_current(current, fixed_scale_m=config.input_scale_m)
        current_c = normalizer.normalize(current)
        flags = manipulation_channels(current_c, normalizer.normalize(manip), config.manipulation_neighbours)
        return cls(
            current=current_c,
            goal=normalizer.normalize(goal),
            flags=flags,
            translation_mm=translation * MM_PER_M,
            rotation=rotation,
        )

    def __len__(self) -> int:
        return self.current.shape[0]


@dataclasses.dataclass(frozen=True)
class GraspDataset:
    """Dense-predictor samples, normalised per sample by the current cloud.

    Attributes:
        current: ``(S, N, 3)`` normalised current clouds.
        goal: ``(S, N, 3)`` normalised goal clouds.
        labels: ``(S, N)`` int64 per-point classes.
        current_world: ``(S, N, 3)`` current clouds, metres.
        grasp_world: ``(S, A, 3)`` demonstrated grasp points in metres, or ``None`` when
            labels were given directly.
    """

    current: torch.Tensor
    goal: torch.Tensor
    labels: torch.Tensor
    current_world: torch.Tensor
    grasp_world: torch.Tensor | None

    @classmethod
    def from_arrays(
        cls, data: Mapping[str, Any], config: DensePredictorConfig, what: str = "data"
    ) -> GraspDataset:
        """Validates, normalises and labels a dict of world-frame arrays.

        Raises:
            NetInputError: On missing keys, wrong shapes, labels out of range or
                non-finite values.
        """
        _require_keys(data, (BATCH_CURRENT, BATCH_GOAL), what)
        n = config.num_points
        current = as_float_tensor(data[BATCH_CURRENT], f"{what}[{BATCH_CURRENT}]", (n, 3), None)
        count = current.shape[0]
        goal = as_float_tensor(data[BATCH_GOAL], f"{what}[{BATCH_GOAL}]", (n, 3), count)
        normalizer = CloudNormalizer.from_current(current)
        grasp_world = None
        if BATCH_MANIPULATION_POINT in data:
            grasp_world = as_float_tensor(
                data[BATCH_MANIPULATION_POINT],
                f"{what}[{BATCH_MANIPULATION_POINT}]",
                (config.num_arms, 3),
                count,
            )
            labels = grasp_labels(current, grasp_world, config.grasp_neighbours)
        elif BATCH_GRASP_LABEL in data:
            labels = _as_labels(
                data[BATCH_GRASP_LABEL], f"{what}[{BATCH_GRASP_LABEL}]", (count, n), config.num_classes
            )
        else:
            raise NetInputError(
                f"{what}: expected key {BATCH_MANIPULATION_POINT!r} or {BATCH_GRASP_LABEL!r}, got neither"
            )
        return cls(
            current=normalizer.normalize(current),
            goal=normalizer.normalize(goal),
            labels=labels,
            current_world=current,
            grasp_world=grasp_world,
        )

    def __len__(self) -> int:
        return self.current.shape[0]


def _as_labels(value: object, name: str, shape: tuple[int, int], num_classes: int) -> torch.Tensor:
    """Checks ``(S, N)`` integer labels in ``[0, num_classes)``; returns int64."""
    tensor = torch.as_tensor(np.asarray(value)) if not isinstance(value, torch.Tensor) else value.detach()
    if tuple(tensor.shape) != shape or tensor.is_floating_point() or tensor.dtype == torch.bool:
        raise NetInputError(
            f"{name}: expected integer labels of shape {shape}, got {tuple(tensor.shape)} {tensor.dtype}"
        )
    if tensor.numel() and (int(tensor.min()) < 0 or int(tensor.max()) >= num_classes):
        raise NetInputError(
            f"{name}: expected labels in [0, {num_classes}), got range "
            f"[{int(tensor.min())}, {int(tensor.max())}]"
        )
    return tensor.to(torch.int64).clone()


def sample_indices(num_samples: int, batch_size: int, generator: torch.Generator) -> torch.Tensor:
    """Minibatch indices: distinct samples when ``batch_size <= num_samples``, else with
    replacement.

    Returns:
        ``(batch_size,)`` int64 indices.
    """
    if batch_size <= num_samples:
        return torch.randperm(num_samples, generator=generator)[:batch_size]
    return torch.randint(num_samples, (batch_size,), generator=generator)
