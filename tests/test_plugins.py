"""The plugins registry and each backend, on real views (panoptic_pizza) and synthetic arrays."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_path
from pme_sfm import plugins
from pme_sfm.datasets.pizza import PERSON_BOXES
from pme_sfm.errors import InputError
from pme_sfm.plugins.rtmpose import decode_simcc
from pme_sfm.plugins.yolox import decode_grid, nms

PIZZA = PERSON_BOXES  # the 4 labelled people of the 5 views (pme_sfm/datasets/pizza.py)
# Fully visible, upright people (for the anatomy check).
UPRIGHT = {0: ("D", "A"), 2: ("D", "A", "B"), 4: ("A",)}  # views 1, 3 look down


def iou(a, b) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


@pytest.fixture(scope="module")
def models_dir():
    return shared_path("models")


@pytest.fixture(scope="module")
def pizza():
    import cv2

    folder = shared_path("data", "panoptic_pizza")
    return {v: cv2.imread(str(folder / f"view_{v}.jpg")) for v in PIZZA}


def labelled_boxes(view: int) -> np.ndarray:
    return np.array([(*b, 1.0) for b in PIZZA[view].values()], np.float32)


@pytest.fixture(scope="module")
def movenet(models_dir):
    return plugins.create("pose", "movenet", models_dir=models_dir)


# ----------------------------------------------------------------------------- registry

def test_registry_lists_every_backend():
    assert set(plugins.available("detector")) >= {"yolox"}
    assert set(plugins.available("pose")) >= {"movenet", "rtmpose", "precomputed"}
    assert set(plugins.available("reid")) >= {"reid_onnx", "color_histogram"}


def test_registry_unknown_name_lists_the_available_ones():
    with pytest.raises(InputError, match="available.*yolox"):
        plugins.create("detector", "no_such_detector")


def test_a_new_backend_is_one_registered_class(monkeypatch):
    monkeypatch.setitem(plugins._REGISTRY, "detector", dict(plugins._REGISTRY["detector"]))

    @plugins.register("detector", "whole_image")
    class WholeImage(plugins.Detector):
        default_conf = {"score": 0.5}

        def __call__(self, image):
            h, w = image.shape[:2]
            return np.array([[0, 0, w - 1, h - 1, self.conf["score"]]], np.float32)

    det = plugins.create("detector", "whole_image", {"score": 0.7})
    np.testing.assert_allclose(det(np.zeros((10, 20, 3), np.uint8)), [[0, 0, 19, 9, 0.7]], rtol=1e-6)
    with pytest.raises(ValueError, match="registered twice"):
        plugins.register("detector", "whole_image")(type("Other", (plugins.Detector,), {}))
    with pytest.raises(InputError, match="unknown option.*'scor'"):
        plugins.create("detector", "whole_image", {"scor": 1})


def _installed_distribution(site: Path, entry_points: str, modules: dict[str, str]) -> None:
    """A package installed the way pip leaves one: modules plus a dist-info with entry_points.txt."""
    for name, source in modules.items():
        (site / f"{name}.py").write_text(source)
    info = site / "pme_sfm_test_backend-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: pme_sfm_test_backend\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(entry_points)


def test_a_backend_from_another_package_registers_through_the_entry_point(tmp_path, monkeypatch, caplog):
    _installed_distribution(tmp_path, "[pme_sfm.plugins]\nflat = flat_detector\nbroken = broken_backend\n", {
        "flat_detector": (
            "import numpy as np\n"
            "from pme_sfm import plugins\n"
            "@plugins.register('detector', 'flat_field')\n"
            "class FlatField(plugins.Detector):\n"
            "    def __call__(self, image):\n"
            "        return np.zeros((0, 5), np.float32)\n"),
        "broken_backend": "raise RuntimeError('this backend needs a GPU')\n",
    })
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(plugins._REGISTRY, "detector", dict(plugins._REGISTRY["detector"]))
    monkeypatch.setattr(plugins, "_discovered", False)
    with caplog.at_level(logging.WARNING, logger=plugins.__name__):
        assert "flat_field" in plugins.available("detector")
    assert "yolox" in plugins.available("detector")
    assert plugins.create("detector", "flat_field")(np.zeros((4, 4, 3), np.uint8)).shape == (0, 5)
    assert "'broken'" in caplog.text and "this backend needs a GPU" in caplog.text


# ----------------------------------------------------------------------------- model files

def test_missing_model_names_the_path_and_the_source(tmp_path, monkeypatch):
    monkeypatch.delenv(plugins.MODELS_ENV, raising=False)
    with pytest.raises(InputError) as e:
        plugins.create("detector", "yolox", models_dir=tmp_path)
    msg = str(e.value)
    assert str(tmp_path / "yolox_nano.onnx") in msg and "Get it from" in msg and "YOLOX" in msg


def test_models_dir_from_environment(models_dir, monkeypatch):
    monkeypatch.setenv(plugins.MODELS_ENV, str(models_dir))
    det = plugins.create("detector", "yolox")
    assert det.model_path == models_dir / "yolox_nano.onnx"


@pytest.mark.parametrize("kind,name,wrong_file", [
    ("detector", "yolox", "movenet_lightning_int8w_floatact.onnx"),
    ("pose", "movenet", "yolox_nano.onnx"),
])
def test_wrong_model_signature_is_named(models_dir, kind, name, wrong_file):
    with pytest.raises(InputError) as e:
        plugins.create(kind, name, {"model": wrong_file}, models_dir=models_dir)
    msg = str(e.value)
    assert wrong_file in msg and "expected" in msg and "got" in msg


def test_not_an_onnx_file(tmp_path):
    bad = tmp_path / "broken.onnx"
    bad.write_text("not a model")
    with pytest.raises(InputError, match="broken.onnx.*not a loadable ONNX"):
        plugins.create("reid", "reid_onnx", {"model": str(bad)})


# ----------------------------------------------------------------------------- YOLOX

def test_yolox_grid_decoding_and_nms():
    raw = np.zeros((3549, 85), np.float32)
    # Anchor 52*3 + 5 on stride 8 is grid cell (x=5, y=3); offsets 0.5 and log-size 0 -> 8 px box.
    raw[52 * 3 + 5, :4] = (0.5, 0.5, 0.0, np.log(4.0))
    cxcywh = decode_grid(raw, (416, 416))
    np.testing.assert_allclose(cxcywh[52 * 3 + 5], [44.0, 28.0, 8.0, 32.0])
    # First stride-32 anchor is cell (0, 0) with stride 32.
    np.testing.assert_allclose(cxcywh[52 * 52 + 26 * 26, :2], [0.0, 0.0])
    boxes = np.array([[0, 0, 10, 10], [1, 1, 10, 10], [20, 20, 30, 30]], float)
    assert nms(boxes, np.array([0.9, 0.8, 0.7]), 0.5).tolist() == [0, 2]
    assert nms(boxes, np.array([0.7, 0.8, 0.9]), 0.5).tolist() == [2, 1]


def test_yolox_finds_the_four_people_in_each_pizza_view(models_dir, pizza):
    det = plugins.create("detector", "yolox", {"score_threshold": 0.15}, models_dir=models_dir)
    confident = 0
    for view, image in pizza.items():
        boxes = det(image)
        assert boxes.shape[1] == 5 and boxes.dtype == np.float32
        h, w = image.shape[:2]
        assert (boxes[:, [0, 2]] >= 0).all() and (boxes[:, [0, 2]] <= w - 1).all()
        assert (boxes[:, [1, 3]] >= 0).all() and (boxes[:, [1, 3]] <= h - 1).all()
        assert np.all(np.diff(boxes[:, 4]) <= 0), "boxes are returned best first"
        for person, ref in PIZZA[view].items():
            overlaps = [iou(b, ref) for b in boxes]
            best = int(np.argmax(overlaps))
            assert overlaps[best] > 0.5, f"view {view}: person {person} not found ({max(overlaps):.2f})"
            confident += boxes[best, 4] >= 0.3
    # Occluded people score low; the default threshold (0.3) still keeps most of the 20.
    assert confident >= 17


# ----------------------------------------------------------------------------- poses

@pytest.mark.parametrize("backend", ["movenet", "movenet_thunder"])
def test_movenet_joints_inside_boxes_in_anatomical_order(backend, models_dir, pizza):
    from pme_sfm.skeleton import JOINT_INDEX as J

    movenet = plugins.create("pose", backend, models_dir=models_dir)
    assert movenet.input_hw == {"movenet": (192, 192), "movenet_thunder": (256, 256)}[backend]
    for view, image in pizza.items():
        boxes = labelled_boxes(view)
        joints = movenet(image, boxes)
        assert joints.shape == (len(boxes), 17, 3)
        assert ((joints[..., 2] >= 0) & (joints[..., 2] <= 1)).all()
        for name, box, kp in zip(PIZZA[view], boxes, joints):
            good = kp[:, 2] > 0.3
            assert good.sum() >= 3, f"view {view} person {name}: only {good.sum()} confident joints"
            margin = 0.1 * (box[3] - box[1])
            inside = ((kp[good, 0] > box[0] - margin) & (kp[good, 0] < box[2] + margin)
                      & (kp[good, 1] > box[1] - margin) & (kp[good, 1] < box[3] + margin))
            # Occluded people lend a few joints to whoever stands in front of them (Thunder more so:
            # 8 of 12 confident joints of the half-hidden person C in view 3 stay in the box).
            min_inside = {"movenet": 0.75, "movenet_thunder": 0.65}[backend]
            assert inside.mean() > min_inside, f"view {view} person {name}: joints outside the box"
            if name in UPRIGHT.get(view, ()):
                assert inside.all() and good.sum() >= 8, f"view {view} person {name}: {kp}"
                y = kp[:, 1]
                assert max(y[J["l_shoulder"]], y[J["r_shoulder"]]) < min(y[J["l_hip"]], y[J["r_hip"]])
                assert max(y[J["l_hip"]], y[J["r_hip"]]) < min(y[J["l_ankle"]], y[J["r_ankle"]])
                assert y[J["nose"]] < min(y[J["l_shoulder"]], y[J["r_shoulder"]])
                assert kp[list(range(5, 13)), 2].mean() > 0.25


def test_movenet_thunder_at_its_crop_puts_joints_closer_to_the_calibration_than_lightning(models_dir, pizza,
                                                                                          tmp_path):
    """Each backend at its own default crop (Thunder's measured for its 256 px input, docs/results.md) on the
    labelled pizza people: each joint triangulated with the Panoptic calibration from its other views
    reprojects closer to Thunder's joint (median 12.7 px) than to Lightning's (15.0 px)."""
    from pme_sfm.datasets.convert import main as convert
    from pme_sfm.evaluation.camera_metrics import leave_one_out_reprojection_px
    from pme_sfm.scene import read_gt
    from pme_sfm.scene.cameras import read_cameras
    from pme_sfm.skeleton import BODY_JOINTS

    scene = convert("pizza", shared_path("data", "panoptic_pizza"), tmp_path / "scene", {})
    cameras, gt = read_cameras(scene / "cameras.json"), read_gt(scene)
    crop = {b: plugins.get("pose", b).default_conf["crop_scale"] for b in ("movenet", "movenet_thunder")}
    assert crop["movenet_thunder"] < crop["movenet"]
    medians = {}
    for backend in crop:
        estimator = plugins.create("pose", backend, models_dir=models_dir)
        views = {f"view_{v}": dict(zip(PIZZA[v], estimator(pizza[v], labelled_boxes(v)))) for v in PIZZA}
        err = leave_one_out_reprojection_px(views, cameras, gt.cam_from_world, 0.3, BODY_JOINTS)
        assert len(err) > 100, backend
        medians[backend] = float(np.median(err))
    assert medians["movenet_thunder"] < medians["movenet"] - 1.0, medians


def test_movenet_no_boxes(movenet):
    assert movenet(np.zeros((64, 64, 3), np.uint8), np.zeros((0, 5))).shape == (0, 17, 3)


def test_crop_affine_maps_box_centre_to_crop_centre_and_keeps_the_square():
    M = plugins.crop_affine(np.array([100, 50, 140, 250]), (192, 192), 1.25)
    np.testing.assert_allclose(plugins.apply_affine(M, [[120, 150]]), [[95.5, 95.5]])
    # Side = 1.25 x max(w, h) = 250 px -> 192 crop px.
    np.testing.assert_allclose(M[0, 0], 192 / 250)
    back = plugins.apply_affine(plugins.invert_affine(M), plugins.apply_affine(M, [[3.0, 7.0]]))
    np.testing.assert_allclose(back, [[3.0, 7.0]])


def test_rtmpose_simcc_decoding_synthetic():
    """Not real RTMPose weights (none on this machine): SimCC decoding + crop mapping on synthetic arrays."""
    rng = np.random.default_rng(0)
    n, j, w, h, ratio = 2, 17, 192, 256, 2.0
    xs, ys = rng.uniform(0, w - 1, (n, j)), rng.uniform(0, h - 1, (n, j))
    bins_x, bins_y = np.arange(int(w * ratio)), np.arange(int(h * ratio))
    peak = rng.uniform(0.3, 0.9, (n, j))
    simcc_x = peak[..., None] * np.exp(-0.5 * ((bins_x - xs[..., None] * ratio) / 3) ** 2)
    simcc_y = np.exp(-0.5 * ((bins_y - ys[..., None] * ratio) / 3) ** 2)
    simcc_y[0, 3] = -1.0  # a joint the model did not see
    out = decode_simcc(simcc_x, simcc_y, ratio)
    assert out.shape == (n, j, 3)
    seen = np.ones((n, j), bool)
    seen[0, 3] = False
    np.testing.assert_allclose(out[..., 0], xs, atol=0.5 / ratio + 1e-6)
    np.testing.assert_allclose(out[..., 1][seen], ys[seen], atol=0.5 / ratio + 1e-6)
    expect = peak.copy()
    expect[0, 3] = 0.0
    np.testing.assert_allclose(out[..., 2], expect, atol=0.02)  # peaks fall between bins
    # Crop pixels back to the image through the same affine the backend uses.
    from pme_sfm.plugins.movenet import crop_to_image

    box = np.array([300, 100, 400, 400, 1.0])
    M = plugins.crop_affine(box, (w, h), 1.25)
    image_xy = np.array([[[350.0, 250.0], [320.0, 120.0]]])
    crop_xy = plugins.apply_affine(M, image_xy[0])[None]
    np.testing.assert_allclose(crop_to_image(crop_xy, M[None]), image_xy)
    with pytest.raises(ValueError, match="simcc_x.shape"):
        decode_simcc(np.zeros((1, 17)), np.zeros((1, 17, 4)))


def test_rtmpose_missing_model_names_the_source(tmp_path):
    with pytest.raises(InputError, match="rtmpose.*Get it from.*mmpose"):
        plugins.create("pose", "rtmpose", models_dir=tmp_path)


def _simcc_test_model(path, split_ratio: int = 2) -> None:
    """An ONNX model with RTMPose's signature whose every joint sits on the crop's reddest pixel:
    input "input" [N x 3 x 256 x 192] (normalised RGB), outputs simcc_x [N x 17 x 384] = the red
    channel's column maxima, simcc_y [N x 17 x 512] = its row maxima, each bin repeated twice."""
    import onnx
    from onnx import TensorProto, helper

    def const(name, values):
        return helper.make_node("Constant", [], [name], value=helper.make_tensor(
            name + "_v", TensorProto.INT64, [len(values)], values))

    nodes = [const("c0", [0]), const("c1", [1]), const("ax1", [1]), const("shape", [0, 1, -1]),
             const("expand", [1, 17, 1]), const("ax_last", [-1]),
             helper.make_node("Slice", ["input", "c0", "c1", "ax1"], ["red"])]
    for axis, reduce_axis, out in ((3, 2, "simcc_x"), (2, 3, "simcc_y")):
        p = f"p{axis}"
        nodes += [helper.make_node("ReduceMax", ["red"], [p], axes=[reduce_axis], keepdims=0),  # [N x 1 x L]
                  helper.make_node("Unsqueeze", [p, "ax_last"], [p + "u"]),
                  helper.make_node("Concat", [p + "u"] * split_ratio, [p + "c"], axis=-1),
                  helper.make_node("Reshape", [p + "c", "shape"], [p + "r"]),
                  helper.make_node("Expand", [p + "r", "expand"], [out])]
    graph = helper.make_graph(
        nodes, "simcc_test",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, ["N", 3, 256, 192])],
        [helper.make_tensor_value_info("simcc_x", TensorProto.FLOAT, ["N", 17, 384]),
         helper.make_tensor_value_info("simcc_y", TensorProto.FLOAT, ["N", 17, 512])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def test_rtmpose_backend_runs_an_onnx_model_of_its_signature(tmp_path):
    """No RTMPose weights exist on this machine: a model with RTMPose's exact input/outputs runs
    through the backend (onnxruntime session, RGB normalisation, affine crops, SimCC decoding, back to
    image pixels) and puts each person's joints on the red blob inside that person's box."""
    _simcc_test_model(tmp_path / "rtmpose_test.onnx")
    pose = plugins.create("pose", "rtmpose", {"model": "rtmpose_test.onnx"}, models_dir=tmp_path)
    assert pose.input_hw == (256, 192)
    image = np.zeros((480, 640, 3), np.uint8)
    yy, xx = np.mgrid[:480, :640]
    blobs = [(150.0, 200.0), (470.0, 300.0)]  # (x, y), one per person box
    for bx, by in blobs:
        blob = np.exp(-((xx - bx) ** 2 + (yy - by) ** 2) / (2 * 4.0 ** 2))
        image[..., 2] = np.maximum(image[..., 2], (255 * blob).astype(np.uint8))  # red in BGR
    image[..., 0] = 255 * (xx == 10)  # a blue line: must not count, the model reads red only
    boxes = np.array([[90, 60, 230, 420, 0.9], [400, 150, 540, 460, 0.8]], np.float32)
    joints = pose(image, boxes)
    assert joints.shape == (2, 17, 3)
    for person, (bx, by) in enumerate(blobs):
        np.testing.assert_allclose(joints[person, :, 0], bx, atol=3)
        np.testing.assert_allclose(joints[person, :, 1], by, atol=3)
    assert (joints[..., 2] == 1).all()  # normalised red 255 -> 2.2, clipped to a score of 1
    assert pose(image, np.zeros((0, 5))).shape == (0, 17, 3)


# ----------------------------------------------------------------------------- re-ID

def _cross_view_similarity(reid, movenet, pizza):
    feats, ids, views = [], [], []
    for view, image in pizza.items():
        boxes = labelled_boxes(view)
        e = reid(image, boxes, movenet(image, boxes))
        np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
        feats.append(e)
        ids += list(PIZZA[view])
        views += [view] * len(boxes)
    e, ids, views = np.concatenate(feats), np.array(ids), np.array(views)
    sim = e @ e.T
    cross, same = views[:, None] != views[None], ids[:, None] == ids[None]
    # Nearest neighbour in each other view: how often is it the same person?
    hits = [ids[np.flatnonzero(views == v)[np.argmax(sim[i, views == v])]] == ids[i]
            for i in range(len(e)) for v in set(views.tolist()) - {views[i]}]
    return sim[cross & same].mean(), sim[cross & ~same].mean(), np.mean(hits)


@pytest.mark.slow
def test_reid_onnx_same_person_more_similar_across_views(models_dir, movenet, pizza):
    reid = plugins.create("reid", "reid_onnx", models_dir=models_dir)
    same, diff, nn = _cross_view_similarity(reid, movenet, pizza)
    # The models README measured 0.37 vs 0.08 on these views.
    assert same > 0.3 and diff < 0.15 and same - diff > 0.2
    assert nn > 0.7  # chance is 0.25


def test_color_histogram_same_person_more_similar_across_views(movenet, pizza):
    reid = plugins.create("reid", "color_histogram")
    same, diff, nn = _cross_view_similarity(reid, movenet, pizza)
    assert same - diff > 0.1 and nn > 0.5  # weaker than a learnt embedding, well above chance 0.25


def test_color_histogram_without_joints_and_degenerate_boxes():
    reid = plugins.create("reid", "color_histogram")
    image = np.zeros((100, 60, 3), np.uint8)
    image[:50] = (0, 0, 255)
    image[50:] = (255, 0, 0)
    boxes = np.array([[0, 0, 59, 99, 1], [10, 10, 50, 90, 1], [70, 0, 80, 10, 1]], np.float32)
    e = reid(image, boxes)
    assert e.shape == (3, reid.dim)
    assert e[0] @ e[1] > 0.95          # the same two-colour figure, another box
    assert not e[2].any()              # a box outside the image has no colours


def test_reid_batch_of_none(models_dir):
    reid = plugins.create("reid", "reid_onnx", models_dir=models_dir)
    assert reid(np.zeros((64, 64, 3), np.uint8), np.zeros((0, 5))).shape[0] == 0


# ----------------------------------------------------------------------------- precomputed

def test_precomputed_reads_openpose_and_coco(tmp_path):
    kp = np.arange(17 * 3, dtype=float).reshape(17, 3) % 7
    (tmp_path / "cam_a").mkdir()
    (tmp_path / "cam_a" / "clip_000004_keypoints.json").write_text(json.dumps(
        {"people": [{"pose_keypoints_2d": kp.ravel().tolist()}]}))
    (tmp_path / "cam_b.json").write_text(json.dumps({
        "images": [{"id": 11, "file_name": "frame_0007.jpg"}],
        "annotations": [{"image_id": 11, "keypoints": kp.ravel().tolist()}] * 2}))
    pose = plugins.create("pose", "precomputed", {"path": str(tmp_path)})
    assert pose.provides_people
    np.testing.assert_allclose(pose.people("cam_a", 4)[0], kp)
    assert pose.people("cam_a", 5).shape == (0, 17, 3)
    got = pose.people("cam_b", 7)
    assert got.shape == (2, 17, 3) and (got[..., 2] <= 1).all()
    with pytest.raises(InputError, match="cam_c"):
        pose.people("cam_c", 0)
    with pytest.raises(InputError, match="needs the keypoint folder"):
        plugins.create("pose", "precomputed")


def test_movenet_joints_outside_their_box_are_flagged():
    from pme_sfm.plugins.movenet import joints_outside_boxes

    boxes = np.array([[100, 100, 200, 300, 0.9]])  # longer side 200 -> margin 20 px at 0.1
    joints = np.array([[[150, 200, 1], [215, 200, 1], [225, 200, 1], [150, 79, 1], [150, 321, 1]]], float)
    assert joints_outside_boxes(joints, boxes, 0.1).tolist() == [[False, False, True, True, True]]


def test_movenet_box_gating_zeroes_scores_of_joints_on_a_neighbour(models_dir, pizza):
    # view_4: a single-person model puts some joints of the man in front on his neighbours
    image, boxes = pizza[4], labelled_boxes(4)
    plain = plugins.create("pose", "movenet", models_dir=models_dir)(image, boxes)
    gated = plugins.create("pose", "movenet", {"max_outside_box_frac": 0.1}, models_dir=models_dir)(image, boxes)
    np.testing.assert_array_equal(plain[..., :2], gated[..., :2])
    changed = plain[..., 2] != gated[..., 2]
    assert changed.any() and (gated[..., 2][changed] == 0).all()


def test_duplicate_poses_drop_repeats_keep_close_neighbours():
    rng = np.random.default_rng(0)
    body = np.concatenate([rng.uniform(0, 300, (17, 2)), np.full((17, 1), 0.9)], 1)
    head_only = body.copy()
    head_only[5:, 2] = 0.05  # a head box: the same face joints, nothing else confident
    head_only[:5, :2] += 2.0
    neighbour = body.copy()
    neighbour[:, :2] += 40.0  # someone standing close: 0.1 of the size away
    dup = plugins.duplicate_poses(np.stack([head_only, body, neighbour]))
    assert dup.tolist() == [True, False, False]
    assert plugins.duplicate_poses(np.zeros((0, 17, 3))).tolist() == []
