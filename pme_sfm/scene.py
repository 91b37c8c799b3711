"""The scene folder: the input contract of every stage (documented in the README).

```
SCENE/
  cameras.json          {"cameras": {"<name>": {"model": "OPENCV", "width": W, "height": H, "params": [...]}}}
  poses/<camera>/*.json OpenPose JSON per frame; frame index = last integer in the file name
  videos/<camera>.<ext> | images/<camera>/<frame>.<ext>   optional media
  gt/                   optional ground truth (see ``read_gt``)
```

Pixel coordinates everywhere in the scene folder are OpenCV's: the centre of the
top-left pixel is (0, 0). The shift to COLMAP's convention (centre at (0.5, 0.5))
happens only in ``Camera.to_pycolmap`` (principal point) and ``opencv_to_colmap_px``
(keypoints), both called when the COLMAP database is written.

Reading validates everything and raises ``InputError`` naming the file and the problem.
"""
from __future__ import annotations

import itertools
import json
import logging
import re
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pme_sfm import skeleton
from pme_sfm.atomic import atomic_dir, write_json, write_jsonl
from pme_sfm.errors import InputError
from pme_sfm.options import real_number, whole_number

logger = logging.getLogger(__name__)

# COLMAP camera models and their parameter order (same names and order as COLMAP).
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "OPENCV_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
}
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


def opencv_to_colmap_px(xy: np.ndarray) -> np.ndarray:
    """OpenCV pixel coordinates (top-left pixel centre at 0, 0) to COLMAP's (at 0.5, 0.5)."""
    return np.asarray(xy, dtype=float) + 0.5


@dataclass
class Camera:
    """A static camera with known intrinsics (COLMAP model, OpenCV pixel convention)."""

    name: str
    model: str
    width: int
    height: int
    params: np.ndarray

    def __post_init__(self):
        self.params = np.asarray(self.params, dtype=float)

    def _get(self, key: str) -> float:
        names = CAMERA_MODELS[self.model]
        if key in names:
            return float(self.params[names.index(key)])
        if key in ("fx", "fy") and "f" in names:
            return float(self.params[names.index("f")])
        return 0.0

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix in OpenCV pixels."""
        return np.array([[self._get("fx"), 0, self._get("cx")],
                         [0, self._get("fy"), self._get("cy")],
                         [0, 0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """OpenCV distortion vector (k1, k2, p1, p2[, k3, k4, k5, k6]); fisheye models: (k1..k4)."""
        if self.model == "OPENCV_FISHEYE":
            return np.array([self._get(k) for k in ("k1", "k2", "k3", "k4")])
        k1 = self._get("k1") or self._get("k")
        coeffs = [k1, self._get("k2"), self._get("p1"), self._get("p2")]
        if self.model == "FULL_OPENCV":
            coeffs += [self._get(k) for k in ("k3", "k4", "k5", "k6")]
        return np.array(coeffs)

    def undistort_to_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Pixels [N x 2] (OpenCV convention) to normalised image coordinates [N x 2]."""
        import cv2

        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 1, 2)
        if len(xy) == 0:
            return np.zeros((0, 2))
        if self.model == "OPENCV_FISHEYE":
            out = cv2.fisheye.undistortPoints(xy, self.K, self.dist_coeffs)
        else:
            out = cv2.undistortPoints(xy, self.K, self.dist_coeffs)
        return out.reshape(-1, 2)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Points in the camera frame [N x 3] to OpenCV pixels [N x 2] (distortion applied)."""
        import cv2

        points_cam = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        if len(points_cam) == 0:
            return np.zeros((0, 2))
        zero = np.zeros(3)
        if self.model == "OPENCV_FISHEYE":
            px, _ = cv2.fisheye.projectPoints(points_cam.reshape(-1, 1, 3), zero, zero, self.K,
                                              self.dist_coeffs)
        else:
            px, _ = cv2.projectPoints(points_cam, zero, zero, self.K, self.dist_coeffs)
        return px.reshape(-1, 2)

    def to_pycolmap(self, camera_id: int = 1):
        """The pycolmap camera; shifts the principal point to COLMAP's pixel convention."""
        import pycolmap

        params = self.params.copy()
        names = CAMERA_MODELS[self.model]
        params[names.index("cx")] += 0.5
        params[names.index("cy")] += 0.5
        cam = pycolmap.Camera(model=self.model, width=int(self.width), height=int(self.height),
                              params=params, camera_id=camera_id)
        cam.has_prior_focal_length = True
        return cam

    def to_json(self) -> dict:
        return {"model": self.model, "width": int(self.width), "height": int(self.height),
                "params": [float(p) for p in self.params]}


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


