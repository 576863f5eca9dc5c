"""Geometry ops on batched point clouds: FPS, gathering, k-NN, Chamfer distance and F-score."""

from .chamfer import chamfer_distance, chamfer_from_distances, f_score
from .knn import all_finite, check_points, knn, knn_indices, nearest_neighbor, neighbour_dist2
from .sampling import farthest_point_sample, fps_numpy, gather_points

__all__ = [
    "all_finite",
    "chamfer_distance",
    "chamfer_from_distances",
    "check_points",
    "f_score",
    "farthest_point_sample",
    "fps_numpy",
    "gather_points",
    "knn",
    "knn_indices",
    "nearest_neighbor",
    "neighbour_dist2",
]
