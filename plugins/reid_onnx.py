"""Person re-identification embeddings from an ONNX model (Intel OMZ person-reidentification, OSNet, ...)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pme_sfm.plugins import ReID, fixed_hw, l2_normalize, onnx_session, register, resolve_model, run_batched
from pme_sfm.errors import InputError
from pme_sfm.options import Kind, ListOf, Number, OBJECT, TEXT

# Input conventions per model family: channel order and per-channel (mean, std) on 0..255 values.
PREPROCESSING = {
    # Intel OMZ person-reidentification-retail-02xx: RGB; the graph normalises its input itself.
    "omz": {"rgb": True, "mean": (0.0, 0.0, 0.0), "std": (1.0, 1.0, 1.0)},
    # torchreid OSNet / most PyTorch re-ID exports: RGB with ImageNet mean/std.
    "imagenet": {"rgb": True, "mean": (123.675, 116.28, 103.53), "std": (58.395, 57.12, 57.375)},
}


def crop_boxes(image: np.ndarray, boxes: np.ndarray, out_wh: tuple[int, int]) -> np.ndarray:
    """Each box (clipped to the image) resized to ``out_wh`` -> [N x h x w x 3], image channel order."""
    import cv2

    h, w = image.shape[:2]
    crops = []
    for x1, y1, x2, y2 in np.asarray(boxes)[:, :4]:
        x1, y1 = int(np.clip(np.floor(x1), 0, w - 1)), int(np.clip(np.floor(y1), 0, h - 1))
        x2, y2 = int(np.clip(np.ceil(x2), x1 + 1, w)), int(np.clip(np.ceil(y2), y1 + 1, h))
        crops.append(cv2.resize(image[y1:y2, x1:x2], out_wh, interpolation=cv2.INTER_LINEAR))
    return np.stack(crops) if crops else np.zeros((0, out_wh[1], out_wh[0], 3), image.dtype)


@register("reid", "reid_onnx")
class ONNXReID(ReID):
    default_conf = {
        "model": "person_reid_retail_0287.onnx",  # file name in --models-dir, or a path
        "preprocessing": "omz",  # one of PREPROCESSING ("omz", "imagenet") or a dict {rgb, mean, std}
        "input_hw": [256, 128],  # used only when the model's input size is dynamic
    }
    option_constraints = {"model": (TEXT, Kind(Path)), "preprocessing": (TEXT, OBJECT),
                          "input_hw": ListOf(Number(8, 4096, integer=True), length=2)}
    model_source = ("Intel Open Model Zoo person-reidentification-retail-0287 (or -0277/-0286/-0288), "
                    "https://github.com/openvinotoolkit/open_model_zoo (models/intel/"
                    "person-reidentification-retail-0287), converted to ONNX; or an OSNet ONNX export from "
                    "torchreid with preprocessing 'imagenet'")

    def _setup(self):
        pre = self.conf["preprocessing"]
        if isinstance(pre, str):
            if pre not in PREPROCESSING:
                raise InputError(f"reid_onnx: unknown preprocessing {pre!r}; known: {sorted(PREPROCESSING)} "
                                 "or a dict {rgb, mean, std}")
            pre = PREPROCESSING[pre]
        self.rgb = bool(pre.get("rgb", True))
        self.mean = np.asarray(pre.get("mean", (0, 0, 0)), np.float32)
        self.std = np.asarray(pre.get("std", (1, 1, 1)), np.float32)
        self.model_path = resolve_model(self.conf["model"], self.models_dir, "re-ID", self.model_source)
        self.session = onnx_session(self.model_path, {"image": (4, "tensor(float)", {1: 3})},
                                    self.num_threads)
        self.input_hw = fixed_hw(self.session, 2, 3, tuple(self.conf["input_hw"]))

    def __call__(self, image, boxes, joints=None):
        boxes = np.asarray(boxes, np.float32).reshape(-1, 5)
        h, w = self.input_hw
        crops = crop_boxes(image, boxes, (w, h)).astype(np.float32)
        if self.rgb:
            crops = crops[..., ::-1]
        blob = np.ascontiguousarray(((crops - self.mean) / self.std).transpose(0, 3, 1, 2))
        emb = run_batched(self.session, blob)
        return l2_normalize(emb.reshape(len(emb), int(np.prod(emb.shape[1:]))))