@dataclass
class Scene:
    root: Path
    cameras: dict[str, Camera]
    poses: dict[str, dict[int, PoseFrame]] = field(default_factory=dict)

    @property
    def camera_names(self) -> list[str]:
        return list(self.cameras)

    @property
    def frames(self) -> list[int]:
        """All frame indices seen by any camera, sorted."""
        return sorted({f for per_cam in self.poses.values() for f in per_cam})

    @property
    def has_features(self) -> bool:
        return any(pf.features is not None for per_cam in self.poses.values()
                   for pf in per_cam.values() if len(pf))

    def media(self, camera: str) -> Path | None:
        """The camera's video file or image folder, if the scene has one."""
        return find_media(self.root, camera)


# ----------------------------------------------------------------------------- cameras.json

# Limits of what the readers accept; each is far beyond any real capture.
MAX_IMAGE_SIDE_PX = 65536          # width and height (JPEG's limit)
MAX_FRAME_INDEX = 10**9            # frame numbers in file names and identities.jsonl
MAX_PEOPLE_PER_FILE = 1000         # person entries in one pose file
MAX_PERSON_ID = 2**21 - 1          # ids in identities.jsonl (packed into the COLMAP keypoint keys)
MAX_FOCAL_PER_SIDE = 100.0         # focal length at most this many times the larger image side
MAX_DISTORTION_COEFF = 100.0       # |k|, |p| of the distortion models


def _unique_keys(pairs):
    out = dict(pairs)
    if len(out) != len(pairs):
        keys = [k for k, _ in pairs]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        raise InputError(f"duplicate key(s) {dup} in one object")
    return out


_JSON_NUMBER_TYPES = {int, float}


def _finite_floats(values: list) -> np.ndarray | None:
    """A JSON list of numbers as float [N] (``real_number`` of each element, at C speed), or None
    when an element is not a finite number: a bool, string, null, list, NaN or an integer beyond
    float range."""
    if not set(map(type, values)) <= _JSON_NUMBER_TYPES:
        return None
    try:
        arr = np.array(values, dtype=float)
    except OverflowError:
        return None
    return arr if np.isfinite(arr).all() else None


def load_json(path: Path, what: str | None = None):
    """Parsed JSON of ``path``; InputError naming the file (and ``what`` it should be) when it
    is missing, unreadable, malformed, nested absurdly deep or repeats a key within an object
    (JSON allows it, but the last value would silently win)."""
    expected = f" (expected {what})" if what else ""
    if not path.is_file():
        raise InputError(f"{path}: file not found{expected}")
    try:
        return json.loads(path.read_text(), object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: malformed JSON ({e}){expected}") from None
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not a text file ({e}){expected}") from None
    except RecursionError:
        raise InputError(f"{path}: JSON nested too deeply{expected}") from None
    except InputError as e:
        raise InputError(f"{path}: {e}{expected}") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror}){expected}") from None


def check_camera_name(name, source) -> str:
    """A camera name becomes file and folder names: refuse what could leave a folder or hide."""
    if not isinstance(name, str) or not name.strip():
        raise InputError(f"{source}: camera name {name!r} is empty")
    bad = [c for c in name if c in '/\\:' or unicodedata.category(c) in ("Cc", "Cf", "Cs", "Co", "Cn")]
    if bad:
        raise InputError(f"{source}: camera name {name!r} contains {sorted(set(bad))!r}; camera names become "
                         "file names: use letters, digits, '_' or '-'")
    if name != name.strip() or name.startswith("."):
        raise InputError(f"{source}: camera name {name!r} must not start with '.' nor start or end with spaces "
                         "(camera names become file names)")
    if len(name.encode("utf-8")) > 200:
        raise InputError(f"{source}: camera name {name[:20]!r}... is longer than 200 bytes")
    return name


