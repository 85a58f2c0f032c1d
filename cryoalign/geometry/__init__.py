"""Rotation conventions, conversions, alignment and SO(3) orientation grids."""

from .rotations import (HANDEDNESS_FLIP, align_rotation_sets, compose, euler_to_matrix,
                        geodesic_distance_deg, inverse, kabsch, matrix_to_euler,
                        matrix_to_quaternion, matrix_to_rotvec, pose_errors_deg,
                        quaternion_to_matrix, random_rotations, rotvec_to_matrix)
from .so3_grids import (covering_radius_deg, healpix_grid, hopf_children, hopf_grid,
                        hopf_rotations, local_grid, orientation_grid)

__all__ = [
    "HANDEDNESS_FLIP",
    "align_rotation_sets",
    "compose",
    "covering_radius_deg",
    "euler_to_matrix",
    "geodesic_distance_deg",
    "healpix_grid",
    "hopf_children",
    "hopf_grid",
    "hopf_rotations",
    "inverse",
    "kabsch",
    "local_grid",
    "matrix_to_euler",
    "matrix_to_quaternion",
    "matrix_to_rotvec",
    "orientation_grid",
    "pose_errors_deg",
    "quaternion_to_matrix",
    "random_rotations",
    "rotvec_to_matrix",
]
