"""Joint layouts and the mappings into the package's one canonical layout, COCO-17.

Every stage works in COCO-17 (``COCO17_JOINTS``). Other layouts are converted on
reading with ``to_coco17``; joints a layout does not have become missing
(score 0 for 2D detections, NaN for 3D points).
"""
from __future__ import annotations

import functools

import numpy as np

COCO17_JOINTS = (
    "nose", "l_eye", "r_eye", "l_ear", "r_ear",
    "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist",
    "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle",
)
NUM_JOINTS = len(COCO17_JOINTS)
JOINT_INDEX = {name: i for i, name in enumerate(COCO17_JOINTS)}

# Face joints are small and badly localised; the paper uses body and limb joints only.
FACE_JOINTS = tuple(JOINT_INDEX[n] for n in ("nose", "l_eye", "r_eye", "l_ear", "r_ear"))
BODY_JOINTS = tuple(i for i in range(NUM_JOINTS) if i not in FACE_JOINTS)

# Bones of COCO-17 as (parent, child) index pairs, for drawing and bone-length checks.
COCO17_BONES = tuple(
    (JOINT_INDEX[a], JOINT_INDEX[b])
    for a, b in (
        ("l_shoulder", "r_shoulder"), ("l_hip", "r_hip"),
        ("l_shoulder", "l_hip"), ("r_shoulder", "r_hip"),
        ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"),
        ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"),
        ("l_hip", "l_knee"), ("l_knee", "l_ankle"),
        ("r_hip", "r_knee"), ("r_knee", "r_ankle"),
        ("nose", "l_eye"), ("nose", "r_eye"), ("l_eye", "l_ear"), ("r_eye", "r_ear"),
    )
)
LOWER_LEGS = ((JOINT_INDEX["l_knee"], JOINT_INDEX["l_ankle"]),
              (JOINT_INDEX["r_knee"], JOINT_INDEX["r_ankle"]))
THIGHS = ((JOINT_INDEX["l_hip"], JOINT_INDEX["l_knee"]),
          (JOINT_INDEX["r_hip"], JOINT_INDEX["r_knee"]))
ANKLES = (JOINT_INDEX["l_ankle"], JOINT_INDEX["r_ankle"])

# Source joint names per layout, in the layout's own order.
LAYOUTS: dict[str, tuple[str, ...]] = {
    "COCO17": COCO17_JOINTS,
    # OpenPose BODY_25
    "BODY25": (
        "nose", "neck", "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist",
        "mid_hip", "r_hip", "r_knee", "r_ankle", "l_hip", "l_knee", "l_ankle",
        "r_eye", "l_eye", "r_ear", "l_ear",
        "l_big_toe", "l_small_toe", "l_heel", "r_big_toe", "r_small_toe", "r_heel",
    ),
    # OpenPose COCO-18
    "COCO18": (
        "nose", "neck", "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist",
        "r_hip", "r_knee", "r_ankle", "l_hip", "l_knee", "l_ankle",
        "r_eye", "l_eye", "r_ear", "l_ear",
    ),
    # Shelf / Campus GT (4D-Association release; index 14 is an extra pelvis)
    "SHELF15": (
        "r_ankle", "r_knee", "r_hip", "l_hip", "l_knee", "l_ankle",
        "r_wrist", "r_elbow", "r_shoulder", "l_shoulder", "l_elbow", "l_wrist",
        "bottom_head", "top_head", "pelvis",
    ),
    # CMU Panoptic joints19
    "PANOPTIC19": (
        "neck", "nose", "body_center", "l_shoulder", "l_elbow", "l_wrist", "l_hip", "l_knee",
        "l_ankle", "r_shoulder", "r_elbow", "r_wrist", "r_hip", "r_knee", "r_ankle",
        "l_eye", "l_ear", "r_eye", "r_ear",
    ),
}

# Layouts of OpenPose-style 2D files, told apart by keypoint count.
LAYOUT_BY_COUNT = {25: "BODY25", 18: "COCO18", 17: "COCO17"}


def coco17_index_map(layout: str) -> np.ndarray:
    """For each COCO-17 joint, its index in ``layout`` or -1 when the layout lacks it. [17]"""
    return np.array(_coco17_indices(layout))


@functools.lru_cache(maxsize=None)
def _coco17_indices(layout: str) -> tuple[int, ...]:
    # cached: every pose file of a scene is converted (150,000 files for 30,000 frames x 5 cameras)
    if layout not in LAYOUTS:
        raise ValueError(f"unknown joint layout {layout!r}; known: {sorted(LAYOUTS)}")
    names = LAYOUTS[layout]
    return tuple(names.index(n) if n in names else -1 for n in COCO17_JOINTS)


def to_coco17(joints: np.ndarray, layout: str, missing: float = 0.0) -> np.ndarray:
    """Reorder ``joints`` [... x J x C] from ``layout`` to COCO-17 [... x 17 x C].

    Joints the layout does not have are filled with ``missing`` (0 = score 0 for
    2D detections; pass NaN for 3D points).
    """
    joints = np.asarray(joints, dtype=float)
    expected = len(LAYOUTS.get(layout, ()))
    if layout in LAYOUTS and joints.shape[-2] != expected:
        raise ValueError(f"{joints.shape=} but layout {layout} has {expected} joints.")
    index = coco17_index_map(layout)
    out = np.full(joints.shape[:-2] + (NUM_JOINTS, joints.shape[-1]), missing, dtype=float)
    have = index >= 0
    out[..., have, :] = joints[..., index[have], :]
    return out
