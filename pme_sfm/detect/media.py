"""Reading a camera's frames: a video (OpenCV) or an image sequence ``images/<camera>/<frame>.<ext>``.

Frame indices: a video's frames are numbered 0, 1, 2, ... in decoding order; an image's frame
is the last integer in its file name (``frame_000012.jpg`` -> 12), as for pose files.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from pme_sfm.errors import InputError
from pme_sfm.scene import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, find_media, frame_index_from_name

logger = logging.getLogger(__name__)


@dataclass
class MediaInfo:
    path: Path
    num_frames: int
    fps: float | None   # None for image sequences
    width: int
    height: int


class Media:
    """Frames of one camera. ``frames(every, max_frames)`` yields (frame index, BGR uint8 image).

    ``first`` / ``last`` (inclusive; None = to the end) restrict it to a range of positions in decoding
    order (for a video the position is the frame index), so that a worker can decode a chunk of frames
    alone; ``every`` always counts from position 0, so the chunks of a camera yield exactly the frames
    of one sequential pass. ``max_frames`` counts the frames yielded by this call.
    """

    path: Path

    def info(self) -> MediaInfo:
        raise NotImplementedError

    def frames(self, every: int = 1, max_frames: int | None = None, first: int = 0,
               last: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        raise NotImplementedError


class VideoMedia(Media):
    """``decoder_threads``: FFmpeg's decoding threads (0 = its own choice, which decodes ahead on the other
    cores; a worker meant to use one core sets 1)."""

    def __init__(self, path: str | Path, decoder_threads: int = 0):
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: video file not found")
        self.decoder_threads = int(decoder_threads)
        self._info: MediaInfo | None = None

    def _open(self):
        import cv2

        if self.decoder_threads > 0:
            cap = cv2.VideoCapture(str(self.path), cv2.CAP_ANY,
                                   [cv2.CAP_PROP_N_THREADS, self.decoder_threads])
        else:
            cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise InputError(f"{self.path}: cannot open the video (unsupported or corrupt file; "
                             "OpenCV/FFmpeg could not read it)")
        return cap

    def info(self) -> MediaInfo:
        import cv2

        if self._info is None:
            cap = self._open()
            try:
                n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
                fps = float(cap.get(cv2.CAP_PROP_FPS)) or None
                ok, image = cap.read()
                if not ok:
                    raise InputError(f"{self.path}: the video has no decodable frame")
                # The decoded size (after any rotation metadata) is what the keypoints live in.
                h, w = image.shape[:2]
            finally:
                cap.release()
            self._info = MediaInfo(self.path, max(n, 1), fps, w, h)
        return self._info

    def frames(self, every=1, max_frames=None, first=0, last=None):
        import cv2

        cap = self._open()
        try:
            expected = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            index = taken = 0
            first = -(-first // every) * every  # the first processed frame of the range
            if first > 0:
                index = self._seek(cap, first)
            while (max_frames is None or taken < max_frames) and (last is None or index <= last):
                if index % every == 0 and index >= first:
                    ok, image = cap.read()
                else:
                    ok, image = cap.grab(), None  # skipped frames are not decoded to pixels
                if not ok:
                    if index == 0:
                        raise InputError(f"{self.path}: the video has no decodable frame")
                    if expected > 0 and index < expected:
                        logger.warning("%s: decoding stopped at frame %d of %d reported", self.path,
                                       index, expected)
                    break
                if image is not None:
                    yield index, image
                    taken += 1
                index += 1
        finally:
            cap.release()

    def _seek(self, cap, frame: int) -> int:
        """Position ``cap`` before ``frame`` -> the index of the next frame it decodes. FFmpeg seeks to
        the keyframe before and decodes forward (frames identical to a sequential pass: a test checks
        it on real videos); when the backend cannot say it got there, frames are skipped from the
        start with ``grab`` (decoded, not converted), which is always exact."""
        import cv2

        if cap.set(cv2.CAP_PROP_POS_FRAMES, frame) and int(cap.get(cv2.CAP_PROP_POS_FRAMES)) == frame:
            return frame
        logger.debug("%s: cannot seek to frame %d; skipping frames from the start", self.path, frame)
        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        return 0


class ImageSequence(Media):
    def __init__(self, folder: str | Path):
        self.path = Path(folder)
        if not self.path.is_dir():
            raise InputError(f"{self.path}: image folder not found")
        files: dict[int, Path] = {}
        for p in sorted(self.path.iterdir()):
            if p.suffix.lower() not in IMAGE_EXTENSIONS or not p.is_file():
                continue
            f = frame_index_from_name(p)
            if f in files:
                raise InputError(f"{p}: frame {f} already given by {files[f]}")
            files[f] = p
        if not files:
            raise InputError(f"{self.path}: no images ({', '.join(IMAGE_EXTENSIONS)}) in the folder")
        self.files = dict(sorted(files.items()))
        self._info: MediaInfo | None = None

    @staticmethod
    def read(path: Path) -> np.ndarray:
        import cv2

        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"{path}: unreadable image (corrupt or unsupported format)")
        return image

    def info(self) -> MediaInfo:
        if self._info is None:
            first = next(iter(self.files.values()))
            h, w = self.read(first).shape[:2]
            self._info = MediaInfo(self.path, len(self.files), None, w, h)
        return self._info

    def frames(self, every=1, max_frames=None, first=0, last=None):
        taken = 0
        for n, (f, p) in enumerate(self.files.items()):
            if (max_frames is not None and taken >= max_frames) or (last is not None and n > last):
                break
            if n % every or n < first:
                continue
            yield f, self.read(p)
            taken += 1


def frame_indices(media: Media) -> list[int]:
    """The frame indices a camera's media holds (a video's positions, an image sequence's file numbers)."""
    if isinstance(media, ImageSequence):
        return list(media.files)
    return list(range(media.info().num_frames))


