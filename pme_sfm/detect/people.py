"""One image -> the people in it: the detector, pose and re-ID backends of one process (``Models``).

Used by every engine (this process and its worker threads, Ray workers), so their outputs are the same.
"""
from __future__ import annotations

import numpy as np

from pme_sfm.scene import PoseFrame


class Models:
    """The backends of one process, created once and reused for every frame and camera."""

    def __init__(self, conf: dict, num_threads: int = 0):
        from pme_sfm import plugins

        kw = {"models_dir": conf["models_dir"], "num_threads": num_threads}
        self.pose = plugins.create("pose", conf["pose"], conf["pose_conf"], **kw)
        self.detector = None if self.pose.provides_people else \
            plugins.create("detector", conf["detector"], conf["detector_conf"], **kw)
        self.reid = plugins.create("reid", conf["reid"], conf["reid_conf"], **kw)
        self.num_threads = num_threads
        self.max_people = int(conf["max_people"])
        self.pose_nms_frac = conf["pose_nms_frac"]

    def people(self, camera: str, frame: int, image: np.ndarray, timings: dict | None = None) -> PoseFrame:
        """Detect + pose + re-ID on one image -> PoseFrame (keypoints [P x 17 x 3], features [P x D])."""
        import time

        from pme_sfm import plugins

        t0 = time.perf_counter()
        if self.pose.provides_people:
            joints = self.pose.people(camera, frame)
            boxes = plugins.boxes_from_joints(joints)
            t1 = t2 = time.perf_counter()
        else:
            boxes = self.detector(image)
            boxes = boxes[np.argsort(-boxes[:, 4], kind="stable")][: self.max_people]
            t1 = time.perf_counter()
            joints = self.pose(image, boxes)
            if self.pose_nms_frac is not None and len(joints) > 1:
                keep = ~plugins.duplicate_poses(joints, float(self.pose_nms_frac))
                boxes, joints = boxes[keep], joints[keep]
            t2 = time.perf_counter()
        feats = self.reid(image, boxes, joints)
        t3 = time.perf_counter()
        if timings is not None:
            for key, dt in (("detect", t1 - t0), ("pose", t2 - t1), ("reid", t3 - t2)):
                timings.setdefault(key, []).append(dt)
        keypoints = np.asarray(joints, float).reshape(-1, 17, 3)
        if not len(keypoints):  # an empty frame: no one to describe
            return PoseFrame(keypoints=keypoints, features=None)
        return PoseFrame(keypoints=keypoints, features=np.asarray(feats, float).reshape(len(joints), -1))
