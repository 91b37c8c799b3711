"""identities.jsonl (a person id per detection) and skeletons.jsonl (3D joints per frame and person)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pme_sfm.atomic import write_jsonl
from pme_sfm.errors import InputError
from pme_sfm.options import whole_number
from pme_sfm.scene.json_files import MAX_FRAME_INDEX, _read_lines

if TYPE_CHECKING:  # a type only: folder.py imports this module (through ground_truth.py)
    from pme_sfm.scene.folder import Scene

MAX_PERSON_ID = 2**21 - 1          # ids in identities.jsonl (packed into the COLMAP keypoint keys)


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
