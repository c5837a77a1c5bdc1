"""Robot-surface temporal-flow labels (paper §III-B): robot FK + meshes, calibrated camera on the policy plane,
robot-only renderer, patch labels."""

from lerobot_temporalflow.flow.camera import Camera, fovy_intrinsics
from lerobot_temporalflow.flow.labels import FlowLabels, LabelParams, compute_flow_labels, label_sequence
from lerobot_temporalflow.flow.policy_plane import (
    ImageTransform,
    PlaneMapping,
    map_points,
    policy_plane_mapping,
    transform_image,
)
from lerobot_temporalflow.flow.robot import RobotModel

__all__ = [
    "Camera",
    "FlowLabels",
    "ImageTransform",
    "LabelParams",
    "PlaneMapping",
    "RobotModel",
    "compute_flow_labels",
    "fovy_intrinsics",
    "label_sequence",
    "map_points",
    "policy_plane_mapping",
    "transform_image",
]
