"""Point-cloud ops: distances, farthest point sampling, kNN, Chamfer and earth mover's distances.

One op per module, each with its shapes and units in its docstring:

* :mod:`~defgoal_sys.ops.pairwise_sq_distances` -- the ``(B, N, M)`` squared-distance
  matrix of two clouds (the PointConv layers' geometry);
* :mod:`~defgoal_sys.ops.farthest_point_sample` -- FPS indices (torch and NumPy
  front-ends, and a faster one whose start point the kernel picks);
* :mod:`~defgoal_sys.ops.kernel_density` -- each point's inverse Gaussian kernel density
  from the cloud's squared distances (the PointConv density weighting);
* :mod:`~defgoal_sys.ops.knn` -- the ``k`` nearest neighbours, their features, and the
  selection of the ``k`` smallest entries every kNN here uses;
* :mod:`~defgoal_sys.ops.chamfer` -- Chamfer distance (and a NumPy front-end for the
  mean nearest-neighbour distance);
* :mod:`~defgoal_sys.ops.earth_movers_distance` -- exact EMD and its training loss.

Clouds are ``(B, N, 3)`` float tensors (or ``(N, 3)`` NumPy arrays for the data-prep
front-ends) in metres. Every op but :func:`pairwise_sq_distances` (which runs inside the
networks' forward passes on validated clouds, see there) validates its input and raises
:class:`~defgoal_sys.ops.errors.PointCloudError` (a ``ValueError``) on bad input. Naive
reference versions for tests live in :mod:`defgoal_sys.ops.reference`. The compiled
kernels of :mod:`defgoal_sys.nets.native` compute the same FPS indices, kNN sets and
distances for the PointConv inference path.
"""

from defgoal_sys.ops.chamfer import ChamferDistance, chamfer_distance, mean_nn_distance_m
from defgoal_sys.ops.earth_movers_distance import (
    earth_movers_distance,
    earth_movers_distance_approx,
    matched_mean_distance,
    optimal_assignment,
)
from defgoal_sys.ops.errors import PointCloudError, check_points
from defgoal_sys.ops.farthest_point_sample import (
    farthest_point_sample,
    farthest_point_sample_any_start,
    farthest_point_sample_numpy,
)
from defgoal_sys.ops.kernel_density import inverse_kernel_density
from defgoal_sys.ops.knn import KnnResult, knn_gather, knn_points, smallest_k_indices
from defgoal_sys.ops.pairwise_sq_distances import pairwise_sq_distances

__all__ = [
    "ChamferDistance",
    "KnnResult",
    "PointCloudError",
    "chamfer_distance",
    "check_points",
    "earth_movers_distance",
    "earth_movers_distance_approx",
    "farthest_point_sample",
    "farthest_point_sample_any_start",
    "farthest_point_sample_numpy",
    "inverse_kernel_density",
    "knn_gather",
    "knn_points",
    "matched_mean_distance",
    "mean_nn_distance_m",
    "optimal_assignment",
    "pairwise_sq_distances",
    "smallest_k_indices",
]
