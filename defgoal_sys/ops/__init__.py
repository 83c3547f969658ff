"""Point-cloud ops: farthest point sampling, kNN, Chamfer and earth mover's distances.

Clouds are ``(B, N, 3)`` float tensors (or ``(N, 3)`` NumPy arrays for the data-prep
front-end) in metres. Every op validates its input and raises
:class:`~defgoal_sys.ops.errors.PointCloudError` (a ``ValueError``) on bad input.
Naive reference versions for tests live in :mod:`defgoal_sys.ops.reference`.
"""

from defgoal_sys.ops.chamfer import ChamferDistance, chamfer_distance
from defgoal_sys.ops.earth_movers_distance import (
    earth_movers_distance,
    earth_movers_distance_approx,
    matched_mean_distance,
    optimal_assignment,
)
from defgoal_sys.ops.errors import PointCloudError, check_points
from defgoal_sys.ops.farthest_point_sample import (
    farthest_point_sample,
    farthest_point_sample_numpy,
)
from defgoal_sys.ops.knn import KnnResult, knn_gather, knn_points

__all__ = [
    "ChamferDistance",
    "KnnResult",
    "PointCloudError",
    "chamfer_distance",
    "check_points",
    "earth_movers_distance",
    "earth_movers_distance_approx",
    "farthest_point_sample",
    "farthest_point_sample_numpy",
    "knn_gather",
    "knn_points",
    "matched_mean_distance",
    "optimal_assignment",
]
