"""Backends of the ``detect`` stage: person detectors, 2D pose estimators, re-ID embedders.

Interfaces (all pixels in OpenCV's convention: the centre of the top-left pixel is (0, 0)):

- ``Detector(image) -> boxes [N x 5]`` (x1, y1, x2, y2, score), image BGR uint8 [H x W x 3].
- ``PoseEstimator(image, boxes) -> joints [N x 17 x 3]`` (x, y, score), COCO-17 order.
- ``ReID(image, boxes, joints=None) -> embeddings [N x D]``, each row L2-normalised.

A backend is one small file in this package that subclasses one of these and registers
itself by name with ``@register("detector" | "pose" | "reid", "<name>")``; ``create`` finds it
by name (every module of the package is imported on first look-up). A backend in another installed
package registers through the entry point group ``pme_sfm.plugins`` (``[options.entry_points]
pme_sfm.plugins = my_detector = my_package.my_detector`` in its setup.cfg): the module named is imported on
first look-up and registers itself with the same decorator. Model files are explicit
paths: ``resolve_model(conf, models_dir)`` looks for the file as given, then in ``models_dir``,
then in ``$PME_SFM_MODELS``; nothing is ever downloaded.
"""
from __future__ import annotations

import importlib
import importlib.metadata
import logging
import os
import pkgutil
from pathlib import Path

import numpy as np

from pme_sfm.errors import InputError
from pme_sfm.options import merge_options

logger = logging.getLogger(__name__)

MODELS_ENV = "PME_SFM_MODELS"
ENTRY_POINT_GROUP = "pme_sfm.plugins"
KINDS = ("detector", "pose", "reid")
_REGISTRY: dict[str, dict[str, type]] = {kind: {} for kind in KINDS}
_discovered = False


def register(kind: str, name: str):
    """Class decorator: make a backend available as ``create(kind, name)``."""
    if kind not in _REGISTRY:
        raise ValueError(f"unknown plugin kind {kind!r}; known: {KINDS}")

    def wrap(cls):
        if name in _REGISTRY[kind] and _REGISTRY[kind][name] is not cls:
            raise ValueError(f"{kind} backend {name!r} registered twice "
                             f"({_REGISTRY[kind][name].__module__} and {cls.__module__})")
        _REGISTRY[kind][name] = cls
        cls.name = name
        return cls

    return wrap


def _discover() -> None:
    # Backends register on import; importing every module here keeps "one new file" enough.
    global _discovered
    if _discovered:
        return
    for info in pkgutil.iter_modules(__path__):
        if not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}")
    for entry in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            entry.load()
        except Exception as e:  # a broken third-party backend must not take the built-in ones down
            logger.warning("backend entry point %r (%s) of group %s failed to load and is ignored: %s: %s",
                           entry.name, entry.value, ENTRY_POINT_GROUP, type(e).__name__, e)
    _discovered = True


def available(kind: str) -> list[str]:
    """Names of the registered backends of one kind, sorted."""
    _discover()
    return sorted(_REGISTRY[kind])


def get(kind: str, name: str) -> type:
    _discover()
    if kind not in _REGISTRY:
        raise ValueError(f"unknown plugin kind {kind!r}; known: {KINDS}")
    if name not in _REGISTRY[kind]:
        raise InputError(f"unknown {kind} backend {name!r}; available: {available(kind)}")
    return _REGISTRY[kind][name]


def create(kind: str, name: str, conf: dict | None = None, models_dir: str | Path | None = None,
           num_threads: int = 0):
    """Instantiate the backend ``name`` of ``kind`` with ``conf`` (merged into its default_conf)."""
    return get(kind, name)(conf, models_dir=models_dir, num_threads=num_threads)


# ----------------------------------------------------------------------------- base classes

class Plugin:
    """Common base: ``default_conf`` merged with the user's conf; unknown keys are an error."""

    name = "?"
    kind = "?"
    default_conf: dict = {}
    option_constraints: dict = {}  # per key of default_conf (pme_sfm.options); checked on creation
    # Where a user gets the model file(s) this backend needs (shown when a file is missing).
    model_source = ""

    def __init__(self, conf: dict | None = None, models_dir: str | Path | None = None,
                 num_threads: int = 0):
        self.conf = merge_options(conf, self.default_conf, f"{self.kind} backend {self.name!r}",
                                  self.option_constraints)
        self.models_dir = models_dir
        self.num_threads = int(num_threads)
        self._setup()

    def _setup(self) -> None:
        """Load models / check the conf (called once by ``__init__``)."""


class Detector(Plugin):
    kind = "detector"

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """BGR uint8 [H x W x 3] -> person boxes [N x 5] (x1, y1, x2, y2, score)."""
        raise NotImplementedError