def parse_camera(name: str, entry, source: Path) -> Camera:
    where = f"{source}: camera {name!r}"
    check_camera_name(name, source)
    if not isinstance(entry, dict):
        raise InputError(f"{where}: expected an object with model, width, height, params")
    missing = [k for k in ("model", "width", "height", "params") if k not in entry]
    if missing:
        raise InputError(f"{where}: missing key(s) {missing}")
    model = entry["model"]
    if not isinstance(model, str) or model not in CAMERA_MODELS:
        raise InputError(f"{where}: unknown camera model {model!r}; known: {sorted(CAMERA_MODELS)}")
    size = {k: whole_number(entry[k]) for k in ("width", "height")}
    for key, value in size.items():
        if value is None or not 1 <= value <= MAX_IMAGE_SIDE_PX:
            raise InputError(f"{where}: {key} must be a whole number of pixels in 1..{MAX_IMAGE_SIDE_PX}, "
                             f"got {entry[key]!r}")
    width, height = size["width"], size["height"]
    raw, names = entry["params"], CAMERA_MODELS[model]
    params = [real_number(p) for p in raw] if isinstance(raw, list) else None
    if params is None or len(params) != len(names) or None in params:
        raise InputError(f"{where}: model {model} needs {len(names)} finite numbers {list(names)} "
                         f"as params, got {raw!r}")
    check_intrinsics(where, model, width, height, params)
    return Camera(name=name, model=model, width=width, height=height, params=np.array(params, float))


def check_intrinsics(where: str, model: str, width: int, height: int, params: list[float]) -> None:
    """Focal lengths positive and below 100 x the image side, the principal point within one image
    size of the image, distortion coefficients of sane size: outside that the camera is a typo."""
    named = dict(zip(CAMERA_MODELS[model], params))
    side = max(width, height)
    for key in ("f", "fx", "fy"):
        if key in named and not 0 < named[key] <= MAX_FOCAL_PER_SIDE * side:
            raise InputError(f"{where}: focal length {key} = {named[key]!r} px; expected > 0 and at most "
                             f"{MAX_FOCAL_PER_SIDE:g} x the image side ({MAX_FOCAL_PER_SIDE * side:g} px)")
    for key, size in (("cx", width), ("cy", height)):
        if not -size <= named[key] <= 2 * size:
            raise InputError(f"{where}: principal point {key} = {named[key]!r} px is far outside the "
                             f"{width}x{height} image")
    for key, value in named.items():
        if key not in ("f", "fx", "fy", "cx", "cy") and abs(value) > MAX_DISTORTION_COEFF:
            raise InputError(f"{where}: distortion coefficient {key} = {value!r}; expected |{key}| <= "
                             f"{MAX_DISTORTION_COEFF:g}")


def read_cameras(path: str | Path) -> dict[str, Camera]:
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), dict):
        raise InputError(f'{path}: expected {{"cameras": {{"<name>": {{...}}}}}}')
    if not data["cameras"]:
        raise InputError(f"{path}: no cameras listed")
    return {name: parse_camera(name, entry, path) for name, entry in data["cameras"].items()}


def write_cameras(path: str | Path, cameras: dict[str, Camera]) -> Path:
    return write_json(path, {"cameras": {name: cam.to_json() for name, cam in cameras.items()}})


# ----------------------------------------------------------------------------- OpenPose JSON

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


# ----------------------------------------------------------------------------- the scene

def find_media(root: Path, camera: str) -> Path | None:
    for ext in VIDEO_EXTENSIONS:
        p = root / "videos" / f"{camera}{ext}"
        if p.is_file():
            return p
    p = root / "images" / camera
    return p if p.is_dir() else None


