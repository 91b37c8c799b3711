"""The scene folder as a whole: ``load_scene`` reads and validates cameras.json and poses/; media lookup."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pme_sfm import skeleton
from pme_sfm.atomic import atomic_dir
from pme_sfm.errors import InputError
from pme_sfm.scene.cameras import Camera, read_cameras, write_cameras
from pme_sfm.scene.detections import PoseFrame, frame_index_from_name, read_openpose_json, write_pose_frames
from pme_sfm.scene.ground_truth import GroundTruth, write_gt


VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")


IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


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

    def without_features(self) -> "Scene":
        """The same scene without the re-ID features (most of a long recording's memory)."""
        return Scene(self.root, self.cameras, {cam: {f: PoseFrame(pf.keypoints) for f, pf in frames.items()}
                                               for cam, frames in self.poses.items()})


def find_media(root: Path, camera: str) -> Path | None:
    for ext in VIDEO_EXTENSIONS:
        p = root / "videos" / f"{camera}{ext}"
        if p.is_file():
            return p
    p = root / "images" / camera
    return p if p.is_dir() else None


def load_scene(root: str | Path, require_poses: bool = True, features: bool = True,
               frames: set[int] | None = None, processes: int = 1) -> Scene:
    """Read and validate a scene folder. Raises ``InputError`` naming the file at fault.

    ``features=False``: the re-ID features are checked but not kept (``PoseFrame.features`` None),
    for stages that do not use them: 256 floats per person are most of a long recording's memory.
    ``frames``: read only the pose files of these frames (e.g. the one frame a picture shows).
    ``processes``: the pose files parsed in this many forked processes (``processes.process_map``; the
    same scene and the same first error as in one)."""
    from pme_sfm.processes import process_map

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
    # which files to read, in reading order; the first fault of the names is raised after the files
    # before it are read (as reading them one by one would find a bad file before it)
    to_read: list[tuple[str, int, Path]] = []
    name_fault: InputError | None = None
    for cam_dir in camera_pose_dirs(poses_dir):
        if cam_dir.name not in cameras:
            name_fault = InputError(f"{cam_dir}: camera {cam_dir.name!r} is not in {cameras_path} "
                                    f"(cameras there: {sorted(cameras)})")
            break
        origin: dict[int, Path] = {}
        for path in sorted(cam_dir.glob("*.json"), key=lambda p: p.name):  # a Path's own order is slow
            try:
                f = frame_index_from_name(path)
            except InputError as e:
                name_fault = e
                break
            if frames is not None and f not in frames:
                continue
            if f in origin:
                name_fault = InputError(f"{path}: frame {f} already read from {origin[f]}")
                break
            origin[f] = path
            to_read.append((cam_dir.name, f, path))
        scene.poses[cam_dir.name] = {}
        if name_fault is not None:
            break

    def read(entry: tuple[str, int, Path]) -> tuple[PoseFrame, int | None]:
        """The file's PoseFrame (without features unless kept) and its feature length (None: no feature)."""
        cam, _, path = entry
        pf = read_openpose_json(path)
        check_inside_image(path, pf, cameras[cam])
        dim = None if pf.features is None else pf.features.shape[1]
        return (pf if features else PoseFrame(pf.keypoints)), dim

    def read_chunk(chunk: list[tuple[str, int, Path]]) -> tuple[_PackedFrames | list[PoseFrame], list]:
        pose_frames, dims = zip(*map(read, chunk))
        return _pack(pose_frames), list(dims)

    chunks = [to_read[i:i + _FILES_PER_CHUNK] for i in range(0, len(to_read), _FILES_PER_CHUNK)]
    chunks = [part for chunk in chunks for part in _split_by_camera(chunk)]
    per_camera: dict[str, list] = {}
    feature_dims: dict[int, Path] = {}
    without_features: Path | None = None  # a file whose people carry no feature
    for chunk, (packed, dims) in zip(chunks, process_map(read_chunk, chunks, processes,
                                                                   min_items=_MIN_CHUNKS_FOR_PROCESSES)):
        per_camera.setdefault(chunk[0][0], []).append(packed)
        for (_, _, path), dim, size in zip(chunk, dims, _sizes(packed)):
            if dim is not None:
                feature_dims.setdefault(dim, path)
            elif size:
                without_features = without_features or path
    for cam, parts in per_camera.items():
        frame_indices = [f for c, f, _ in to_read if c == cam]
        scene.poses[cam] = dict(zip(frame_indices, _unpack(parts)))
        del parts[:]  # each part freed once unpacked
    if name_fault is not None:
        raise name_fault
    if len(feature_dims) > 1:
        raise InputError(f"features of different lengths in {sorted(map(str, feature_dims.values()))}")
    if feature_dims and without_features is not None:
        raise InputError(f"{without_features}: its people carry no \"feature\" but those of "
                         f"{next(iter(feature_dims.values()))} do; a scene's people all have features or none do")
    if require_poses and not any(scene.poses.values()):
        raise InputError(f"{poses_dir}: no pose files (expected poses/<camera>/*.json)")
    return scene


_FILES_PER_CHUNK = 1000  # pose files read as one work item (one camera's)
_MIN_CHUNKS_FOR_PROCESSES = 6  # fewer (about 5000 files, a few seconds) are read in this process


@dataclass
class _PackedFrames:
    """Consecutive pose files of one camera as blocks: keypoints [N x 17 x 3] and features [N x D] (or None)
    of all their people, ``sizes`` [files] people per file. A process's results cross as a few arrays, and
    the scene holds one block per camera (views per file) that is freed whole, e.g. the features once
    matching has pooled them: a long recording's features are gigabytes in tens of thousands of arrays."""

    keypoints: np.ndarray
    features: np.ndarray | None
    sizes: list[int]


def _pack(frames: tuple[PoseFrame, ...]) -> _PackedFrames | list[PoseFrame]:
    """The files as blocks, when their people all carry features of one length or none do (else the
    files as they are: the scene's checks refuse the mix)."""
    with_people = [pf for pf in frames if len(pf)]
    dims = {None if pf.features is None else pf.features.shape[1] for pf in with_people}
    if len(dims) > 1:
        return list(frames)
    keypoints = (np.concatenate([pf.keypoints for pf in with_people]) if with_people
                 else np.zeros((0, skeleton.NUM_JOINTS, 3)))
    features = (np.concatenate([pf.features for pf in with_people])
                if with_people and dims != {None} else None)
    return _PackedFrames(keypoints, features, [len(pf) for pf in frames])


def _sizes(packed: _PackedFrames | list[PoseFrame]) -> list[int]:
    return packed.sizes if isinstance(packed, _PackedFrames) else [len(pf) for pf in packed]


def _unpack(parts: list[_PackedFrames | list[PoseFrame]]) -> list[PoseFrame]:
    """The PoseFrames of a camera's parts, in order: views into one keypoint and one feature block of the
    camera (the files of irregular parts as they were read)."""
    packed = [p for p in parts if isinstance(p, _PackedFrames) and len(p.keypoints)]
    keypoints = np.concatenate([p.keypoints for p in packed]) if packed else None
    # a camera whose people do not all carry features keeps none (the scene's checks refuse it)
    features = (np.concatenate([p.features for p in packed])
                if packed and all(p.features is not None for p in packed) else None)
    out, start = [], 0
    for part in parts:
        if not isinstance(part, _PackedFrames):
            out += part
            continue
        for size in part.sizes:
            if size:
                out.append(PoseFrame(keypoints[start:start + size],
                                     None if features is None else features[start:start + size]))
            else:
                out.append(PoseFrame(np.zeros((0, skeleton.NUM_JOINTS, 3))))
            start += size
    return out


def _split_by_camera(chunk: list[tuple[str, int, Path]]) -> list[list[tuple[str, int, Path]]]:
    parts: dict[str, list] = {}
    for entry in chunk:
        parts.setdefault(entry[0], []).append(entry)
    return list(parts.values())


def pose_frame_indices(root: str | Path) -> list[int]:
    """The frame indices of the scene's pose files, sorted, from their names alone (no file is read)."""
    poses_dir = Path(root) / "poses"
    if not poses_dir.is_dir():
        return []
    return sorted({frame_index_from_name(path) for cam_dir in camera_pose_dirs(poses_dir)
                   for path in cam_dir.glob("*.json")})


def camera_pose_dirs(poses_dir: Path) -> list[Path]:
    """``poses/<camera>/`` folders, sorted; hidden ones (e.g. a stage's temporaries) are not cameras."""
    return sorted(p for p in poses_dir.iterdir() if p.is_dir() and not p.name.startswith("."))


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
