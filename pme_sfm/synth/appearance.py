"""Appearance features that behave like a real re-ID network's embeddings (pure numpy, no I/O).

A feature is the L2-normalised sum of weighted random components (each about unit norm in D
dimensions, so random components are nearly orthogonal and the cosine of two features is about
the weighted share of the components they have in common):

- ``common``: one vector shared by everybody (real embeddings are not centred);
- ``identity``: per person (pairs listed as similar share most of it: same clothes);
- ``view``: per person, a smooth function of the angle between the person's facing direction and
  the camera (first and second harmonics: front and back look different);
- ``shared_view``: the same function for everybody (all backs look a bit alike);
- ``camera``: per camera (lighting, white balance, background);
- ``pose``: per person, a function of the gait phase;
- ``track``: per person and camera, AR(1) noise over frames (slowly changing pose and background);
- ``jitter``: independent per detection.

Then a detection hidden by another person takes in part of the occluder's appearance (the box
holds both), and the small-magnitude elements flip sign from frame to frame, as Xu & Kitani
(PME, Sec. 3.1) observe for real re-ID networks. The default weights are calibrated so that
same-frame cross-view cosines average 0.37 for the same person and 0.08 for different people,
the figures of the real person-reidentification-retail-0287 model on real views.
"""
from __future__ import annotations

import numpy as np

from pme_sfm.synth.draws import ReservedDraws

# Component weights (amplitudes; cosines scale with their squares).
DEFAULT_WEIGHTS = {
    "common": 0.44, "identity": 0.84, "view": 0.3, "shared_view": 0.12, "camera": 0.5,
    "pose": 0.1, "track": 0.1, "jitter": 0.9,
}
_HARMONICS = (1.0, 0.55)  # amplitudes of cos/sin(m * view angle), m = 1, 2
_WINDOW_FRAMES = 1000     # track noise made this many frames at a time


def _unit_gaussian(rng: np.random.Generator, *shape_dim) -> np.ndarray:
    dim = shape_dim[-1]
    return rng.standard_normal(shape_dim) / np.sqrt(dim)


