"""Neural networks: PointConv encoders, DefGoalNet, DeformerNet, the dense grasp predictor,
their configs, the normalisation processor and inference pipelines, checkpoints, training
loops and baselines.

Frames and units: pipelines take and return world-frame clouds in metres (``(N, 3)``
float32); networks see normalised clouds (see :mod:`defgoal_sys.nets.processor`).
"""

from defgoal_sys.nets.baselines import (
    MeanGoalBaseline,
    NearestNeighbourDemoBaseline,
    evaluate_goal_predictor,
)
from defgoal_sys.nets.checkpoint import (
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from defgoal_sys.nets.config import PointConvLayerConfig, default_encoder_layers
from defgoal_sys.nets.defgoalnet import DefGoalNet, DefGoalNetConfig, defgoalnet_loss
from defgoal_sys.nets.deformernet import (
    DeformerNet,
    DeformerNetConfig,
    ServoPipeline,
    gram_schmidt_6d_to_matrix,
)
from defgoal_sys.nets.dense_predictor import (
    DensePredictor,
    DensePredictorConfig,
    GraspPipeline,
)
from defgoal_sys.nets.errors import ConfigError, NetInputError
from defgoal_sys.nets.pointconv import PointConvEncoder, PointConvSetAbstraction
from defgoal_sys.nets.processor import (
    CloudNormalizer,
    GoalPredictorPipeline,
    downsample_cloud,
)
from defgoal_sys.nets.training import (
    train_defgoalnet,
    train_deformernet,
    train_dense_predictor,
)

__all__ = [
    "CheckpointError",
    "CloudNormalizer",
    "ConfigError",
    "DefGoalNet",
    "DefGoalNetConfig",
    "DeformerNet",
    "DeformerNetConfig",
    "DensePredictor",
    "DensePredictorConfig",
    "GoalPredictorPipeline",
    "GraspPipeline",
    "MeanGoalBaseline",
    "NearestNeighbourDemoBaseline",
    "NetInputError",
    "PointConvEncoder",
    "PointConvLayerConfig",
    "PointConvSetAbstraction",
    "ServoPipeline",
    "default_encoder_layers",
    "defgoalnet_loss",
    "downsample_cloud",
    "evaluate_goal_predictor",
    "gram_schmidt_6d_to_matrix",
    "load_checkpoint",
    "save_checkpoint",
    "train_defgoalnet",
    "train_deformernet",
    "train_dense_predictor",
]
