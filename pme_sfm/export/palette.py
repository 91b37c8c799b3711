"""One colour per identity, the same everywhere: overlays, PLYs, the preview and the Rerun recording.

``identity_rgb(id)`` is the colour of person ``id`` (RGB 0..255); unmatched detections (id -1, or
any negative id) are grey. The palette is Sasha Trubetskoy's 20 distinct colours without white,
black and grey (so no person is mistaken for an unmatched detection), cycled after 18 ids.
"""
from __future__ import annotations

import numpy as np

PALETTE = np.array([
    (230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
    (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (220, 190, 255),
    (170, 110, 40), (128, 0, 0), (170, 255, 195), (128, 128, 0), (0, 0, 128), (255, 215, 180),
], dtype=np.uint8)
UNMATCHED_RGB = (160, 160, 160)


def identity_rgb(identity: int) -> tuple[int, int, int]:
    """RGB colour of a person id; grey for negative ids (unmatched)."""
    if int(identity) < 0:
        return UNMATCHED_RGB
    r, g, b = PALETTE[int(identity) % len(PALETTE)]
    return int(r), int(g), int(b)


def identity_bgr(identity: int) -> tuple[int, int, int]:
    """``identity_rgb`` in OpenCV's channel order, for drawing on BGR images."""
    r, g, b = identity_rgb(identity)
    return b, g, r


def identity_rgb_array(ids) -> np.ndarray:
    """RGB uint8 [N x 3] of ids [N]."""
    ids = np.asarray(ids, int).reshape(-1)
    return np.array([identity_rgb(i) for i in ids], np.uint8).reshape(-1, 3)


def as_rgb_uint8(colors, n: int) -> np.ndarray:
    """[n x 3] uint8 RGB from colours in 0..255 or 0..1 (grey when None)."""
    if colors is None:
        return np.full((n, 3), 160, np.uint8)
    c = np.asarray(colors)
    if c.shape != (n, 3):
        raise ValueError(f"{c.shape=} but expected ({n}, 3) colours.")
    if np.issubdtype(c.dtype, np.floating) and c.size and c.max() <= 1.0:
        c = c * 255.0
    return np.clip(np.round(c), 0, 255).astype(np.uint8)
