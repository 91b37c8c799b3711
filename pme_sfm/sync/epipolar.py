"""Time offsets, part 2: the epipolar score of a camera pair against their time offset (no I/O).

Camera B relative to A, offsets in B's frames; B's tracks sampled at the instants of A's frames,
so different frame rates share one time axis. Two ways, by size (``pme_sfm.sync.timesync`` picks):
- *small problems* (few tracklets, short clips; e.g. Pose2Sim's one person walking a line): the
  **profile** (``pair_profile``): at every offset each tracklet pair's own best essential matrix
  (OpenCV's 5-point RANSAC) and its truncated-quadratic (MSAC-like) score; each tracklet pair's
  curve minus its median, summed. Linear fits drift on such near-degenerate motion; RANSAC does not.
- *larger ones*: **hypotheses, then verification** (``pair_evidence``): every tracklet pair fitted
  with its own linear 8-point geometry at coarse offsets gives candidate (offset, tracklet pair)s;
  from each, the tracklet pairs its geometry explains (the same people) are fitted with one shared
  geometry at the offsets around it, moving to the best; the hypothesis whose shared geometry
  explains the most joints wins, and its score against offset is the pair's evidence.
The inlier threshold is ``threshold_px`` or twice the measured epipolar noise.
"""
from __future__ import annotations

import numpy as np

from pme_sfm.geometry import skew
from pme_sfm.scene import Camera
from pme_sfm.sync.tracks import Tracklet, correspondences


