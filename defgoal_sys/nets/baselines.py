"""Baselines every goal model must beat, and a predictor-agnostic evaluation helper.

Both baselines have the pipeline's interface, ``predict(current_W, context_W) -> goal_W``
(raw world-frame float32 clouds in, ``(N, 3)`` float32 metres out), and use the same
processor: downsampling to ``N`` and normalisation by the current cloud.

* :class:`MeanGoalBaseline` ignores both inputs' shapes and returns the mean training
  goal in the normalised frame, de-normalised with the test sample's normaliser. Point
  sets have no index correspondence across demonstrations (FPS orders them per cloud), so
  the mean is taken in the Chamfer sense: the ``N``-point set minimising the average
  Chamfer distance to all normalised training goals (a Frechet mean), found by Adam on
  minibatches starting from the medoid among the first 32 goals, its step size decayed
  to zero on a cosine over the run (with a constant step every point keeps jittering by
  about the step size, ~1 mm, which is a fifth of the hand task's goal error).
* :class:`NearestNeighbourDemoBaseline` returns the normalised goal of the training demo
  whose normalised context cloud is closest in Chamfer distance to the test sample's
  normalised context, moved into the test sample's world frame by de-normalisation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL, MEAN_GOAL_ITERATIONS
from defgoal_sys.models import GoalModel
from defgoal_sys.nets.config import check_float, check_int
from defgoal_sys.nets.datasets import GoalDataset, sample_indices
from defgoal_sys.nets.errors import NetInputError
from defgoal_sys.nets.processor import prepare_goal_inputs
from defgoal_sys.ops.chamfer import chamfer_distance

MEDOID_CANDIDATES = 32


def _num_points_of(train_data: Mapping[str, Any]) -> int:
    if not isinstance(train_data, Mapping) or BATCH_GOAL not in train_data:
        raise NetInputError(f"train_data: expected a dict with key {BATCH_GOAL!r}")
    shape = np.shape(train_data[BATCH_GOAL])
    if len(shape) != 3 or shape[2] != 3:
        raise NetInputError(f"train_data[{BATCH_GOAL!r}]: expected shape (S, N, 3), got {shape}")
    return int(shape[1])


def _medoid(goals: torch.Tensor) -> torch.Tensor:
    """The candidate goal (among the first 32) with least mean Chamfer to all goals.

    Args:
        goals: ``(S, N, 3)`` normalised goals.

    Returns:
        ``(N, 3)`` goal.
    """
    best_index, best_cost = 0, float("inf")
    for candidate in range(min(MEDOID_CANDIDATES, goals.shape[0])):
        repeated = goals[candidate].expand_as(goals)
        cost = float(chamfer_distance(repeated, goals).sum_sq_m2.mean())
        if cost < best_cost:
            best_index, best_cost = candidate, cost
    return goals[best_index].clone()


class MeanGoalBaseline:
    """Mean training goal (Chamfer-Frechet mean in the normalised frame).

    Args:
        mean_goal_n: ``(N, 3)`` float32 goal in the normalised frame.
    """

    def __init__(self, mean_goal_n: torch.Tensor) -> None:
        if not isinstance(mean_goal_n, torch.Tensor) or mean_goal_n.ndim != 2 or mean_goal_n.shape[1] != 3:
            raise NetInputError(
                "mean_goal_n: expected a (N, 3) tensor, got "
                f"{getattr(mean_goal_n, 'shape', type(mean_goal_n))}"
            )
        self.mean_goal_n = mean_goal_n.detach().to(torch.float32).clone()

    @property
    def num_points(self) -> int:
        """Output size ``N``."""
        return self.mean_goal_n.shape[0]

    @classmethod
    def fit(
        cls,
        train_data: Mapping[str, Any],
        *,
        iterations: int = MEAN_GOAL_ITERATIONS,
        learning_rate: float = 0.02,
        batch_size: int = 32,
        seed: int = 0,
        step_schedule: str = "cosine",
    ) -> MeanGoalBaseline:
        """Fits the mean goal.

        Args:
            train_data: ``BATCH_CURRENT``/``BATCH_CONTEXT``/``BATCH_GOAL`` -> ``(S, N, 3)``
                world-frame arrays, metres.
            iterations: Adam steps on the point set.
            learning_rate: Adam's first step size (normalised units), decayed to 0 on a
                cosine over ``iterations``.
            batch_size: Goals per step (all when ``S`` is smaller).
            seed: Minibatch-order seed.
            step_schedule: ``"cosine"`` (the step decays to 0 over ``iterations``) or
                ``"constant"`` (the fit before the decay, kept for comparing the two).

        Returns:
            The fitted baseline.

        Raises:
            NetInputError: On malformed data.
        """
        check_int(iterations, "iterations", minimum=0)
        check_float(learning_rate, "learning_rate", strictly_positive=True)
        check_int(batch_size, "batch_size", minimum=1)
        if step_schedule not in ("cosine", "constant"):
            raise NetInputError(f"step_schedule: expected 'cosine' or 'constant', got {step_schedule!r}")
        data = GoalDataset.from_arrays(train_data, _num_points_of(train_data), "train_data")
        goals = data.goal
        points = _medoid(goals).requires_grad_(True)
        optimizer = torch.optim.Adam([points], lr=learning_rate)
        generator = torch.Generator().manual_seed(seed)
        count = min(batch_size, len(data))
        for step in range(iterations):
            if step_schedule == "cosine":
                for group in optimizer.param_groups:
                    group["lr"] = learning_rate * 0.5 * (1.0 + math.cos(math.pi * step / iterations))
            index = sample_indices(len(data), count, generator)
            optimizer.zero_grad(set_to_none=True)
            loss = chamfer_distance(points.expand(count, -1, -1), goals[index]).sum_sq_m2.mean()
            loss.backward()
            optimizer.step()
        return cls(points.detach())

    def predict(self, current_W: np.ndarray, context_W: np.ndarray) -> np.ndarray:
        """The mean goal in the frame of ``current_W``.

        Args:
            current_W: ``(M_c, 3)`` float32 current cloud, metres, world frame.
            context_W: ``(M_t, 3)`` float32 context cloud (validated, otherwise unused).

        Returns:
            ``(N, 3)`` float32 goal, metres, world frame.

        Raises:
            PointCloudError: On invalid clouds.
        """
        _, _, normalizer = prepare_goal_inputs(current_W, context_W, self.num_points)
        return normalizer.denormalize(self.mean_goal_n.unsqueeze(0))[0].numpy()


class NearestNeighbourDemoBaseline:
    """Goal of the training demo with the closest normalised context (Chamfer).

    Args:
        contexts_n: ``(S, N, 3)`` normalised training contexts.
        goals_n: ``(S, N, 3)`` normalised training goals.
    """

    def __init__(self, contexts_n: torch.Tensor, goals_n: torch.Tensor) -> None:
        if contexts_n.ndim != 3 or contexts_n.shape != goals_n.shape:
            raise NetInputError(
                "contexts_n/goals_n: expected equal (S, N, 3) shapes, got "
                f"{tuple(contexts_n.shape)} and {tuple(goals_n.shape)}"
            )
        self.contexts_n = contexts_n.detach().to(torch.float32).clone()
        self.goals_n = goals_n.detach().to(torch.float32).clone()

    @property
    def num_points(self) -> int:
        """Output size ``N``."""
        return self.goals_n.shape[1]

    @classmethod
    def fit(cls, train_data: Mapping[str, Any]) -> NearestNeighbourDemoBaseline:
        """Stores the normalised training contexts and goals.

        Raises:
            NetInputError: On malformed data.
        """
        data = GoalDataset.from_arrays(train_data, _num_points_of(train_data), "train_data")
        return cls(data.context, data.goal)

    def nearest_demo(self, context_n: torch.Tensor) -> int:
        """Index of the training demo whose normalised context is closest.

        Args:
            context_n: ``(1, N, 3)`` normalised context.

        Returns:
            Demo index in ``[0, S)``.
        """
        repeated = context_n.expand(self.contexts_n.shape[0], -1, -1)
        return int(chamfer_distance(repeated, self.contexts_n).sum_sq_m2.argmin())

    def predict(self, current_W: np.ndarray, context_W: np.ndarray) -> np.ndarray:
        """The nearest demo's goal in the frame of ``current_W``.

        Args:
            current_W: ``(M_c, 3)`` float32 current cloud, metres, world frame.
            context_W: ``(M_t, 3)`` float32 context cloud, metres, world frame.

        Returns:
            ``(N, 3)`` float32 goal, metres, world frame.

        Raises:
            PointCloudError: On invalid clouds.
        """
        _, context_n, normalizer = prepare_goal_inputs(current_W, context_W, self.num_points)
        with torch.no_grad():
            demo = self.nearest_demo(context_n)
        return normalizer.denormalize(self.goals_n[demo].unsqueeze(0))[0].numpy()


def evaluate_goal_predictor(predictor: GoalModel, data: Mapping[str, Any]) -> dict[str, Any]:
    """Chamfer of a predictor's outputs against ground-truth goals, one sample at a time.

    Args:
        predictor: Pipeline or baseline with ``predict(current_W, context_W)``.
        data: ``BATCH_CURRENT``/``BATCH_CONTEXT``/``BATCH_GOAL`` -> ``(S, ., 3)`` arrays,
            metres, world frame.

    Returns:
        ``chamfer_m2`` and ``mean_nn_mm`` (means over samples; m^2 and mm) and the
        per-sample ``chamfer_m2_per_sample`` ``(S,)`` float64 array.

    Raises:
        NetInputError: On missing keys.
    """
    missing = [key for key in (BATCH_CURRENT, BATCH_CONTEXT, BATCH_GOAL) if key not in data]
    if missing:
        raise NetInputError(
            f"data: expected keys {[BATCH_CURRENT, BATCH_CONTEXT, BATCH_GOAL]}, missing {missing}"
        )
    chamfers, mean_nn = [], []
    for current, context, goal in zip(
        data[BATCH_CURRENT], data[BATCH_CONTEXT], data[BATCH_GOAL], strict=True
    ):
        predicted = predictor.predict(
            np.asarray(current, dtype=np.float32), np.asarray(context, dtype=np.float32)
        )
        distance = chamfer_distance(
            torch.from_numpy(predicted)[None], torch.as_tensor(np.asarray(goal, dtype=np.float32))[None]
        )
        chamfers.append(float(distance.sum_sq_m2[0]))
        mean_nn.append(float(distance.mean_nn_m[0]))
    return {
        "chamfer_m2": float(np.mean(chamfers)),
        "mean_nn_mm": float(np.mean(mean_nn)) * 1000.0,
        "chamfer_m2_per_sample": np.asarray(chamfers),
    }