class PoseEstimator(Plugin):
    kind = "pose"
    # True for backends that read joints from disk instead of looking at the image (no detector).
    provides_people = False

    def __call__(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """BGR image + boxes [N x 5] -> joints [N x 17 x 3] (x, y, score) in image pixels."""
        raise NotImplementedError

    def people(self, camera: str, frame: int) -> np.ndarray:
        """Joints [N x 17 x 3] known for (camera, frame); only when ``provides_people``."""
        raise NotImplementedError(f"pose backend {self.name!r} needs an image and boxes")


class ReID(Plugin):
    kind = "reid"

    def __call__(self, image: np.ndarray, boxes: np.ndarray,
                 joints: np.ndarray | None = None) -> np.ndarray:
        """BGR image + boxes [N x 5] (+ joints [N x 17 x 3]) -> L2-normalised embeddings [N x D]."""
        raise NotImplementedError


# ----------------------------------------------------------------------------- model files

def resolve_model(path_or_name: str | Path, models_dir: str | Path | None, what: str,
                  source: str) -> Path:
    """The model file: as given (absolute or relative), else in ``models_dir``, else in $PME_SFM_MODELS.

    Raises InputError naming every place looked at and where to get the model.
    """
    given = Path(path_or_name).expanduser()
    candidates = [given]
    if not given.is_absolute():
        for base in (models_dir, os.environ.get(MODELS_ENV)):
            if base:
                candidates.append(Path(base).expanduser() / given)
    for p in candidates:
        if p.is_file():
            return p
    looked = ", ".join(str(p) for p in dict.fromkeys(candidates))
    hint = "" if models_dir or os.environ.get(MODELS_ENV) else \
        f" (no --models-dir given and ${MODELS_ENV} is not set)"
    raise InputError(f"{what} model file not found: looked at {looked}{hint}. "
                     f"Get it from: {source}")


def onnx_session(path: Path, expected: dict[str, tuple], num_threads: int = 0,
                 session_config: dict[str, str] | None = None):
    """An onnxruntime CPU session for ``path`` whose inputs match ``expected``.

    expected: {description: (rank, dtype, {axis: size})}, one entry per input in graph order;
    e.g. {"image": (4, "tensor(float)", {1: 3})}. A mismatch raises an InputError naming the file,
    the expected and the actual signature. session_config: onnxruntime session config entries
    (``SessionOptions.add_session_config_entry``), e.g. ``FOLD_INT8_WEIGHTS``.
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if num_threads:
        opts.intra_op_num_threads = int(num_threads)
        opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    for key, value in (session_config or {}).items():
        opts.add_session_config_entry(key, value)
    try:
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own types for corrupt/unsupported files
        raise InputError(f"{path}: not a loadable ONNX model ({type(e).__name__}: {e})") from None
    inputs = sess.get_inputs()
    actual = ", ".join(f"{i.name} {i.type} {list(i.shape)}" for i in inputs)
    want = ", ".join(f"{desc}: rank {rank} {dtype}"
                     + "".join(f" dim{ax}={size}" for ax, size in dims.items())
                     for desc, (rank, dtype, dims) in expected.items())
    ok = len(inputs) == len(expected)
    for inp, (rank, dtype, dims) in zip(inputs, expected.values()):
        ok &= len(inp.shape) == rank and inp.type == dtype
        ok &= all(_dim_ok(inp.shape, ax, size) for ax, size in dims.items())
    if not ok:
        raise InputError(f"{path}: wrong model input signature; expected {want}; got {actual}. "
                         "Is this the right model file for this backend?")
    return sess


# For a model with int8 weights and float activations (MoveNet Lightning: 162 DequantizeLinear on weights, a few
# Q/DQ pairs left on activations): onnxruntime keeps Q/DQ nodes for its int8 kernels and so dequantizes every
# weight on every run; without its Q/DQ handling, constant folding dequantizes them once when the session is
# created. The same joints (a score on an 8-bit rounding edge can move one step, tests/test_detect_speed.py), in
# about half the CPU time (docs/results.md). Not for a model quantized throughout, whose int8 kernels it turns off.
FOLD_INT8_WEIGHTS = {"session.disable_quant_qdq": "1"}


def _dim_ok(shape: list, axis: int, size: int) -> bool:
    # Symbolic (str) or unknown (None) dimensions accept any size.
    return len(shape) > axis and (not isinstance(shape[axis], int) or shape[axis] == size)


def fixed_hw(sess, h_axis: int, w_axis: int, default_hw: tuple[int, int]) -> tuple[int, int]:
    """The (H, W) input size of an ONNX session, or ``default_hw`` for dynamic axes."""
    shape = sess.get_inputs()[0].shape
    h, w = shape[h_axis], shape[w_axis]
    return (h if isinstance(h, int) else default_hw[0], w if isinstance(w, int) else default_hw[1])


def run_batched(sess, batch: np.ndarray) -> np.ndarray:
    """Run a single-input session on a batch [B x ...]; one run when the batch axis is dynamic."""
    inp = sess.get_inputs()[0]
    if len(batch) == 0:
        return np.zeros((0,) + tuple(d if isinstance(d, int) else 0
                                     for d in sess.get_outputs()[0].shape[1:]), np.float32)
    if isinstance(inp.shape[0], int) and inp.shape[0] == 1:
        # Exported with batch 1 (e.g. the Intel OMZ files): run crop by crop on one session.
        return np.concatenate([sess.run(None, {inp.name: batch[i:i + 1]})[0]
                               for i in range(len(batch))])
    return sess.run(None, {inp.name: batch})[0]


# ----------------------------------------------------------------------------- shared geometry

def l2_normalize(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Rows of ``x`` [N x D] scaled to unit length (all-zero rows stay zero)."""
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), eps)


