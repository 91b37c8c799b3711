"""Keypoints already on disk (OpenPose JSON per frame, or a COCO keypoint file per camera).

Layouts accepted: ``ROOT/<camera>/*.json`` OpenPose files (BODY_25, COCO-18 or COCO-17; frame =
last integer of the file name), or ``ROOT/<camera>.json`` in COCO format: either a dataset file
``{"images": [{"id", "file_name"}], "annotations": [{"image_id", "keypoints": [51]}]}`` (frame =
last integer of ``file_name``) or a results list ``[{"image_id": frame, "keypoints": [51]}]``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pme_sfm.plugins import PoseEstimator, register
from pme_sfm.errors import InputError
from pme_sfm.scene import frame_index_from_name, read_openpose_json
from pme_sfm.options import Kind, TEXT


def read_coco_keypoints(path: Path) -> dict[int, np.ndarray]:
    """A COCO keypoint file -> {frame: joints [N x 17 x 3]}."""
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: malformed JSON ({e})") from None
    if isinstance(data, dict) and isinstance(data.get("annotations"), list):
        try:
            frame_of = {im["id"]: frame_index_from_name(Path(im["file_name"])) for im in data["images"]}
        except (KeyError, TypeError) as e:
            raise InputError(f"{path}: COCO 'images' need id and file_name ({e})") from None
        anns = [(frame_of.get(a.get("image_id")), a) for a in data["annotations"]]
    elif isinstance(data, list):
        anns = [(a.get("image_id") if isinstance(a, dict) else None, a) for a in data]
    else:
        raise InputError(f"{path}: expected a COCO dataset object with 'annotations' or a results list")
    out: dict[int, list] = {}
    for n, (frame, a) in enumerate(anns):
        kp = a.get("keypoints") if isinstance(a, dict) else None
        if not isinstance(frame, int) or not isinstance(kp, list) or len(kp) != 51:
            raise InputError(f"{path}: annotation {n} needs an image_id that names a frame and "
                             "51 keypoint values (17 x (x, y, v))")
        arr = np.asarray(kp, float).reshape(17, 3)
        if not np.isfinite(arr).all():
            raise InputError(f"{path}: annotation {n} has NaN or infinite keypoints")
        # COCO visibility flags (0, 1, 2) become scores: labelled joints count as seen.
        arr[:, 2] = np.where(arr[:, 2] > 1.0, 1.0, arr[:, 2])
        out.setdefault(frame, []).append(arr)
    return {f: np.stack(v) for f, v in out.items()}


@register("pose", "precomputed")
class Precomputed(PoseEstimator):
    provides_people = True
    default_conf = {
        "path": None,  # folder with <camera>/*.json (OpenPose) or <camera>.json (COCO keypoints)
    }
    option_constraints = {"path": (TEXT, Kind(Path), None)}

    def _setup(self):
        if not self.conf["path"]:
            raise InputError("pose backend 'precomputed' needs the keypoint folder: "
                             "--pose-conf path=DIR (DIR/<camera>/*.json or DIR/<camera>.json)")
        self.root = Path(self.conf["path"]).expanduser()
        if not self.root.is_dir():
            raise InputError(f"{self.root}: keypoint folder not found (pose backend 'precomputed')")
        self._cache: dict[str, dict] = {}

    def _index(self, camera: str) -> dict:
        if camera not in self._cache:
            folder, coco = self.root / camera, self.root / f"{camera}.json"
            if folder.is_dir():
                index = {}
                for p in sorted(folder.glob("*.json")):
                    f = frame_index_from_name(p)
                    if f in index:
                        raise InputError(f"{p}: frame {f} already given by {index[f]}")
                    index[f] = p
            elif coco.is_file():
                index = read_coco_keypoints(coco)
            else:
                raise InputError(f"no keypoints for camera {camera!r}: neither {folder}/ nor {coco} exists")
            self._cache[camera] = index
        return self._cache[camera]

    def people(self, camera: str, frame: int) -> np.ndarray:
        entry = self._index(camera).get(frame)
        if entry is None:
            return np.zeros((0, 17, 3), np.float32)
        if isinstance(entry, Path):
            return read_openpose_json(entry).keypoints.astype(np.float32)
        return entry.astype(np.float32)

    def __call__(self, image, boxes):
        raise InputError("pose backend 'precomputed' reads joints from disk; it does not run on images")
