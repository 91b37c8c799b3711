"""cameras.json: the cameras' COLMAP models and intrinsics, read and checked (names, sizes, parameters)."""
from __future__ import annotations

import unicodedata
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pme_sfm.atomic import write_json
from pme_sfm.errors import InputError
from pme_sfm.options import real_number, whole_number
from pme_sfm.scene.json_files import load_json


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


# Limits of what the readers accept; each is far beyond any real capture.
MAX_IMAGE_SIDE_PX = 65536          # width and height (JPEG's limit)


MAX_FOCAL_PER_SIDE = 100.0         # focal length at most this many times the larger image side


MAX_DISTORTION_COEFF = 100.0       # |k|, |p| of the distortion models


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