def read_frames(media: Media, frames: list[int]) -> dict[int, np.ndarray]:
    """BGR uint8 images of a few chosen frames (seeking to each; for the frames of a pass use ``frames``)."""
    out: dict[int, np.ndarray] = {}
    for f in sorted(set(frames)):
        if isinstance(media, ImageSequence):
            if f not in media.files:
                raise InputError(f"{media.path}: no image for frame {f}")
            out[f] = media.read(media.files[f])
            continue
        got = next(media.frames(first=f, last=f), None)
        if got is None or got[0] != f:
            raise InputError(f"{media.path}: cannot read frame {f}")
        out[f] = got[1]
    return out


def open_media(path: str | Path, decoder_threads: int = 0) -> Media:
    """A video file or an image folder -> Media (``decoder_threads``: see VideoMedia)."""
    path = Path(path)
    if path.is_dir():
        return ImageSequence(path)
    if path.suffix.lower() in VIDEO_EXTENSIONS:
        return VideoMedia(path, decoder_threads)
    raise InputError(f"{path}: neither an image folder nor a video ({', '.join(VIDEO_EXTENSIONS)})")


def scene_media(root: str | Path) -> dict[str, Path]:
    """{camera: video file or image folder} for every camera with media in the scene folder."""
    root = Path(root)
    names = set()
    if (root / "videos").is_dir():
        names |= {p.stem for p in (root / "videos").iterdir()
                  if p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS}
    if (root / "images").is_dir():
        names |= {p.name for p in (root / "images").iterdir() if p.is_dir()}
    out = {}
    for name in sorted(names):
        path = find_media(root, name)
        other = root / "images" / name
        if path is not None and path.is_file() and other.is_dir():
            raise InputError(f"camera {name!r} has both {path} and {other}; keep one")
        out[name] = path
    return out


def check_alignment(infos: dict[str, MediaInfo]) -> None:
    """Warn when cameras differ in frame count or rate: frames are then aligned by index only."""
    counts = {c: i.num_frames for c, i in infos.items()}
    rates = {c: round(i.fps, 3) for c, i in infos.items() if i.fps}
    if len(set(counts.values())) > 1:
        logger.warning("cameras have different frame counts %s; frames are aligned by index "
                       "(frame k of every camera is taken as the same instant)", counts)
    if len(set(rates.values())) > 1:
        logger.warning("cameras have different frame rates %s; frames are aligned by index, "
                       "which is wrong unless the videos were recorded in sync at one rate", rates)
