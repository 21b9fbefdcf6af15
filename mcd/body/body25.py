"""OpenPose BODY_25 keypoint order and left/right structure."""
from __future__ import annotations

BODY25_NAMES: tuple[str, ...] = (
    "nose", "neck",
    "right_shoulder", "right_elbow", "right_wrist",
    "left_shoulder", "left_elbow", "left_wrist",
    "mid_hip",
    "right_hip", "right_knee", "right_ankle",
    "left_hip", "left_knee", "left_ankle",
    "right_eye", "left_eye", "right_ear", "left_ear",
    "left_big_toe", "left_small_toe", "left_heel",
    "right_big_toe", "right_small_toe", "right_heel",
)
NUM_BODY25 = len(BODY25_NAMES)


def _flip_name(name: str) -> str:
    if name.startswith("left_"):
        return "right_" + name[5:]
    if name.startswith("right_"):
        return "left_" + name[6:]
    return name


#: Index of the mirrored keypoint (left <-> right); centre keypoints map to themselves.
BODY25_FLIP: tuple[int, ...] = tuple(BODY25_NAMES.index(_flip_name(n)) for n in BODY25_NAMES)

#: Keypoints on the torso, used for depth initialisation and the orientation check.
TORSO = {
    "neck": BODY25_NAMES.index("neck"),
    "mid_hip": BODY25_NAMES.index("mid_hip"),
    "right_shoulder": BODY25_NAMES.index("right_shoulder"),
    "left_shoulder": BODY25_NAMES.index("left_shoulder"),
    "right_hip": BODY25_NAMES.index("right_hip"),
    "left_hip": BODY25_NAMES.index("left_hip"),
}
