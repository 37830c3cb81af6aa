"""Fisheye camera, rigid poses and the cylindrical pipe wall: the geometry every stage uses.

Conventions (SPEC §1): world z along the pipe axis in the direction of travel, wall
``x² + y² = r²``; camera frame x right, y down, z along the optical axis; poses camera-to-world.
"""

from sewer_jax.geometry.camera import MODELS, FisheyeCamera
from sewer_jax.geometry.cylinder import (
    WallGrid,
    clock_hour,
    ray_cylinder,
    ray_cylinder_xy,
    wall_coords,
    wall_point,
)
from sewer_jax.geometry.pose import (
    Pose,
    axis_poses,
    from_roll_yaw_pitch,
    matrix_to_quaternion,
    matrix_to_rotvec,
    quaternion_to_matrix,
    quaternion_to_rotvec,
    rot_x,
    rot_y,
    roll_yaw_pitch,
    rot_z,
    rotvec_to_matrix,
    skew,
    small_angle_rotation,
)

__all__ = [
    "MODELS", "FisheyeCamera", "Pose", "axis_poses", "from_roll_yaw_pitch", "WallGrid", "clock_hour", "matrix_to_quaternion",
    "matrix_to_rotvec", "quaternion_to_matrix", "quaternion_to_rotvec", "ray_cylinder", "ray_cylinder_xy",
    "roll_yaw_pitch", "rot_x", "rot_y", "rot_z", "rotvec_to_matrix", "skew", "small_angle_rotation",
    "wall_coords", "wall_point",
]
