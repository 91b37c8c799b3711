"""2D people per camera and frame (``PoseFrame``) and the OpenPose JSON files they are read from / written to."""
from __future__ import annotations

import itertools
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pme_sfm import skeleton
from pme_sfm.errors import InputError
from pme_sfm.options import real_number
from pme_sfm.scene.cameras import MAX_IMAGE_SIDE_PX
from pme_sfm.scene.json_files import MAX_FRAME_INDEX, _finite_floats, load_json


@dataclass
class PoseFrame:
    """The people one camera saw in one frame, in the order of the input file.

    keypoints: [P x 17 x 3] COCO-17 (x, y, score) in OpenCV pixels; score 0 = missing.
    features:  [P x D] appearance embeddings, or None when the file has none.
    """

    keypoints: np.ndarray
    features: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.keypoints)


MAX_PEOPLE_PER_FILE = 1000         # person entries in one pose file


_LAST_INT = re.compile(r"(\d+)(?!.*\d)")


def frame_index_from_name(path: Path) -> int:
    m = _LAST_INT.search(path.stem)
    if m is None:
        raise InputError(f"{path}: no frame number in the file name (the last integer is the frame)")
    if len(m.group(1)) > 12 or int(m.group(1)) > MAX_FRAME_INDEX:
        raise InputError(f"{path}: frame number {m.group(1)[:20]} is above the limit {MAX_FRAME_INDEX}")
    return int(m.group(1))


def read_openpose_json(path: str | Path) -> PoseFrame:
    """One OpenPose JSON file -> PoseFrame in COCO-17 (layout told by keypoint count)."""
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("people"), list):
        raise InputError(f'{path}: expected an OpenPose object with a "people" list')
    if len(data["people"]) > MAX_PEOPLE_PER_FILE:
        raise InputError(f"{path}: {len(data['people'])} people in one frame; at most {MAX_PEOPLE_PER_FILE} "
                         "are read (is this a detector's raw output?)")
    fast = _regular_people(data["people"])
    if fast is not None:
        return fast
    keypoints, features = [], []
    for i, person in enumerate(data["people"]):
        kp = person.get("pose_keypoints_2d") if isinstance(person, dict) else None
        if not isinstance(kp, list):
            raise InputError(f"{path}: person {i} has no pose_keypoints_2d list")
        if len(kp) % 3 or len(kp) // 3 not in skeleton.LAYOUT_BY_COUNT:
            raise InputError(f"{path}: person {i} has {len(kp)} values in pose_keypoints_2d; expected "
                             "3 x 25 (BODY_25), 3 x 18 (COCO-18) or 3 x 17 (COCO-17)")
        arr = _finite_floats(kp)
        if arr is None:
            values = [real_number(v) for v in kp]
            raise InputError(f"{path}: person {i} has keypoint values that are not finite numbers "
                             f"(e.g. {kp[values.index(None)]!r})")
        arr = arr.reshape(-1, 3)
        if (np.abs(arr[:, :2]) > 10 * MAX_IMAGE_SIDE_PX).any() or (arr[:, 2] < 0).any():
            raise InputError(f"{path}: person {i} has a joint far outside any image or a negative score")
        keypoints.append(skeleton.to_coco17(arr, skeleton.LAYOUT_BY_COUNT[len(arr)]))
        feat = person.get("feature")
        if feat is not None:
            feat = _finite_floats(feat) if isinstance(feat, list) and feat else None
            if feat is None:
                raise InputError(f"{path}: person {i}: feature must be a non-empty flat list of finite numbers")
        features.append(feat)
    have = [f is not None for f in features]
    if any(have) and not all(have):
        raise InputError(f"{path}: some people carry a feature and some do not")
    feats = None
    if features and all(have):
        if len({len(f) for f in features}) != 1:
            raise InputError(f"{path}: features of different lengths {sorted({len(f) for f in features})}")
        feats = np.stack(features)
    kps = np.stack(keypoints) if keypoints else np.zeros((0, skeleton.NUM_JOINTS, 3))
    return PoseFrame(keypoints=kps, features=feats)


def _regular_people(people: list) -> PoseFrame | None:
    """``read_openpose_json``'s result for the usual file, all its people checked at once: every person
    with keypoints of one layout and valid values, and features of one length or none. None for
    anything else (the person-by-person reading then finds the fault or handles the mix)."""
    if not people:
        return PoseFrame(keypoints=np.zeros((0, skeleton.NUM_JOINTS, 3)))
    if not all(type(p) is dict for p in people):
        return None
    kps = [p.get("pose_keypoints_2d") for p in people]
    feats = [p.get("feature") for p in people]
    if not all(type(k) is list for k in kps) or len({len(k) for k in kps}) != 1:
        return None
    if len(kps[0]) % 3 or len(kps[0]) // 3 not in skeleton.LAYOUT_BY_COUNT:
        return None
    arr = _finite_floats(list(itertools.chain.from_iterable(kps)))
    if arr is None:
        return None
    arr = arr.reshape(len(people), -1, 3)
    if (np.abs(arr[..., :2]) > 10 * MAX_IMAGE_SIDE_PX).any() or (arr[..., 2] < 0).any():
        return None
    features = None
    if any(f is not None for f in feats):
        if not all(type(f) is list for f in feats) or len({len(f) for f in feats}) != 1 or not feats[0]:
            return None
        features = _finite_floats(list(itertools.chain.from_iterable(feats)))
        if features is None:
            return None
        features = features.reshape(len(people), -1)
    layout = skeleton.LAYOUT_BY_COUNT[arr.shape[1]]
    return PoseFrame(keypoints=arr if layout == "COCO17" else skeleton.to_coco17(arr, layout), features=features)


def openpose_json(frame: PoseFrame) -> dict:
    """PoseFrame -> OpenPose JSON object (COCO-17 keypoints, optional "feature")."""
    people = []
    for i, kp in enumerate(frame.keypoints):
        person = {"person_id": [-1],
                  "pose_keypoints_2d": [round(float(v), 3) for v in np.asarray(kp).reshape(-1)]}
        if frame.features is not None:
            person["feature"] = [round(float(v), 5) for v in frame.features[i]]
        people.append(person)
    return {"version": 1.3, "people": people}


def write_pose_frames(pose_dir: Path, frames: dict[int, PoseFrame]) -> None:
    """Write ``pose_dir/<frame:06d>.json`` for each frame (call inside an atomic folder)."""
    pose_dir.mkdir(parents=True, exist_ok=True)
    for f, pf in sorted(frames.items()):
        (pose_dir / f"{f:06d}.json").write_text(json.dumps(openpose_json(pf), separators=(",", ":")))