def load_scene(root: str | Path, require_poses: bool = True, features: bool = True) -> Scene:
    """Read and validate a scene folder. Raises ``InputError`` naming the file at fault.

    ``features=False``: the re-ID features are checked but not kept (``PoseFrame.features`` None),
    for stages that do not use them: 256 floats per person are most of a long recording's memory."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: scene folder not found")
    cameras_path = root / "cameras.json"
    if not cameras_path.is_file():
        raise InputError(f"{cameras_path}: missing; a scene needs cameras.json with the intrinsics")
    cameras = read_cameras(cameras_path)
    scene = Scene(root=root, cameras=cameras)
    poses_dir = root / "poses"
    if not poses_dir.is_dir():
        if require_poses:
            raise InputError(f"{poses_dir}: missing; run `pme-sfm detect {root}` on the videos or "
                             "images first, or add OpenPose JSON files")
        return scene
    feature_dims: dict[int, Path] = {}
    without_features: Path | None = None  # a file whose people carry no feature
    for cam_dir in sorted(p for p in poses_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if cam_dir.name not in cameras:
            raise InputError(f"{cam_dir}: camera {cam_dir.name!r} is not in {cameras_path} "
                             f"(cameras there: {sorted(cameras)})")
        camera = cameras[cam_dir.name]
        per_cam: dict[int, PoseFrame] = {}
        origin: dict[int, Path] = {}
        for path in sorted(cam_dir.glob("*.json"), key=lambda p: p.name):  # a Path's own order is slow
            f = frame_index_from_name(path)
            if f in per_cam:
                raise InputError(f"{path}: frame {f} already read from {origin[f]}")
            pf = read_openpose_json(path)
            check_inside_image(path, pf, camera)
            if pf.features is not None:
                feature_dims.setdefault(pf.features.shape[1], path)
            elif len(pf):
                without_features = without_features or path
            per_cam[f], origin[f] = pf if features else PoseFrame(pf.keypoints), path
        scene.poses[cam_dir.name] = per_cam
    if len(feature_dims) > 1:
        raise InputError(f"features of different lengths in {sorted(map(str, feature_dims.values()))}")
    if feature_dims and without_features is not None:
        raise InputError(f"{without_features}: its people carry no \"feature\" but those of "
                         f"{next(iter(feature_dims.values()))} do; a scene's people all have features or none do")
    if require_poses and not any(scene.poses.values()):
        raise InputError(f"{poses_dir}: no pose files (expected poses/<camera>/*.json)")
    return scene


def check_inside_image(path: Path, frame: PoseFrame, camera: Camera) -> None:
    """Joints with a score lie within one image size around the camera's image; further out they
    are not this camera's detections (wrong camera, wrong units, a corrupt file)."""
    if not len(frame):
        return
    xy, seen = frame.keypoints[..., :2], frame.keypoints[..., 2] > 0
    size = np.array([camera.width, camera.height], float)
    outside = seen & ((xy < -size) | (xy > 2 * size)).any(-1)
    if outside.any():
        person, joint = map(int, np.argwhere(outside)[0])
        raise InputError(f"{path}: person {person} joint {joint} at {xy[person, joint].round(1).tolist()} px is "
                         f"far outside camera {camera.name!r}'s {camera.width}x{camera.height} image")


def write_scene(root: str | Path, cameras: dict[str, Camera], poses: dict[str, dict[int, PoseFrame]],
                gt: "GroundTruth | None" = None, overwrite: bool = True) -> Path:
    """Write a complete scene folder atomically (it appears only when complete)."""
    root = Path(root)
    with atomic_dir(root, overwrite=overwrite) as tmp:
        write_cameras(tmp / "cameras.json", cameras)
        for cam, frames in poses.items():
            write_pose_frames(tmp / "poses" / cam, frames)
        if gt is not None:
            write_gt(tmp / "gt", gt)
    return root


# ----------------------------------------------------------------------------- identities / skeletons

def write_identities(path: str | Path, ids: dict[tuple[str, int], np.ndarray]) -> Path:
    """identities.jsonl: one line per (camera, frame) with one id per person entry (-1 = unmatched)."""
    rows = ({"camera": cam, "frame": int(f), "ids": [int(i) for i in ids[(cam, f)]]}
            for cam, f in sorted(ids))
    return write_jsonl(path, rows)


