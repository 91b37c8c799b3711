"""Pictures for people to look at: each view with its people drawn in one colour per identity."""
from __future__ import annotations

import colorsys
import logging
from pathlib import Path

import numpy as np

from pme_sfm.errors import InputError
from pme_sfm.scene import load_scene
from pme_sfm.skeleton import COCO17_BONES

logger = logging.getLogger(__name__)

UNMATCHED_BGR = (160, 160, 160)


def identity_color(identity: int) -> tuple[int, int, int]:
    """A distinct, saturated BGR colour per identity (golden-ratio hues); grey for -1 (unmatched)."""
    if identity < 0:
        return UNMATCHED_BGR
    r, g, b = colorsys.hsv_to_rgb((identity * 0.618034) % 1.0, 0.85, 1.0)
    return int(255 * b), int(255 * g), int(255 * r)


def draw_people(image: np.ndarray, keypoints: np.ndarray, ids: np.ndarray | None = None,
                min_score: float = 0.2) -> np.ndarray:
    """Draw skeletons [P x 17 x 3] with boxes and id labels on a copy of ``image`` (BGR)."""
    import cv2

    out = image.copy()
    thick = max(2, int(round(max(image.shape[:2]) / 400)))
    ids = np.full(len(keypoints), -1) if ids is None else np.asarray(ids)
    for kp, pid in zip(keypoints, ids):
        color = identity_color(int(pid))
        ok = kp[:, 2] >= min_score
        if not ok.any():
            continue
        for a, b in COCO17_BONES:
            if ok[a] and ok[b]:
                cv2.line(out, tuple(int(v) for v in np.round(kp[a, :2])), tuple(int(v) for v in np.round(kp[b, :2])),
                         color, thick, cv2.LINE_AA)
        for x, y in kp[ok, :2]:
            cv2.circle(out, (int(round(x)), int(round(y))), thick + 1, color, -1, cv2.LINE_AA)
        (x1, y1), (x2, y2) = kp[ok, :2].min(0).astype(int), kp[ok, :2].max(0).astype(int)
        cv2.rectangle(out, (x1, y1), (x2, y2), color, 1)
        label = "?" if pid < 0 else str(int(pid))
        cv2.putText(out, label, (x1, max(y1 - 4, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * thick, color,
                    thick, cv2.LINE_AA)
    return out


def _read_frame(media_path: Path, frame: int) -> np.ndarray | None:
    from pme_sfm.media import ImageSequence, open_media

    media = open_media(media_path)
    if isinstance(media, ImageSequence):
        return media.read(media.files[frame]) if frame in media.files else None
    for f, image in media.frames():
        if f == frame:
            return image
        if f > frame:
            break
    return None


def draw_overlays(scene_dir: str | Path, identities: dict[tuple[str, int], np.ndarray] | None,
                  out_dir: str | Path, frame: int | None = None) -> list[Path]:
    """One image per view ``out_dir/<camera>_<frame:06d>.jpg`` with people coloured by identity.

    identities: {(camera, frame): [P] id per pose entry, -1 = unmatched}; None draws everyone grey.
    frame: the frame to draw (default: the first frame that has poses). Cameras without media are
    skipped with a warning. Returns the written files.
    """
    import cv2

    scene = load_scene(scene_dir)
    identities = identities or {}
    if frame is None:
        if not scene.frames:
            raise InputError(f"{scene.root}: no pose frames to draw")
        frame = scene.frames[0]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for cam in scene.camera_names:
        pf = scene.poses.get(cam, {}).get(frame)
        media = scene.media(cam)
        if media is None:
            logger.warning("camera %r has no video or images; no overlay drawn", cam)
            continue
        image = _read_frame(media, frame)
        if image is None:
            logger.warning("%s: no frame %d; no overlay drawn for camera %r", media, frame, cam)
            continue
        kps = pf.keypoints if pf is not None else np.zeros((0, 17, 3))
        ids = identities.get((cam, frame))
        if ids is not None and len(ids) != len(kps):
            raise InputError(f"identities of ({cam!r}, frame {frame}) list {len(ids)} ids for {len(kps)} people")
        path = out_dir / f"{cam}_{frame:06d}.jpg"
        if not cv2.imwrite(str(path), draw_people(image, kps, ids)):
            raise OSError(f"{path}: could not write the image")
        written.append(path)
    return written
