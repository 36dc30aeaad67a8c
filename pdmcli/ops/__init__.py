"""Point-cloud operators in pure PyTorch (no CUDA extension), each with a ``_naive`` twin for tests.

fps: farthest_point_sample. knn: knn -> KNN(dists, idx), pairwise_sqdist. group: gather_points, group ->
Patches. interpolate: three_nn_interpolate. chamfer: nn_sqdist, chamfer_distance, f_score,
chamfer_and_f_score, metrics_from_nn (reference metric convention, docs/design.md §5). These modules import only
torch (scipy is imported inside the kdtree backend), so importing the package is cheap.
"""

from .chamfer import (CloudMetrics, FScore, NNDists, center_clouds, chamfer_and_f_score, chamfer_distance,
                      chamfer_distance_naive, f_score, metrics_from_nn, nn_sqdist, nn_sqdist_naive)
from .fps import farthest_point_sample, farthest_point_sample_naive
from .group import Patches, gather_points, gather_points_naive, group, group_naive
from .interpolate import three_nn_interpolate, three_nn_interpolate_naive
from .knn import KNN, knn, knn_naive, pairwise_sqdist

__all__ = [
    "farthest_point_sample", "farthest_point_sample_naive",
    "KNN", "knn", "knn_naive", "pairwise_sqdist",
    "Patches", "gather_points", "gather_points_naive", "group", "group_naive",
    "three_nn_interpolate", "three_nn_interpolate_naive",
    "NNDists", "FScore", "CloudMetrics", "center_clouds", "nn_sqdist", "nn_sqdist_naive", "chamfer_distance",
    "chamfer_distance_naive", "f_score", "chamfer_and_f_score", "metrics_from_nn",
]
