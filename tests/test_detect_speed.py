"""The faster detection paths give what the slower ones gave, value for value, on real frames.

Speed itself is measured by tools/bench_detect.py, never here; these tests check that what was done for it
(weights dequantized once at session creation) changes no output; cameras on worker threads:
test_detect.py::test_parallel_workers_give_the_serial_result.
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_path
from pme_sfm import plugins
from pme_sfm.detect.media import open_media

# Pose2Sim frames with 1 to 3 detected people (cam02 has the most), and every pizza view (4 people each).
POSE2SIM_FRAMES = {"cam02": (0, 24, 40, 80), "cam03": (0, 50)}  # cam02 24: a score one step off


@pytest.fixture(scope="module")
def models_dir():
    return shared_path("models")


@pytest.fixture(scope="module")
def real_images():
    import cv2

    videos = shared_path("data", "pose2sim_single", "videos")
    images = []
    for cam, wanted in POSE2SIM_FRAMES.items():
        images += [image for frame, image in open_media(videos / f"{cam}.mp4").frames(max_frames=max(wanted) + 1)
                   if frame in wanted]
    pizza = shared_path("data", "panoptic_pizza")
    images += [cv2.imread(str(pizza / f"view_{v}.jpg")) for v in range(5)]
    return images


@pytest.fixture(scope="module")
def boxes(models_dir, real_images):
    detector = plugins.create("detector", "yolox", models_dir=models_dir, num_threads=1)
    return [detector(image) for image in real_images]


def optimized_op_counts(model_path, session_config, tmp_path) -> dict[str, int]:
    """Op type -> node count of the graph onnxruntime runs (after its optimisations)."""
    import onnx
    import onnxruntime as ort

    out = tmp_path / "optimized.onnx"
    opts = ort.SessionOptions()
    opts.optimized_model_filepath = str(out)
    opts.log_severity_level = 3
    for key, value in (session_config or {}).items():
        opts.add_session_config_entry(key, value)
    ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
    counts: dict[str, int] = {}
    for node in onnx.load(str(out)).graph.node:
        counts[node.op_type] = counts.get(node.op_type, 0) + 1
    return counts


@pytest.mark.parametrize("backend", ["movenet", "movenet_thunder"])
def test_pose_with_weights_dequantized_once_equals_the_plain_session(backend, models_dir, real_images, boxes):
    pose = plugins.create("pose", backend, models_dir=models_dir, num_threads=1)
    fast = [pose(image, b) for image, b in zip(real_images, boxes)]
    # The session as it was before FOLD_INT8_WEIGHTS: onnxruntime's defaults.
    pose.session = plugins.onnx_session(pose.model_path, {"image": (4, "tensor(uint8)", {0: 1, 3: 3})}, 1)
    plain = [pose(image, b) for image, b in zip(real_images, boxes)]
    assert sum(len(j) for j in plain) >= 25  # people on every image: the comparison covers real joints
    fast, plain = np.concatenate(fast), np.concatenate(plain)
    # Coordinates: float noise on 1920-pixel frames (measured 0 on every joint of the 100 x 4 Pose2Sim frames).
    np.testing.assert_allclose(fast[..., :2], plain[..., :2], atol=1e-3, rtol=0)
    # Scores: Lightning's graph still quantizes its score heatmap to 8 bits, and a score on a rounding edge
    # can land one step (about 0.004) away: 2 of the 11,050 joints of the 100 x 4 Pose2Sim frames did.
    score_diff = np.abs(fast[..., 2] - plain[..., 2])
    assert score_diff.max() <= 0.005 and (score_diff > 1e-5).mean() <= 0.01, score_diff.max()


def test_lightning_weights_are_dequantized_at_session_creation(models_dir, tmp_path):
    # What makes Lightning faster: without the option the graph dequantizes its int8 weights on every run.
    path = models_dir / plugins.get("pose", "movenet").default_conf["model"]
    plain = optimized_op_counts(path, None, tmp_path).get("DequantizeLinear", 0)
    folded = optimized_op_counts(path, plugins.FOLD_INT8_WEIGHTS, tmp_path).get("DequantizeLinear", 0)
    assert plain > 100 and folded < plain / 5, (plain, folded)