def boxes_from_joints(joints: np.ndarray, min_score: float = 0.05, margin: float = 0.1) -> np.ndarray:
    """Boxes [N x 5] around the confident joints [N x 17 x 3] (score = mean joint score)."""
    boxes = np.zeros((len(joints), 5), np.float32)
    for i, kp in enumerate(joints):
        ok = kp[:, 2] > min_score
        if not ok.any():
            continue
        lo, hi = kp[ok, :2].min(0), kp[ok, :2].max(0)
        pad = margin * (hi - lo).max()
        boxes[i] = (*(lo - pad), *(hi + pad), kp[ok, 2].mean())
    return boxes


def duplicate_poses(joints: np.ndarray, max_dist_frac: float = 0.05, min_common: int = 3,
                    min_score: float = 0.2) -> np.ndarray:
    """[N] True for poses [N x 17 x 3] that repeat a better one (pose non-maximum suppression).

    Two poses are one person when the median distance of their joints that both score >=
    ``min_score`` (at least ``min_common`` of them) is below ``max_dist_frac`` x the diagonal of
    the larger pose's joints. A detector that boxes a head and a body, or an occluded person
    whose crop the pose model fills with the person in front, gives such repeats: on the pizza
    views repeats lie within 0.03 of the size, neighbours standing close 0.1 or more apart.
    Of a group the pose with the highest sum of joint scores is kept.
    """
    joints = np.asarray(joints, np.float64).reshape(-1, 17, 3)
    ok = joints[..., 2] >= min_score
    strength = np.where(ok, joints[..., 2], 0).sum(1)
    size = np.zeros(len(joints))
    for i, (kp, m) in enumerate(zip(joints, ok)):
        if m.sum() >= 2:
            size[i] = np.linalg.norm(kp[m, :2].max(0) - kp[m, :2].min(0))
    dup = np.zeros(len(joints), bool)
    for i in np.argsort(-strength, kind="stable"):
        if dup[i]:
            continue
        for j in range(len(joints)):
            if j == i or dup[j] or strength[j] > strength[i]:
                continue
            common = ok[i] & ok[j]
            if common.sum() < min_common:
                continue
            d = np.median(np.linalg.norm(joints[i, common, :2] - joints[j, common, :2], axis=1))
            if d < max_dist_frac * max(size[i], size[j]):
                dup[j] = True
    return dup


def crop_affine(box: np.ndarray, out_wh: tuple[int, int], scale: float = 1.25) -> np.ndarray:
    """2x3 affine image->crop for a crop of ``out_wh`` centred on ``box`` with its aspect ratio fixed.

    The box is grown by ``scale`` and padded to the output aspect ratio (the person keeps its shape).
    """
    x1, y1, x2, y2 = (float(v) for v in box[:4])
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    w, h = max(x2 - x1, 1.0), max(y2 - y1, 1.0)
    out_w, out_h = out_wh
    aspect = out_w / out_h
    if w > h * aspect:
        h = w / aspect
    else:
        w = h * aspect
    w, h = w * scale, h * scale
    s = out_w / w  # == out_h / h
    # Pixel centres to pixel centres (OpenCV): the box centre lands on the crop centre
    # (out - 1) / 2, which is what cv2.warpAffine expects.
    return np.array([[s, 0, (out_w - 1) / 2 - s * cx],
                     [0, s, (out_h - 1) / 2 - s * cy]], np.float64)


def apply_affine(M: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Points [... x 2] through a 2x3 affine."""
    xy = np.asarray(xy, dtype=np.float64)
    return xy @ M[:, :2].T + M[:, 2]


def invert_affine(M: np.ndarray) -> np.ndarray:
    """The inverse of a 2x3 affine (crop -> image)."""
    A = np.linalg.inv(M[:, :2])
    return np.hstack([A, -A @ M[:, 2:3]])
