"""Pictures for people to look at: each view with its people drawn in one colour per identity."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pme_sfm.errors import InputError
from pme_sfm.export.palette import identity_bgr
from pme_sfm.scene import load_scene, pose_frame_indices
from pme_sfm.skeleton import COCO17_BONES

logger = logging.getLogger(__name__)



def draw_people(image: np.ndarray, keypoints: np.ndarray, ids: np.ndarray | None = None,
                min_score: float = 0.2) -> np.ndarray:
    """Draw skeletons [P x 17 x 3] with boxes and id labels on a copy of ``image`` (BGR)."""
    return _draw_in_place(image.copy(), keypoints, ids, min_score)


def _draw_in_place(out: np.ndarray, keypoints: np.ndarray, ids: np.ndarray | None, min_score: float = 0.2
                   ) -> np.ndarray:
    """draw_people on ``out`` itself (BGR; returned)."""
    import cv2

    thick = max(2, int(round(max(out.shape[:2]) / 400)))
    ids = np.full(len(keypoints), -1) if ids is None else np.asarray(ids)
    for kp, pid in zip(keypoints, ids):
        color = identity_bgr(int(pid))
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
    from pme_sfm.detect.media import ImageSequence, open_media

    media = open_media(media_path)
    if isinstance(media, ImageSequence):
        return media.read(media.files[frame]) if frame in media.files else None
    for f, image in media.frames():
        if f == frame:
            return image
        if f > frame:
            break
    return None


BACKGROUNDS = ("media", "blank")
default_conf = {
    "frame": None,         # frame to draw; None = the first frame that has poses
    "background": "media",  # "media": the camera's image (blank canvas without media); "blank": always blank
    "overwrite": False,    # replace an existing output folder (only one that pme_sfm wrote)
}
BLANK_GREY = 48
BLANK_BGR = (BLANK_GREY,) * 3  # one grey: the canvas is one memset, not a fill per pixel and channel
MAX_VIEW_SIDE_PX = 4096


def contact_sheet(images: list[np.ndarray], labels: list[str], tile_height: int = 360,
                  columns: int | None = None) -> np.ndarray:
    """Tile images (BGR) scaled to ``tile_height`` into one picture, each labelled top-left."""
    import cv2

    if not images:
        raise ValueError("no images for the contact sheet")
    tiles = []
    for image, label in zip(images, labels):
        scale = tile_height / image.shape[0]
        tile = cv2.resize(image, (max(1, int(round(image.shape[1] * scale))), tile_height),
                          interpolation=cv2.INTER_AREA)
        cv2.rectangle(tile, (0, 0), (12 + 11 * len(label), 24), (0, 0, 0), -1)
        cv2.putText(tile, label, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    columns = columns or int(np.ceil(np.sqrt(len(tiles))))
    width = max(t.shape[1] for t in tiles)
    rows = []
    for r in range(0, len(tiles), columns):
        row = [np.pad(t, ((0, 0), (0, width - t.shape[1]), (0, 0))) for t in tiles[r:r + columns]]
        row += [np.zeros((tile_height, width, 3), np.uint8)] * (columns - len(row))
        rows.append(np.hstack(row))
    return np.vstack(rows)


def render_views(scene_dir: str | Path, identities: dict[tuple[str, int], np.ndarray] | None,
                 frame: int | None = None, background: str = "media") -> tuple[int, dict[str, np.ndarray]]:
    """(frame, {camera: BGR image with its people drawn}) in the scene's camera order.

    identities: {(camera, frame): [P] id per pose entry, -1 = unmatched}; None draws everyone grey.
    frame: the frame to draw (default: the first frame that has poses). background: "media" draws
    on the camera's image (a blank canvas of the camera's size when it has none), "blank" always on
    the blank canvas (e.g. a figure without the dataset's pixels).
    """
    if background not in BACKGROUNDS:
        raise ValueError(f"background must be one of {BACKGROUNDS}, got {background!r}")
    if frame is None:
        frames = pose_frame_indices(scene_dir)
        if not frames:
            raise InputError(f"{scene_dir}: no pose frames to draw")
        frame = frames[0]
    scene = load_scene(scene_dir, frames={frame})  # one frame is drawn: reading the others costs seconds
    identities = identities or {}
    views = {}
    for cam, camera in scene.cameras.items():
        pf = scene.poses.get(cam, {}).get(frame)
        media = scene.media(cam) if background == "media" else None
        image = _read_frame(media, frame) if media is not None else None
        if media is not None and image is None:
            logger.warning("%s: no frame %d; camera %r drawn on a blank canvas", media, frame, cam)
        # views beyond MAX_VIEW_SIDE_PX are drawn scaled down: a picture to look at, not a canvas
        # of whatever size cameras.json claims
        scale = min(1.0, MAX_VIEW_SIDE_PX / max(camera.width, camera.height))
        size_wh = (max(1, round(camera.width * scale)), max(1, round(camera.height * scale)))
        if image is None:
            image = np.full((size_wh[1], size_wh[0], 3), BLANK_GREY, np.uint8)
        elif scale < 1:
            import cv2

            image = cv2.resize(image, size_wh, interpolation=cv2.INTER_AREA)
        kps = pf.keypoints.copy() if pf is not None else np.zeros((0, 17, 3))
        kps[..., :2] *= scale
        ids = identities.get((cam, frame))
        if ids is not None and len(ids) != len(kps):
            raise InputError(f"identities of ({cam!r}, frame {frame}) list {len(ids)} ids for {len(kps)} people")
        views[cam] = _draw_in_place(image, kps, ids)  # the image is this function's own (read or made here)
    return frame, views


def views_sheet(frame: int, views: dict[str, np.ndarray]) -> np.ndarray:
    """All views of ``render_views`` tiled, each labelled with its camera and the frame."""
    return contact_sheet(list(views.values()), [f"{cam}  frame {frame}" for cam in views])


def draw_overlays(scene_dir: str | Path, identities: dict[tuple[str, int], np.ndarray] | None,
                  out_dir: str | Path, frame: int | None = None, background: str = "media",
                  overwrite: bool = False) -> list[Path]:
    """One image per view ``out_dir/<camera>_<frame:06d>.jpg`` with people coloured by identity
    (``render_views``), and all views tiled in ``out_dir/all_views.jpg``. ``out_dir`` appears
    complete or not at all. Returns the written files, all_views.jpg last."""
    import cv2

    from pme_sfm.atomic import atomic_dir, disk_full_hint
    from pme_sfm.threads import num_threads, thread_map

    frame, views = render_views(scene_dir, identities, frame, background)
    out_dir = Path(out_dir)
    images = {f"{cam}_{frame:06d}.jpg": view for cam, view in views.items()}
    images["all_views.jpg"] = views_sheet(frame, views)
    def write(item):
        name, image = item
        if not cv2.imwrite(str(tmp / name), image):
            import errno

            raise OSError(errno.EIO, f"could not write the image{disk_full_hint(out_dir.parent)}",
                          str(out_dir / name))

    with atomic_dir(out_dir, overwrite=overwrite, inputs=[scene_dir]) as tmp:
        thread_map(write, images.items(), num_threads(0))  # JPEG encoding releases the GIL
    return [out_dir / name for name in images]


def main(scene_dir, identities_path, out_dir, config: dict | None = None) -> Path:
    """Draw ``out_dir`` (one image per view and all_views.jpg) from a scene and its
    identities.jsonl (None: everyone grey). config: frame, background. Returns ``out_dir``."""
    from pme_sfm.options import BOOL, Number, OneOf, merge_options
    from pme_sfm.scene import check_identities, read_identities

    conf = merge_options(config, default_conf, "overlays", {
        "frame": (Number(0, 10**9, integer=True), None), "background": OneOf(BACKGROUNDS), "overwrite": BOOL})
    identities = None
    if identities_path is not None:
        identities = read_identities(identities_path)
        check_identities(Path(identities_path), identities, load_scene(scene_dir))
    draw_overlays(scene_dir, identities, out_dir, frame=conf["frame"], background=conf["background"],
                  overwrite=conf["overwrite"])
    return Path(out_dir)


def add_arguments(parser) -> None:
    parser.add_argument("scene", type=Path, help="scene folder (cameras.json, poses/, optional media)")
    parser.add_argument("--identities", type=Path, default=None,
                        help="identities.jsonl of `pme-sfm match` (default: everyone drawn grey)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="folder for the pictures")
    parser.add_argument("--frame", type=int, default=None, help="frame to draw (default: the first with poses)")
    parser.add_argument("--background", choices=BACKGROUNDS, default="media",
                        help="'media': the camera's image (blank without media); 'blank': always blank")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace OUT if it exists (only a folder pme_sfm wrote)")


def options_from_flags(args) -> dict:
    return {"frame": args.frame, "background": args.background, "overwrite": args.overwrite}


def cli(args) -> int:
    from pme_sfm.options import command_line_options

    out = main(args.scene, args.identities, args.output, command_line_options(args, options_from_flags))
    logger.info("overlays: %s (all views: %s)", out, out / "all_views.jpg")
    return 0
