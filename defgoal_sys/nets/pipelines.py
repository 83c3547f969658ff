"""Loading the goal, action and grasp-point pipelines for local inference.

The simulator's learned policy, the evaluations and the services all build their
pipelines here (each fits its interface in :mod:`defgoal_sys.models`).

Checkpoints live at ``<checkpoint_dir>/<task>_defgoalnet.pt`` (goal),
``<task>_deformernet.pt`` (action) and ``<task>_dense_predictor.pt`` (grasp point) and are
read with :func:`defgoal_sys.nets.checkpoint.load_checkpoint` (``weights_only=True``); a
file without a verifiable weights digest (schema version 1) is refused unless
``allow_unverified=True`` (the CLI's ``--allow-unverified``).
With ``allow_untrained=True`` a missing checkpoint is replaced by a real, randomly
initialised network built from ``seed`` (bit-identical for equal seeds): tests and
benchmarks use that; a served untrained model is logged as a warning.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

from defgoal_sys.constants import SERVICE_ACTION, SERVICE_GOAL, SERVICE_GRASP_POINT, SERVICES
from defgoal_sys.tasks.registry import TASK_NAMES, task_info

_LOG = logging.getLogger(__name__)

DEFAULT_CHECKPOINT_DIR = Path(__file__).resolve().parents[2] / "models" / "checkpoints"
CHECKPOINT_SUFFIXES = {
    SERVICE_GOAL: "defgoalnet",
    SERVICE_ACTION: "deformernet",
    SERVICE_GRASP_POINT: "dense_predictor",
}
# Checkpoint kind (defgoal_sys.nets.checkpoint.MODEL_KINDS) of each service's model.
CHECKPOINT_KINDS = dict(CHECKPOINT_SUFFIXES)


class ModelLoadError(ValueError):
    """A pipeline could not be built: missing or invalid checkpoint, or bad arguments."""


def checkpoint_path(task: str, service: str, checkpoint_dir: str | os.PathLike[str]) -> Path:
    """The checkpoint of one service: ``<checkpoint_dir>/<task>_<kind>.pt``.

    For a task that shares its policy (the hand-conditioned retraction: see
    :attr:`defgoal_sys.tasks.registry.TaskInfo.shares_policy_with`) the action and
    grasp-point services fall back to the shared task's checkpoint when the task's own
    is absent.
    """
    own = Path(checkpoint_dir) / f"{task}_{CHECKPOINT_SUFFIXES[service]}.pt"
    shared = task_info(task).shares_policy_with if task in TASK_NAMES else None
    if own.is_file() or shared is None or service == SERVICE_GOAL:
        return own
    return Path(checkpoint_dir) / f"{shared}_{CHECKPOINT_SUFFIXES[service]}.pt"


def load_pipelines(
    task: str,
    checkpoint_dir: str | os.PathLike[str] = DEFAULT_CHECKPOINT_DIR,
    *,
    services: Sequence[str] = SERVICES,
    allow_untrained: bool = False,
    untrained: bool = False,
    seed: int = 0,
    allow_unverified: bool = False,
) -> dict[str, object]:
    """Builds the pipeline of each requested service.

    Args:
        task: One of ``TASK_NAMES``.
        checkpoint_dir: Folder holding ``<task>_<kind>.pt`` checkpoints.
        services: Which of ``goal``, ``action``, ``grasp_point`` to load.
        allow_untrained: Build a randomly initialised network (from ``seed``) when a
            checkpoint is missing, instead of failing.
        untrained: Always build randomly initialised networks (checkpoints ignored).
        seed: Initialisation seed of untrained networks (>= 0).
        allow_unverified: Load schema-version-1 checkpoints (no weights digest, so a
            tampered file goes unnoticed) with a warning instead of refusing them.

    Returns:
        Service name -> pipeline with the ``predict`` signature of that service.

    Raises:
        ModelLoadError: On an unknown task or service, a bad seed, or a missing checkpoint
            without ``allow_untrained``. Invalid checkpoints raise the nets package's
            ``CheckpointError`` (a ``ValueError``) re-raised as :class:`ModelLoadError`.
    """
    if task not in TASK_NAMES:
        raise ModelLoadError(f"task: expected one of {TASK_NAMES}, got {task!r}")
    unknown = [service for service in services if service not in SERVICES]
    if unknown or not services:
        raise ModelLoadError(
            f"services: expected a non-empty subset of {SERVICES}, got {list(services)}"
        )
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ModelLoadError(f"seed: expected an int >= 0, got {seed!r}")
    pipelines: dict[str, object] = {}
    for service in services:
        path = checkpoint_path(task, service, checkpoint_dir)
        if untrained:
            pipelines[service] = build_untrained(task, service, seed)
            _LOG.warning(
                "%s/%s: serving an UNTRAINED network (seed %d) as requested", task, service, seed
            )
        elif path.is_file():
            pipelines[service] = _from_checkpoint(service, path, allow_unverified)
            _LOG.info("%s/%s: loaded %s", task, service, path)
        elif allow_untrained:
            pipelines[service] = build_untrained(task, service, seed)
            _LOG.warning(
                "%s/%s: no checkpoint at %s; serving an UNTRAINED network (seed %d)",
                task,
                service,
                path,
                seed,
            )
        else:
            raise ModelLoadError(
                f"{task}/{service}: expected a checkpoint at {path}, found none "
                "(train one, or pass --untrained for a randomly initialised network)"
            )
    return pipelines


def _pipeline_classes() -> dict[str, type]:
    """Service -> pipeline class (imported lazily: torch is slow to import)."""
    from defgoal_sys.nets.deformernet import ServoPipeline
    from defgoal_sys.nets.dense_predictor import GraspPipeline
    from defgoal_sys.nets.processor import GoalPredictorPipeline

    return {
        SERVICE_GOAL: GoalPredictorPipeline,
        SERVICE_ACTION: ServoPipeline,
        SERVICE_GRASP_POINT: GraspPipeline,
    }


def _from_checkpoint(service: str, path: Path, allow_unverified: bool = False) -> object:
    """The pipeline around the checkpoint's model (what ``<Pipeline>.from_checkpoint`` does,
    with the ``allow_unverified`` choice passed to the loader)."""
    from defgoal_sys.nets.checkpoint import load_checkpoint

    try:
        model, _config, _extra = load_checkpoint(
            path, CHECKPOINT_KINDS[service], allow_unverified=allow_unverified
        )
    except ValueError as error:  # CheckpointError and ConfigError are ValueErrors
        raise ModelLoadError(f"{service}: invalid checkpoint {path}: {error}") from error
    return _pipeline_classes()[service](model)


def build_untrained(task: str, service: str, seed: int = 0) -> object:
    """A real, randomly initialised pipeline for ``service`` of ``task`` (shipped sizes).

    Args:
        task: One of ``TASK_NAMES`` (its number of arms sizes the action/grasp models).
        service: ``goal``, ``action`` or ``grasp_point``.
        seed: Parameter initialisation seed; equal seeds give bit-identical networks.

    Returns:
        The pipeline (``GoalPredictorPipeline``, ``ServoPipeline`` or ``GraspPipeline``).
    """
    from defgoal_sys.nets.defgoalnet import DefGoalNet, DefGoalNetConfig
    from defgoal_sys.nets.deformernet import DeformerNet, DeformerNetConfig
    from defgoal_sys.nets.dense_predictor import DensePredictor, DensePredictorConfig

    classes = _pipeline_classes()
    num_arms = task_info(task).num_arms
    if service == SERVICE_GOAL:
        return classes[service](DefGoalNet(DefGoalNetConfig(seed=seed)))
    if service == SERVICE_ACTION:
        return classes[service](DeformerNet(DeformerNetConfig(num_arms=num_arms, seed=seed)))
    return classes[service](DensePredictor(DensePredictorConfig(num_arms=num_arms, seed=seed)))