def _normalize(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


class AppearanceModel:
    """Re-ID-like embeddings for ``num_people`` people seen by ``camera_names`` over ``num_frames``.

    similar_pairs: [(a, b)] people whose appearance components correlate with ``similar_cosine``.
    """

    def __init__(self, num_people: int, camera_names: list[str], num_frames: int, rng: np.random.Generator,
                 dim: int = 256, weights: dict | None = None, similar_pairs=(), similar_cosine: float = 0.7,
                 track_correlation: float = 0.9, sign_flip_prob: float = 0.4, flip_quantile: float = 0.5,
                 occlusion_mixing: float = 0.8, view_harmonics=_HARMONICS):
        self.dim = dim
        self.w = {**DEFAULT_WEIGHTS, **(weights or {})}
        self.rng = rng
        self.sign_flip_prob = sign_flip_prob
        self.flip_quantile = flip_quantile
        self.occlusion_mixing = occlusion_mixing
        self.harmonics = np.asarray(view_harmonics, float) / np.linalg.norm(view_harmonics)
        M, P, D = len(self.harmonics), num_people, dim
        # identities exactly orthogonal to each other and to the common part: with only a few
        # people, chance correlations (~1/sqrt(D)) would otherwise shift the calibrated means
        basis = np.linalg.qr(rng.standard_normal((D, P + 1)))[0].T if P + 1 <= D \
            else _unit_gaussian(rng, P + 1, D) * np.sqrt(D)
        self.common, self.identity = basis[0], basis[1:].copy()
        self.view = _unit_gaussian(rng, P, M, 2, D)       # cos / sin bases per harmonic
        self.pose = _unit_gaussian(rng, P, 2, D)
        for a, b in similar_pairs:  # same clothes: identity and view-dependent look both alike
            c, s = similar_cosine, np.sqrt(max(0.0, 1 - similar_cosine ** 2))
            self.identity[b] = c * self.identity[a] + s * self.identity[b]
            self.view[b] = c * self.view[a] + s * self.view[b]
        self.shared_view = _unit_gaussian(rng, M, 2, D)
        self.camera = {name: _unit_gaussian(rng, D) for name in camera_names}
        # AR(1) track noise per camera and person, over frames; unit stationary variance. Reserved, not
        # held: 30,000 frames of it are 184 MB per camera
        self.track = {name: TrackNoise(rng, num_frames, P, D, track_correlation) for name in camera_names}

    def _view_term(self, basis: np.ndarray, angle: np.ndarray) -> np.ndarray:
        """basis [N x M x 2 x D], angle [N] -> [N x D]"""
        m = np.arange(1, len(self.harmonics) + 1)
        cs = np.stack([np.cos(angle[:, None] * m), np.sin(angle[:, None] * m)], -1)  # [N x M x 2]
        return np.einsum("nmc,nmcd->nd", cs * self.harmonics[None, :, None], basis)

    def person_look(self, person: np.ndarray, view_angle_rad: np.ndarray) -> np.ndarray:
        """The appearance a person shows from a view angle, without camera and noise terms [N x D]."""
        w = self.w
        shared = np.broadcast_to(self.shared_view, (len(person),) + self.shared_view.shape)
        return (w["common"] * self.common + w["identity"] * self.identity[person]
                + w["view"] * self._view_term(self.view[person], view_angle_rad)
                + w["shared_view"] * self._view_term(shared, view_angle_rad))

    def reserve(self, n: int) -> "FeatureDraws":
        """The random numbers of ``n`` detections' features, taken from the model's stream now in the order
        ``features`` (or ``spurious_features``) would draw them, handed out later chunk by chunk."""
        return FeatureDraws(self.rng, n, self.dim, flips=self.sign_flip_prob > 0)

    def features(self, camera: str, frame: np.ndarray, person: np.ndarray, view_angle_rad: np.ndarray,
                 gait_phase_rad: np.ndarray, occluded_fraction: np.ndarray | None = None,
                 occluder: np.ndarray | None = None,
                 occluder_view_rad: np.ndarray | None = None, draws: "FeatureDraws | None" = None) -> np.ndarray:
        """Embeddings [N x D] of N detections (arrays [N], frames in increasing order) in one camera.

        draws: the next N rows of a ``reserve``; None draws them now (the same numbers)."""
        w, N = self.w, len(person)
        draws = draws if draws is not None else self.reserve(N)
        jitter, flip_u = draws.take(N)
        person = np.asarray(person, int)
        x = self.person_look(person, view_angle_rad)
        x = x + w["camera"] * self.camera[camera]
        x = x + w["pose"] * np.einsum("nc,ncd->nd", np.stack([np.cos(gait_phase_rad),
                                                               np.sin(gait_phase_rad)], -1),
                                      self.pose[person])
        x = x + w["track"] * self.track[camera].at(np.asarray(frame, int), person)
        x = x + w["jitter"] * jitter
        if occluder is not None and occluded_fraction is not None:
            mix = (occluder >= 0) * self.occlusion_mixing * np.asarray(occluded_fraction, float)
            if mix.any():
                q = np.where(occluder >= 0, occluder, 0)
                other = self.person_look(q, occluder_view_rad if occluder_view_rad is not None
                                         else view_angle_rad)
                x = x + mix[:, None] * other
        return self._flip(_normalize(x), flip_u)

    def spurious_features(self, camera: str, parent: np.ndarray, parent_features: np.ndarray | None,
                          draws: "FeatureDraws | None" = None):
        """Features of false detections [N x D]: a fragment looks partly like its parent person,
        a ghost like nobody in particular. draws: as for ``features``."""
        N = len(parent)
        draws = draws if draws is not None else self.reserve(N)
        noise, flip_u = draws.take(N)
        x = (self.w["common"] * self.common + self.w["camera"] * self.camera[camera] + 0.7 * noise)
        if parent_features is not None:
            x = x + np.where((np.asarray(parent) >= 0)[:, None], 0.7 * parent_features, 0.0)
        return self._flip(_normalize(x), flip_u)

    def _flip(self, x: np.ndarray, u: np.ndarray | None) -> np.ndarray:
        """Flip the sign of some small-magnitude elements (per detection, per dimension); u: uniform [N x D]."""
        if self.sign_flip_prob <= 0 or not len(x):
            return x
        small = np.abs(x) < np.quantile(np.abs(x), self.flip_quantile, axis=-1, keepdims=True)
        flip = small & (u < self.sign_flip_prob)
        return np.where(flip, -x, x)


class FeatureDraws:
    """The random numbers of n features: unit Gaussian vectors [n x D], then (when signs flip) uniforms [n x D],
    reserved in that order as one call of ``features`` draws them."""

    def __init__(self, rng: np.random.Generator, n: int, dim: int, flips: bool):
        self._dim = dim
        self._normal = ReservedDraws(rng, "standard_normal", (dim,), n)
        self._uniform = ReservedDraws(rng, "random", (dim,), n) if flips and n else None

    def take(self, n: int) -> tuple[np.ndarray, np.ndarray | None]:
        """(Gaussian rows / sqrt(D) [n x D], uniform rows [n x D] or None) of the next n features."""
        normal = self._normal.take(n) / np.sqrt(self._dim)
        return normal, None if self._uniform is None else self._uniform.take(n)


class TrackNoise:
    """One camera's AR(1) feature noise [F x P x D] over frames, unit stationary variance, made frame by
    frame when ``at`` asks for it: one window of frames in memory, not all F. Asking for increasing frames
    makes each frame once; an earlier frame starts again from frame 0 (the same numbers)."""

    def __init__(self, rng: np.random.Generator, num_frames: int, num_people: int, dim: int, rho: float):
        self._draws = ReservedDraws(rng, "standard_normal", (num_people, dim), num_frames)
        self._dim, self._rho, self._shape = dim, rho, (num_people, dim)
        self._next = 0          # the first frame not made yet
        self._last = None       # the noise at frame _next - 1

    def at(self, frame: np.ndarray, person: np.ndarray) -> np.ndarray:
        """The noise [N x D] of N (frame, person) pairs."""
        if not len(frame):
            return np.zeros((0, self._dim))
        first, stop = int(frame.min()), int(frame.max()) + 1
        if first < self._next:
            self._draws.restart()
            self._next, self._last = 0, None
        window = np.empty((stop - first,) + self._shape)
        step = np.sqrt(1 - self._rho ** 2)
        while self._next < stop:
            n = min(stop - self._next, _WINDOW_FRAMES)
            noise = self._draws.take(n) / np.sqrt(self._dim)
            for i in range(n):
                self._last = noise[i] if self._last is None else self._rho * self._last + step * noise[i]
                if self._next + i >= first:
                    window[self._next + i - first] = self._last
            self._next += n
        return window[frame - first, person]


def cross_view_cosines(poses: dict, identities: dict) -> dict[str, float]:
    """Mean cosine of same-frame cross-view feature pairs, same person vs different people.

    poses: {camera: {frame: PoseFrame}}; identities: {(camera, frame): [P] GT ids, -1 = spurious}.
    Spurious detections are left out. Returns {"same": mean, "different": mean, "n_same", "n_different"}.
    """
    by_frame: dict[int, list] = {}
    for cam, frames in poses.items():
        for f, pf in frames.items():
            if pf.features is None or not len(pf):
                continue
            ids = np.asarray(identities[(cam, f)])
            keep = ids >= 0
            by_frame.setdefault(f, []).append((cam, ids[keep], _normalize(pf.features[keep])))
    sums = {"same": [0.0, 0], "different": [0.0, 0]}
    for views in by_frame.values():
        for i in range(len(views)):
            for j in range(i + 1, len(views)):
                _, ids_a, fa = views[i]
                _, ids_b, fb = views[j]
                cos = fa @ fb.T
                same = ids_a[:, None] == ids_b[None, :]
                sums["same"][0] += cos[same].sum()
                sums["same"][1] += same.sum()
                sums["different"][0] += cos[~same].sum()
                sums["different"][1] += (~same).sum()
    return {"same": sums["same"][0] / max(sums["same"][1], 1),
            "different": sums["different"][0] / max(sums["different"][1], 1),
            "n_same": int(sums["same"][1]), "n_different": int(sums["different"][1])}
