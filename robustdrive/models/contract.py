"""The observation and output contract's constants, torch-free (the policy interface, collection,
the data sets and the attacks read the same values; robustdrive.models.policy documents them)."""

from __future__ import annotations

FEATURE_KEYS = ("rgb", "lidar_bev", "speed", "target_point", "command", "prev_control")  # what a policy reads
N_COMMANDS = 4  # follow, left, right, straight (one-hot ``command``)
N_WAYPOINTS = 4  # predicted and labelled future ego positions
WAYPOINT_DT_S = 0.5  # their spacing in time, s
MAX_BOXES = 16  # rows of the ``boxes`` label, nearest first
ORIGINAL_FRAMES: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "tf21": ((0.0, -1.0), (-1.0, 0.0)),  # TransFuser cvpr2021, P-CSG, LateFusion, InterFuser: x right, forward -y
    "tf22": ((1.0, 0.0), (0.0, -1.0)),  # TransFuser 2022 (TransFuser+): CARLA's vehicle frame, x forward, y right
}  # the waypoint frame of the implementation a family reproduces -> the contract's ego frame (x forward,
#    y left) as a 2x2 matrix M: ego = M @ original