def read_identities(path: str | Path) -> dict[tuple[str, int], np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    out = {}
    for n, line in enumerate(_read_lines(path), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except (json.JSONDecodeError, RecursionError):
            raise InputError(f"{path}:{n}: malformed JSON line") from None
        if not isinstance(row, dict) or not isinstance(row.get("camera"), str) or not isinstance(row.get("ids"), list):
            raise InputError(f"{path}:{n}: expected {{\"camera\": name, \"frame\": f, \"ids\": [int, ...]}}")
        frame, ids = whole_number(row.get("frame")), [whole_number(i) for i in row["ids"]]
        if frame is None or not 0 <= frame <= MAX_FRAME_INDEX:
            raise InputError(f"{path}:{n}: frame must be a whole number in 0..{MAX_FRAME_INDEX}, got {row.get('frame')!r}")
        if None in ids or any(not -1 <= i <= MAX_PERSON_ID for i in ids):
            raise InputError(f"{path}:{n}: ids must be whole numbers in -1..{MAX_PERSON_ID} (-1 = unmatched)")
        if (row["camera"], frame) in out:
            raise InputError(f"{path}:{n}: camera {row['camera']!r} frame {frame} is listed twice")
        out[(row["camera"], frame)] = np.array(ids, dtype=int)
    return out


def _read_lines(path: Path) -> list[str]:
    try:
        return path.read_text().splitlines()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None


def check_identities(path: Path, identities: dict[tuple[str, int], np.ndarray], scene: Scene) -> None:
    """Each identities row names a camera and frame of ``scene`` and has one id per person entry
    of that pose file (ids are matched to people by position)."""
    for (cam, frame), ids in identities.items():
        if cam not in scene.cameras:
            raise InputError(f"{path}: camera {cam!r} is not in the scene {scene.root} (cameras: {scene.camera_names})")
        pf = scene.poses.get(cam, {}).get(frame)
        count = 0 if pf is None else len(pf)
        if len(ids) != count:
            raise InputError(f"{path}: camera {cam!r} frame {frame} lists {len(ids)} ids but the scene's pose file has "
                             f"{count} people; was it made from another scene?")


def write_skeletons(path: str | Path, skeletons: dict[int, dict[int, np.ndarray]]) -> Path:
    """skeletons.jsonl: {"frame": f, "people": [{"id": k, "joints": [[x, y, z] | null, ...]}]}."""
    def person(pid, joints):
        seen = np.isfinite(joints).all(1).tolist()
        return {"id": int(pid), "joints": [[round(v, 5) for v in j] if ok else None
                                           for j, ok in zip(np.asarray(joints, float).tolist(), seen)]}
    rows = ({"frame": int(f), "people": [person(k, j) for k, j in sorted(people.items())]}
            for f, people in sorted(skeletons.items()))
    return write_jsonl(path, rows)


def read_skeletons(path: str | Path) -> dict[int, dict[int, np.ndarray]]:
    """skeletons.jsonl -> {frame: {id: [J x 3] with NaN for null joints}}."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    out: dict[int, dict[int, np.ndarray]] = {}
    for n, line in enumerate(_read_lines(path), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            out[int(row["frame"])] = {
                int(p["id"]): np.array([[np.nan] * 3 if j is None else j for j in p["joints"]], float)
                for p in row["people"]}
        except (json.JSONDecodeError, KeyError, TypeError, ValueError, RecursionError) as e:
            raise InputError(f"{path}:{n}: expected {{frame, people: [{{id, joints}}]}} ({e})") from None
    return out


# ----------------------------------------------------------------------------- ground truth

@dataclass
class GroundTruth:
    """Optional truth of a scene (``SCENE/gt/``).

    cam_from_world: {camera: (R [3 x 3], t [3])}, x_cam = R X + t, metres   (gt/cameras.json)
    joints3d: {frame: {person id: [J x 3]}} in ``joint_layout``, metres, NaN = missing (gt/joints3d.jsonl)
    identities: {(camera, frame): [P] person id per pose entry, -1 = not a GT person} (gt/identities.jsonl)
    """

    cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    joints3d: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)
    identities: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)
    joint_layout: str = "COCO17"
    info: dict = field(default_factory=dict)


def write_gt(gt_dir: Path, gt: GroundTruth) -> None:
    gt_dir.mkdir(parents=True, exist_ok=True)
    write_json(gt_dir / "info.json", {"joint_layout": gt.joint_layout, "units": "metres", **gt.info})
    if gt.cam_from_world:
        write_json(gt_dir / "cameras.json", {"cameras": {
            name: {"R": np.asarray(R).tolist(), "t": np.asarray(t).reshape(3).tolist()}
            for name, (R, t) in gt.cam_from_world.items()}})
    if gt.joints3d:
        write_skeletons(gt_dir / "joints3d.jsonl", gt.joints3d)
    if gt.identities:
        write_identities(gt_dir / "identities.jsonl", gt.identities)


def read_gt(scene_root: str | Path) -> GroundTruth | None:
    """Read ``SCENE/gt/`` or return None when the scene has no ground truth."""
    gt_dir = Path(scene_root) / "gt"
    if not gt_dir.is_dir():
        return None
    gt = GroundTruth()
    if (gt_dir / "info.json").is_file():
        gt.info = load_json(gt_dir / "info.json")
        gt.joint_layout = gt.info.pop("joint_layout", "COCO17")
        gt.info.pop("units", None)
    if (gt_dir / "cameras.json").is_file():
        data = load_json(gt_dir / "cameras.json")
        try:
            gt.cam_from_world = {name: (np.array(c["R"], float).reshape(3, 3),
                                        np.array(c["t"], float).reshape(3))
                                 for name, c in data["cameras"].items()}
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{gt_dir / 'cameras.json'}: expected cameras.<name>.R (3x3) and t (3) "
                             f"({e})") from None
    if (gt_dir / "joints3d.jsonl").is_file():
        gt.joints3d = read_skeletons(gt_dir / "joints3d.jsonl")
    if (gt_dir / "identities.jsonl").is_file():
        gt.identities = read_identities(gt_dir / "identities.jsonl")
    return gt
