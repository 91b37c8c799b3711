"""Weight-free appearance: HSV colour histograms of body parts located by the joints."""
from __future__ import annotations

import numpy as np

from pme_sfm.plugins import ReID, l2_normalize, register
from pme_sfm.skeleton import JOINT_INDEX as J
from pme_sfm.options import FRACTION, ListOf, Number

# Body parts as limbs (joint pairs drawn as thick lines) or polygons (torso).
PARTS = {
    "torso": ("polygon", (J["l_shoulder"], J["r_shoulder"], J["r_hip"], J["l_hip"])),
    "upper_arms": ("limbs", ((J["l_shoulder"], J["l_elbow"]), (J["r_shoulder"], J["r_elbow"]))),
    "lower_arms": ("limbs", ((J["l_elbow"], J["l_wrist"]), (J["r_elbow"], J["r_wrist"]))),
    "upper_legs": ("limbs", ((J["l_hip"], J["l_knee"]), (J["r_hip"], J["r_knee"]))),
    "lower_legs": ("limbs", ((J["l_knee"], J["l_ankle"]), (J["r_knee"], J["r_ankle"]))),
}


@register("reid", "color_histogram")
class ColorHistogram(ReID):
    default_conf = {
        "bins": [4, 4, 4],       # H, S, V bins per body part (coarse: robust to lighting between views)
        "min_joint_score": 0.1,  # joints below this do not outline a part
        "limb_width": 0.25,      # limb thickness as a fraction of the shoulder-hip (torso) length
    }
    option_constraints = {"bins": ListOf(Number(1, 64, integer=True), length=3), "min_joint_score": FRACTION,
                          "limb_width": Number(0, 5, low_open=True)}

    @property
    def dim(self) -> int:
        return len(PARTS) * int(np.prod(self.conf["bins"]))

    def __call__(self, image, boxes, joints=None):
        import cv2

        boxes = np.asarray(boxes, np.float32).reshape(-1, 5)
        out = np.zeros((len(boxes), self.dim), np.float32)
        h, w = image.shape[:2]
        for i, box in enumerate(boxes):
            x1, y1 = int(max(np.floor(box[0]), 0)), int(max(np.floor(box[1]), 0))
            x2, y2 = int(min(np.ceil(box[2]) + 1, w)), int(min(np.ceil(box[3]) + 1, h))
            if x2 <= x1 or y2 <= y1:
                continue
            hsv = cv2.cvtColor(image[y1:y2, x1:x2], cv2.COLOR_BGR2HSV)
            masks = self._part_masks(joints[i] if joints is not None else None, (x1, y1), hsv.shape[:2])
            out[i] = np.concatenate([self._hist(hsv, m) for m in masks])
        return l2_normalize(out)

    def _hist(self, hsv: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
        import cv2

        n = int(np.prod(self.conf["bins"]))
        if mask is None or not mask.any():
            return np.zeros(n, np.float32)
        hist = cv2.calcHist([hsv], [0, 1, 2], mask, list(self.conf["bins"]), [0, 180, 0, 256, 0, 256])
        hist = hist.ravel() / max(hist.sum(), 1.0)
        return np.sqrt(hist)  # Hellinger: the cosine of sqrt-histograms is the Bhattacharyya coefficient

    def _part_masks(self, kp: np.ndarray | None, origin, shape) -> list:
        """One uint8 mask per part in the box's frame; no joints -> box bands (top half = torso ...)."""
        import cv2

        hh, ww = shape
        if kp is None:
            # Without joints: horizontal bands of the box stand in for torso / upper / lower legs.
            bands = {"torso": (0.15, 0.5), "upper_legs": (0.5, 0.75), "lower_legs": (0.75, 1.0)}
            masks = []
            for name in PARTS:
                if name not in bands:
                    masks.append(None)
                    continue
                m = np.zeros(shape, np.uint8)
                m[int(bands[name][0] * hh):int(bands[name][1] * hh)] = 1
                masks.append(m)
            return masks
        ok = kp[:, 2] >= self.conf["min_joint_score"]
        pts = kp[:, :2] - np.asarray(origin, np.float32)
        sh, hip = (J["l_shoulder"], J["r_shoulder"]), (J["l_hip"], J["r_hip"])
        torso_len = [np.linalg.norm(pts[a] - pts[b]) for a, b in zip(sh, hip) if ok[a] and ok[b]]
        scale = np.mean(torso_len) if torso_len else 0.3 * hh
        thickness = max(int(round(self.conf["limb_width"] * scale)), 2)
        masks = []
        for kind, spec in PARTS.values():
            m = np.zeros(shape, np.uint8)
            if kind == "polygon":
                if ok[list(spec)].all():
                    cv2.fillConvexPoly(m, np.round(pts[list(spec)]).astype(np.int32), 1)
            else:
                for a, b in spec:
                    if ok[a] and ok[b]:
                        cv2.line(m, tuple(int(v) for v in np.round(pts[a])),
                                 tuple(int(v) for v in np.round(pts[b])), 1, thickness)
            masks.append(m)
        return masks
