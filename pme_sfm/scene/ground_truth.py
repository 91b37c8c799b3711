"""``SCENE/gt/``: optional ground truth (cameras, 3D joints, identities) of synthetic and converted scenes."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pme_sfm.atomic import write_json
from pme_sfm.errors import InputError
from pme_sfm.scene.json_files import load_json
from pme_sfm.scene.results import read_identities, read_skeletons, write_identities, write_skeletons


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


def read_fixed_cameras(path: str | Path) -> dict:
    """A gt/cameras.json-style file {"cameras": {name: {"R", "t"}}} -> reconstruct's ``fixed_cam_from_world``
    ({name: [R 3x3, t 3]} as lists). InputError naming the file when it is missing or of another shape."""
    path = Path(path)
    data = load_json(path)
    try:
        return {n: [np.asarray(c["R"], float).reshape(3, 3).tolist(), np.asarray(c["t"], float).reshape(3).tolist()]
                for n, c in data["cameras"].items()}
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise InputError(f"{path}: expected {{\"cameras\": {{name: {{\"R\": 3x3, \"t\": 3}}}}}} ({e})") from None
