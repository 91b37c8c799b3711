"""RTMPose top-down pose (ONNX export from MMPose/rtmlib; SimCC outputs ``simcc_x``, ``simcc_y``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pme_sfm.plugins import PoseEstimator, fixed_hw, onnx_session, register, resolve_model
from pme_sfm.plugins.movenet import crop_people, crop_to_image
from pme_sfm.errors import InputError
from pme_sfm.options import Kind, ListOf, Number, TEXT

IMAGENET_MEAN_RGB = np.array([123.675, 116.28, 103.53], np.float32)
IMAGENET_STD_RGB = np.array([58.395, 57.12, 57.375], np.float32)


def decode_simcc(simcc_x: np.ndarray, simcc_y: np.ndarray, split_ratio: float = 2.0) -> np.ndarray:
    """SimCC vectors [N x J x Wx], [N x J x Hy] -> joints [N x J x 3] (x, y, score) in input pixels.

    Location = argmax / split_ratio per axis; score = the smaller of the two maxima (as MMPose),
    clipped to [0, 1]; joints with a non-positive maximum get score 0.
    """
    simcc_x, simcc_y = np.asarray(simcc_x, np.float32), np.asarray(simcc_y, np.float32)
    if simcc_x.ndim != 3 or simcc_y.ndim != 3 or simcc_x.shape[:2] != simcc_y.shape[:2]:
        raise ValueError(f"{simcc_x.shape=} {simcc_y.shape=} but expected [N x J x Wx], [N x J x Hy]")
    x = simcc_x.argmax(-1) / split_ratio
    y = simcc_y.argmax(-1) / split_ratio
    score = np.minimum(simcc_x.max(-1), simcc_y.max(-1))
    score = np.where(score > 0, np.clip(score, 0, 1), 0)
    return np.stack([x, y, score], -1).astype(np.float32)


@register("pose", "rtmpose")
class RTMPose(PoseEstimator):
    default_conf = {
        "model": "rtmpose-m_simcc-body7_pt-body7_420e-256x192.onnx",  # file name in --models-dir, or path
        "crop_scale": 1.25,   # box grown by this factor after padding to the input aspect ratio
        "split_ratio": 2.0,   # SimCC bins per input pixel
        "input_hw": [256, 192],  # used only when the model's input size is dynamic
    }
    option_constraints = {"model": (TEXT, Kind(Path)), "crop_scale": Number(0.5, 5),
                          "split_ratio": Number(0.5, 16), "input_hw": ListOf(Number(8, 4096, integer=True), length=2)}
    model_source = ("an RTMPose body model exported to ONNX (COCO-17 keypoints, SimCC outputs), e.g. "
                    "rtmpose-m 256x192 from https://github.com/open-mmlab/mmpose/tree/main/projects/rtmpose "
                    "(the 'onnx' SDK zips) or the rtmlib model links")

    def _setup(self):
        self.model_path = resolve_model(self.conf["model"], self.models_dir, "RTMPose pose",
                                        self.model_source)
        self.session = onnx_session(self.model_path, {"image": (4, "tensor(float)", {1: 3})},
                                    self.num_threads)
        self.input_hw = fixed_hw(self.session, 2, 3, tuple(self.conf["input_hw"]))
        names = [o.name for o in self.session.get_outputs()]
        if len(names) != 2:
            raise InputError(f"{self.model_path}: expected two SimCC outputs (simcc_x, simcc_y), got {names}")
        # Output order by name when the export kept the names, else graph order (x first).
        self.output_names = (["simcc_x", "simcc_y"] if {"simcc_x", "simcc_y"} <= set(names) else names)

    def preprocess(self, image: np.ndarray, boxes: np.ndarray):
        """Affine crops -> (blob [N x 3 x H x W] float32, image->crop affines [N x 2 x 3])."""
        h, w = self.input_hw
        crops, mats = crop_people(image, boxes, (w, h), self.conf["crop_scale"])
        rgb = crops[..., ::-1].astype(np.float32)
        blob = ((rgb - IMAGENET_MEAN_RGB) / IMAGENET_STD_RGB).transpose(0, 3, 1, 2)
        return np.ascontiguousarray(blob), mats

    def __call__(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        boxes = np.asarray(boxes, np.float32).reshape(-1, 5)
        if not len(boxes):
            return np.zeros((0, 17, 3), np.float32)
        blob, mats = self.preprocess(image, boxes)
        inp = self.session.get_inputs()[0]
        if isinstance(inp.shape[0], int) and inp.shape[0] == 1:
            outs = [self.session.run(self.output_names, {inp.name: blob[i:i + 1]}) for i in range(len(blob))]
            sx, sy = np.concatenate([o[0] for o in outs]), np.concatenate([o[1] for o in outs])
        else:
            sx, sy = self.session.run(self.output_names, {inp.name: blob})
        joints = decode_simcc(sx, sy, self.conf["split_ratio"])
        joints[..., :2] = crop_to_image(joints[..., :2], mats)
        return joints
