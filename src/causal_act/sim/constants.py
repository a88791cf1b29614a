"""Facts about the ALOHA cube-transfer task that every module agrees on.

The gripper conventions are ACT's: an action or observation carries one normalized gripper value per arm
(0 closed, 1 open) in place of the two mirrored finger joints of the MuJoCo model.
"""

from __future__ import annotations

import numpy as np

CONTROL_DT = 0.02  # 50 Hz control
PHYSICS_DT = 0.002  # MuJoCo timestep of gym-aloha's model
SUBSTEPS = round(CONTROL_DT / PHYSICS_DT)
EPISODE_STEPS = 400  # 8 s episodes
MAX_REWARD = 4

ARMS = ("left", "right")
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
STATE_DIM = 14  # per arm: 6 joints + normalized gripper
ACTION_DIM = 14

# (H, W) of the top camera (gym-aloha's, the paper's images): what the simulator renders by default, and the size
# every preset renders at before area-downsampling to its policy's image size.
CAMERA_SIZE = (480, 640)

# Rest pose of the 16 robot joints (per arm: 6 joints, then the two finger slides).
START_ARM_POSE = np.array(
    [0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239] * 2, dtype=np.float64
)

# Finger slide positions (metres) of the puppet grippers at "open" and "closed".
GRIPPER_POSITION_OPEN = 0.05800
GRIPPER_POSITION_CLOSE = 0.01844

# The target cube: 4 cm, red, placed uniformly in a 20 cm x 20 cm square on the table.
CUBE_HALF_SIZE = 0.02
CUBE_X_RANGE = (0.0, 0.2)
CUBE_Y_RANGE = (0.4, 0.6)
CUBE_SPAWN_Z = 0.05  # dropped onto the table at reset, as ACT does
CUBE_RGBA = (1.0, 0.0, 0.0, 1.0)

# The table top (z = 0) of gym-aloha's tabletop mesh, metres in the world frame; objects must rest inside it.
TABLE_X_RANGE = (-0.6096, 0.6096)
TABLE_Y_RANGE = (0.219, 0.981)

# MuJoCo names in gym-aloha's bimanual_viperx_transfer_cube.xml
CUBE_GEOM = "red_box"
CUBE_JOINT = "red_box_joint"
TABLE_GEOM = "table"
LEFT_FINGER_GEOM = "vx300s_left/10_left_gripper_finger"
RIGHT_FINGER_GEOM = "vx300s_right/10_right_gripper_finger"
TOP_CAMERA = "top"


def normalize_gripper(position: np.ndarray | float) -> np.ndarray | float:
    """Finger slide position (m) -> normalized gripper value (0 closed, 1 open)."""
    return (position - GRIPPER_POSITION_CLOSE) / (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE)


def unnormalize_gripper(value: np.ndarray | float) -> np.ndarray | float:
    """Normalized gripper value -> finger slide position (m)."""
    return GRIPPER_POSITION_CLOSE + value * (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE)