def homogeneous(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[... x 3] (x, y, 1), all zero where not ``valid`` (zero rows add nothing to the fits)."""
    h = np.empty((*valid.shape, 3), dtype=x.dtype)
    np.copyto(h[..., :2], np.where(valid[..., None], x, 0))
    h[..., 2] = valid
    return h


def sampson2(E: np.ndarray, ha: np.ndarray, hb: np.ndarray) -> np.ndarray:
    """Squared Sampson distances [D x M] of correspondences ha, hb [D x M x 3] to E [D x 3 x 3]."""
    Ea = ha @ np.swapaxes(E, -1, -2)                  # rows: E xa
    Eb = hb @ E                                       # rows: E^T xb
    num = np.einsum("...mi,...mi->...m", hb, Ea) ** 2
    den = Ea[..., 0] ** 2 + Ea[..., 1] ** 2 + Eb[..., 0] ** 2 + Eb[..., 1] ** 2
    return num / np.maximum(den, 1e-30)


def fit_essential(xa: np.ndarray, xb: np.ndarray, tau: float, essential: bool = True,
                  iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Per candidate offset the best rigid epipolar geometry of correspondences xa, xb [D x M x 2]
    (normalised, NaN = none): linear 8-point with Cauchy reweighting, projected onto the essential
    manifold. Returns (E [D x 3 x 3], MSAC-like scores [D])."""
    valid = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
    ha, hb = homogeneous(xa, valid), homogeneous(xb, valid)
    rows = (hb[..., :, None] * ha[..., None, :]).reshape(*valid.shape, 9)   # xb^T E xa = rows . vec(E)
    w = valid.astype(float)
    for _ in range(iterations):
        M = np.swapaxes(rows * w[..., None], -1, -2) @ rows
        _, vecs = np.linalg.eigh(M)
        E = vecs[..., 0].reshape(-1, 3, 3)
        if essential:
            U, _, Vt = np.linalg.svd(E)
            E = U @ np.diag([1.0, 1.0, 0.0]) @ Vt
        err2 = sampson2(E.astype(ha.dtype), ha, hb)
        w = valid / (1.0 + err2 / tau ** 2)
    return E, (valid * np.clip(1.0 - err2 / tau ** 2, 0.0, None)).sum(-1)


def refine_essential_rt(E0: np.ndarray, xa: np.ndarray, xb: np.ndarray, tau: float) -> tuple[np.ndarray, float]:
    """E on the 5-dof manifold (rotation + unit translation) minimising Cauchy-robust Sampson
    distances of xa, xb [M x 2] (scipy least squares), starting from E0. Returns (E, robust cost)."""
    import cv2
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    ok = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
    ha = np.concatenate([xa[ok], np.ones((ok.sum(), 1))], 1)
    hb = np.concatenate([xb[ok], np.ones((ok.sum(), 1))], 1)
    R1, R2, t = cv2.decomposeEssentialMat(E0)
    t = t.ravel()
    R0 = min((R1, R2), key=lambda R: float(np.sum(sampson2((skew(t) @ R)[None], ha[None], hb[None]))))
    # t on the sphere: t = cos|v| t0 + sin|v| v/|v| with v in the tangent plane (basis b1, b2)
    b1 = np.cross(t, [1.0, 0, 0] if abs(t[0]) < 0.9 else [0, 1.0, 0])
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(t, b1)

    def make(p):
        R = Rotation.from_rotvec(p[:3]).as_matrix() @ R0
        v = p[3] * b1 + p[4] * b2
        n = np.linalg.norm(v)
        tt = t if n < 1e-12 else np.cos(n) * t + np.sin(n) * v / n
        return skew(tt) @ R

    def residuals(p):
        E = make(p)
        Ea, Eb = ha @ E.T, hb @ E
        num = np.einsum("mi,mi->m", hb, Ea)
        den = np.sqrt(Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Eb[:, 0] ** 2 + Eb[:, 1] ** 2)
        return num / np.maximum(den, 1e-15)

    res = least_squares(residuals, np.zeros(5), loss="cauchy", f_scale=tau, method="trf", max_nfev=50)
    return make(res.x), float(res.cost)


def score_with(E: np.ndarray, xa: np.ndarray, xb: np.ndarray, tau: float) -> np.ndarray:
    """MSAC-like scores [D] of correspondences [D x M x 2] under one fixed E [3 x 3]."""
    valid = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
    err2 = sampson2(E, homogeneous(xa, valid), homogeneous(xb, valid))
    return np.where(valid, np.clip(1.0 - err2 / tau ** 2, 0.0, None), 0.0).sum(-1)


def ransac_essential(xa: np.ndarray, xb: np.ndarray, tau: float, seed: int = 0,
                     max_iters: int = 500) -> tuple[np.ndarray, float]:
    """OpenCV's 5-point RANSAC essential matrix on normalised correspondences [M x 2] (NaN = none);
    returns (E, MSAC-like score), (identity, -1) when it fails."""
    import cv2

    ok = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
    if ok.sum() < 8:
        return np.eye(3), -1.0
    pa, pb = xa[ok].astype(np.float64), xb[ok].astype(np.float64)
    cv2.setRNGSeed(int(seed))
    Es, _ = cv2.findEssentialMat(pa, pb, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=float(tau),
                                 maxIters=int(max_iters))
    if Es is None:
        return np.eye(3), -1.0
    best = (np.eye(3), -1.0)
    for E in Es.reshape(-1, 3, 3):
        sc = float(score_with(E, pa[None], pb[None], tau)[0])
        if sc > best[1]:
            best = (E, sc)
    return best


def pair_focal(cam_a: Camera, cam_b: Camera) -> float:
    return 0.25 * (cam_a.K[0, 0] + cam_a.K[1, 1] + cam_b.K[0, 0] + cam_b.K[1, 1])


def _hypotheses(tracks_a, tracks_b, fps_a, fps_b, coarse: np.ndarray, tau: float, conf: dict):
    """Candidate (prominence, offset, ia, ib): every tracklet pair fitted with its own geometry at
    the ``coarse`` offsets, its 3 peaks standing highest above that pair's median; and the number of
    tracklet pairs that overlap at all."""
    hyps, n = [], 0
    for ia, a in enumerate(tracks_a):
        for ib, b in enumerate(tracks_b):
            c = correspondences(a, b, fps_a, fps_b, coarse, conf, step=conf["hypothesis_frame_step"])
            if c is None:
                continue
            xa, xb, use = c
            E, s = fit_essential(xa.astype(np.float32), xb.astype(np.float32), tau,
                                 iterations=conf["hypothesis_iterations"])
            prominence = s - np.median(s)
            for k in np.argsort(-prominence)[:3]:
                hyps.append((float(prominence[k]), float(coarse[use][k]), ia, ib))
            n += 1
    hyps.sort(reverse=True)
    return hyps, n


def _verify(hyps, tracks_a, tracks_b, fps_a, fps_b, tau: float, conf: dict):
    """(score, E, offset, tracklet pairs) of the best verified hypothesis: each hypothesis (a tracklet
    pair at an offset) gives a geometry; the tracklet pairs it explains are fitted with one shared
    geometry at the offsets near it, moving to the best (a local search); the hypothesis whose
    shared geometry explains the most joints wins. E is None when none could be fitted."""
    best = (-1.0, None, 0.0, [])
    seen = set()
    cache: dict = {}

    def fit(selected, k):
        key = (tuple((id(a), id(b)) for a, b in selected), k)
        if key not in cache:
            cache[key] = joint_fit(selected, fps_a, fps_b, k, tau, conf)
        return cache[key]

    for _, off, ia, ib in hyps:
        if len(seen) >= conf["max_hypotheses"]:
            break
        if (off, ia, ib) in seen:
            continue
        seen.add((off, ia, ib))
        c = correspondences(tracks_a[ia], tracks_b[ib], fps_a, fps_b, np.array([off]), conf)
        if c is None:
            continue
        E = fit_essential(c[0], c[1], tau, iterations=4)[0][0]
        k, score, selected = off, -1.0, []
        for _ in range(4):
            selected = explained_pairs(tracks_a, tracks_b, fps_a, fps_b, k, E, tau, conf)
            if not selected:
                break
            window = k + np.arange(-3, 4)
            fits = [fit(selected, float(w)) for w in window]
            i = int(np.argmax([f[1] for f in fits]))
            E, score = fits[i]
            if window[i] == k:
                break
            k = float(window[i])
        if score > best[0]:
            best = (score, E, k, selected)
    return best


def pair_evidence(cam_a: Camera, cam_b: Camera, tracks_a: list[Tracklet], tracks_b: list[Tracklet],
                  fps_a: float, fps_b: float, offsets_b_frames: np.ndarray, conf: dict):
    """Score against offset [D] of a camera pair, and the essential matrix behind it.

    1. Hypotheses (``_hypotheses``): every tracklet pair fitted with its own geometry at every other
       candidate offset; the peaks that stand highest above that pair's median give candidate
       essential matrices.
    2. Verification (``_verify``): each candidate E scores the offsets near it over all tracklet
       pairs; one rigid camera pair must explain all people at the right offset.
    Returns (score [D], tracklet pairs, E or None, best offset, inlier threshold).
    """
    tau = conf["threshold_px"] / pair_focal(cam_a, cam_b)
    hyps, n = _hypotheses(tracks_a, tracks_b, fps_a, fps_b, offsets_b_frames[::2], tau, conf)
    if not hyps:
        return np.zeros(len(offsets_b_frames)), 0, None, float("nan"), tau
    if conf["adaptive_threshold"]:
        tau = noise_scale(tracks_a, tracks_b, fps_a, fps_b, hyps[0], tau, conf)
    best = _verify(hyps, tracks_a, tracks_b, fps_a, fps_b, tau, conf)
    if best[1] is None:
        return np.zeros(len(offsets_b_frames)), n, None, float("nan"), tau
    # the evidence: the winning geometry's score against offset over the tracklet pairs it explains
    # (the same people; other pairings would add chance alignments of different people)
    E = best[1]
    totals = np.zeros(len(offsets_b_frames))
    for a, b in best[3]:
        c = correspondences(a, b, fps_a, fps_b, offsets_b_frames, conf, step=2)
        if c is not None:
            totals[c[2]] += score_with(E, c[0], c[1], tau)
    return totals, n, E, float(best[2]), tau


def _profile_curve(xa: np.ndarray, xb: np.ndarray, use: np.ndarray, n_offsets: int, tau0: float,
                   conf: dict) -> tuple[np.ndarray, float]:
    """One tracklet pair's RANSAC score [n_offsets] at the offsets ``use`` (its correspondences
    xa, xb [D' x M x 2]) minus its median, clipped at 0; and the inlier threshold it used."""
    ks = np.flatnonzero(use)

    def sample(d):
        ok = np.flatnonzero(np.isfinite(xa[d]).all(-1) & np.isfinite(xb[d]).all(-1))
        if len(ok) > conf["profile_max_points"]:
            ok = ok[np.linspace(0, len(ok) - 1, conf["profile_max_points"]).astype(int)]
        return xa[d][ok], xb[d][ok]

    # the joints' noise: the smallest robust epipolar spread over a coarse scan of offsets
    # (the right offset shows the detector's noise, wrong ones more)
    spread = []
    for d in range(0, len(ks), max(1, len(ks) // 12)):
        pa, pb = sample(d)
        E, sc = ransac_essential(pa, pb, 5 * tau0, conf["seed"])
        if sc > 0:
            e = np.sqrt(sampson2(E[None], homogeneous(pa, np.ones(len(pa), bool))[None],
                                 homogeneous(pb, np.ones(len(pb), bool))[None]))[0]
            spread.append(1.4826 * np.median(e))
    tau = max(tau0, 2.0 * min(spread)) if spread else tau0
    # coarse (every other offset), then every offset within 3 of the best coarse ones
    curve = np.full(n_offsets, np.nan)
    done = np.zeros(len(ks), bool)
    for d in range(0, len(ks), 2):
        pa, pb = sample(d)
        curve[ks[d]] = ransac_essential(pa, pb, tau, conf["seed"], conf["profile_ransac_iters"])[1]
        done[d] = True
    coarse = np.nan_to_num(curve[ks], nan=-np.inf)
    for top in np.argsort(-coarse)[:3]:
        for d in range(max(0, top - 3), min(len(ks), top + 4)):
            if not done[d]:
                pa, pb = sample(d)
                curve[ks[d]] = ransac_essential(pa, pb, tau, conf["seed"], conf["profile_ransac_iters"])[1]
                done[d] = True
    # offsets left out take their neighbours' mean (they are far from the peaks)
    idx = np.flatnonzero(np.isfinite(curve))
    if len(idx):
        miss = ks[~done]
        curve[miss] = np.interp(miss, idx, curve[idx])
    base = np.nanmedian(curve)
    return np.clip(np.nan_to_num(curve - base, nan=0.0), 0.0, None), tau


def pair_profile(cam_a: Camera, cam_b: Camera, tracks_a: list[Tracklet], tracks_b: list[Tracklet],
                 fps_a: float, fps_b: float, offsets_b_frames: np.ndarray, conf: dict):
    """Score against offset of a camera pair by the profile: at every offset, every tracklet pair's
    own best geometry (OpenCV 5-point RANSAC, at most ``profile_max_points`` joints) and its score;
    each tracklet pair's curve minus its median, summed. Used when the problem is small (few people,
    short clips: one person walking a line, where the shared-geometry hypotheses of
    ``pair_evidence`` drift). Same returns as ``pair_evidence``."""
    tau0 = conf["threshold_px"] / pair_focal(cam_a, cam_b)
    total = np.zeros(len(offsets_b_frames))
    n, best_pair = 0, None
    for ia, a in enumerate(tracks_a):
        for ib, b in enumerate(tracks_b):
            c = correspondences(a, b, fps_a, fps_b, offsets_b_frames, conf)
            if c is None:
                continue
            curve, tau = _profile_curve(*c, len(offsets_b_frames), tau0, conf)
            if best_pair is None or curve.max() > best_pair[0]:
                best_pair = (curve.max(), ia, ib, tau)
            total += curve
            n += 1
    if best_pair is None or total.max() <= 0:
        return total, n, None, float("nan"), tau0
    k = float(offsets_b_frames[int(np.argmax(total))])
    _, ia, ib, tau = best_pair
    c = correspondences(tracks_a[ia], tracks_b[ib], fps_a, fps_b, np.array([k]), conf)
    E, _ = ransac_essential(c[0][0], c[1][0], tau, conf["seed"])
    return total, n, E, k, tau


def noise_scale(tracks_a, tracks_b, fps_a, fps_b, hyp, tau: float, conf: dict) -> float:
    """The inlier threshold of a camera pair: ``threshold_px``, or twice the joints' robust epipolar
    noise when larger (real detectors err by ~1% of a person's height: 12 px on pose2sim's 1920 px
    portraits, 2-3 px on the synthetic scenes), measured on the strongest hypothesis fitted loosely."""
    _, off, ia, ib = hyp
    c = correspondences(tracks_a[ia], tracks_b[ib], fps_a, fps_b, np.array([off]), conf)
    if c is None:
        return tau
    xa, xb = c[0][0], c[1][0]
    valid = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
    if valid.sum() < 16:
        return tau
    E, _ = fit_essential(xa[valid][None], xb[valid][None], 10 * tau, iterations=5)
    e = np.sqrt(sampson2(E, homogeneous(xa[valid], np.ones(valid.sum(), bool))[None],
                          homogeneous(xb[valid], np.ones(valid.sum(), bool))[None]))[0]
    return float(max(tau, 2.0 * 1.4826 * np.median(e)))


def sampson_at(tracks_a, tracks_b, fps_a, fps_b, offset: float, E: np.ndarray, conf: dict):
    """For each tracklet pair with common joints at one offset: (a, b, xa, xb, valid, squared
    Sampson errors under E)."""
    for a in tracks_a:
        for b in tracks_b:
            c = correspondences(a, b, fps_a, fps_b, np.array([offset]), conf)
            if c is None:
                continue
            xa, xb = c[0][0], c[1][0]
            valid = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
            yield a, b, xa, xb, valid, sampson2(E, homogeneous(xa, valid), homogeneous(xb, valid))


def explained_pairs(tracks_a, tracks_b, fps_a, fps_b, k: float, E: np.ndarray, tau: float, conf: dict):
    """Tracklet pairs of which E explains at least half the joints at offset k (the same people)."""
    out = []
    for a, b, _, _, valid, e2 in sampson_at(tracks_a, tracks_b, fps_a, fps_b, k, E, conf):
        if valid.sum() >= 16 and (valid & (e2 < 4 * tau ** 2)).sum() >= 0.5 * valid.sum():
            out.append((a, b))
    return out


def joint_fit(selected, fps_a, fps_b, k: float, tau: float, conf: dict, kernel: bool = False):
    """(E, score) of one geometry fitted to all selected tracklet pairs at offset k."""
    xs_a, xs_b = [], []
    for a, b in selected:
        c = correspondences(a, b, fps_a, fps_b, np.array([k]), conf, kernel=kernel)
        if c is not None:
            xs_a.append(c[0][0])
            xs_b.append(c[1][0])
    if not xs_a:
        return np.eye(3), -1.0
    xa, xb = np.concatenate(xs_a), np.concatenate(xs_b)
    E, score = fit_essential(xa[None], xb[None], tau, iterations=4)
    E, score = E[0], float(score[0])
    if conf["ransac"]:
        # the 5-point RANSAC copes with the near-degenerate configurations of one person walking a
        # line, where the linear 8-point fit drifts; the better-scoring geometry is kept
        E2, s2 = ransac_essential(xa, xb, tau, conf["seed"])
        if s2 > score:
            E, score = E2, s2
    return E, score
