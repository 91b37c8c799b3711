"""Cross-view person matching benchmark in the shape of the PME paper's Tables 1, 3 and 4.

    .venv/bin/python tools/eval_matching.py [--presets default,crowded] [--frames 200] [--seed 0]
                                            [--shelf ../shared/data/shelf | --shelf-scene SCENE]

Per synthetic preset (and Shelf when given): Purity, RI, ARI and F-score pooled over frames
(pairs within one frame, as the paper) and the median per-frame clustering time, for
- ours (track features + multi-step clustering), its ablations (no tracking, the track
  feature variants of Table 4, step 1 only, input order instead of SDS), the full stage
  (appearance + geometry, and its global-id consistency over time);
- the paper's baselines on the same (track) features and the same per-frame K: k-means,
  k-means++, COP-k-means (Wagstaff et al. 2001, same-camera cannot-links), spectral,
  agglomerative (Ward), DBSCAN, Gaussian mixture.
K is the scene's GT number of people (as in the paper); per frame it is made feasible with
``matching_frames.frame_cluster_bounds``. Prints Markdown tables; a tool, not a test.
"""
from __future__ import annotations

import argparse
import collections
import logging
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from pme_sfm.matching import frames as matching_frames
from pme_sfm.matching import match_people as mp
from pme_sfm.matching.clustering import MultiStepClustering
from pme_sfm.matching.track_features import detection_track_features
from pme_sfm.evaluation.metrics import clustering_scores, pooled_clustering_scores
from pme_sfm.scene import load_scene, read_gt

logger = logging.getLogger("eval_matching")


# ----------------------------------------------------------------------------- baselines

def cop_kmeans(X, groups, k, rng, max_iter=30):
    """COP-k-means (Wagstaff et al. 2001): samples of one camera cannot link.

    Samples are assigned in input order to the nearest centre holding no sample of their
    camera yet; a sample with no such centre is left unmatched (-1; the original fails).
    """
    centers = X[rng.choice(len(X), k, replace=False)]
    labels = np.full(len(X), -1)
    for _ in range(max_iter):
        new = np.full(len(X), -1)
        taken = set()
        d = ((X[:, None] - centers[None]) ** 2).sum(-1)
        for i in range(len(X)):
            for c in np.argsort(d[i]):
                if (c, groups[i]) not in taken:
                    new[i] = c
                    taken.add((c, groups[i]))
                    break
        for c in range(k):
            if (new == c).any():
                centers[c] = X[new == c].mean(0)
        if np.array_equal(new, labels):
            break
        labels = new
    return labels


def baselines(seed):
    from sklearn.cluster import DBSCAN, AgglomerativeClustering, KMeans, SpectralClustering
    from sklearn.mixture import GaussianMixture

    def kmeans(init):
        return lambda X, g, k: KMeans(k, init=init, n_init=4, random_state=seed).fit_predict(X)

    def spectral(X, g, k):
        d2 = ((X[:, None] - X[None]) ** 2).sum(-1)
        affinity = np.exp(-d2 / max(np.median(d2[d2 > 0]), 1e-9))
        return SpectralClustering(k, affinity="precomputed", random_state=seed).fit_predict(affinity)

    def dbscan(X, g, k):
        d = np.linalg.norm(X[:, None] - X[None], axis=-1)
        cross = d[g[:, None] != g[None]]
        eps = float(np.quantile(cross, 0.25)) if len(cross) else 0.5  # no GT used
        return DBSCAN(eps=eps, min_samples=2).fit_predict(X)

    return {
        "k-means (Kanungo et al.)": kmeans("random"),
        "k-means++ (Arthur et al.)": kmeans("k-means++"),
        "COP-k-means (Wagstaff et al.)": lambda X, g, k: cop_kmeans(X, g, k, np.random.default_rng(seed)),
        "Spectral (Ng et al.)": spectral,
        "Agglomerative, Ward (Mullner)": lambda X, g, k: AgglomerativeClustering(k).fit_predict(X),
        "DBSCAN (Schubert et al.)": dbscan,
        "Gaussian mixture (He et al.)": lambda X, g, k: GaussianMixture(
            k, covariance_type="spherical", random_state=seed).fit_predict(X),
    }


# ----------------------------------------------------------------------------- evaluation

def frame_truth(samples, gt):
    return np.array([gt[(c, samples.frame)][d] for c, d in samples.keys], dtype=int)


def evaluate_per_frame(samples, truths, k, fn):
    """fn(samples, K_f, min_size, max_size) -> labels; returns (scores, median ms)."""
    results, ms = [], []
    for s, t in zip(samples, truths):
        kf, lo, hi = matching_frames.frame_cluster_bounds(len(s), s.groups, k)
        t0 = time.perf_counter()
        labels = fn(s, kf, lo, hi)
        ms.append(1e3 * (time.perf_counter() - t0))
        results.append((np.asarray(labels), t))
    return pooled_clustering_scores(results), float(np.median(ms))


def ours(**params):
    def run(s, k, lo, hi):
        if len(np.unique(s.groups)) < 2:
            return np.full(len(s), -1)
        est = MultiStepClustering(k, min_size=lo, max_size=hi, **params)
        labels = est.fit_predict(s.X, groups=s.groups)
        if params.get("_step1"):
            return est.step1_labels_
        return matching_frames.unmatch_single_camera_clusters(labels, s.groups)
    return run


def ours_step1(s, k, lo, hi):
    if len(np.unique(s.groups)) < 2:
        return np.full(len(s), -1)
    est = MultiStepClustering(k, min_size=lo, max_size=hi).fit(s.X, groups=s.groups)
    return est.step1_labels_


def stage_scores(scene, gt, conf):
    """Run the whole stage; per-frame scores and the id consistency over all frames."""
    t0 = time.perf_counter()
    ids, report = mp.match_scene(scene, {**mp.default_conf, **conf}, progress=False)
    elapsed = time.perf_counter() - t0
    per_frame = collections.defaultdict(lambda: ([], []))
    for (cam, f), t in gt.items():
        per_frame[f][0].extend(ids[(cam, f)])
        per_frame[f][1].extend(t)
    frames = [(np.array(p), np.array(t)) for p, t in per_frame.values()]
    whole = clustering_scores(np.concatenate([p for p, _ in frames]),
                              np.concatenate([t for _, t in frames]))
    ms = 1e3 * elapsed / max(len(frames), 1)
    return pooled_clustering_scores(frames), whole, ms, report


def evaluate_scene(scene_dir, seed):
    scene = load_scene(scene_dir)
    gt = read_gt(scene_dir).identities
    k = len({int(i) for v in gt.values() for i in v if i >= 0})
    rows = []
    if scene.has_features:
        link, short = matching_frames.build_tracks(scene, [None, 10])
        all_short = [t for ts in short.values() for t in ts]

        def samples_for(method):
            feats = detection_track_features(scene.poses, all_short, method)
            ss = [s for s in matching_frames.build_frame_samples(scene, feats, link, mp.default_conf["min_confident_joints"],
                                                    mp.default_conf["min_joint_score"]) if len(s)]
            return ss, [frame_truth(s, gt) for s in ss]

        base, truths = samples_for("max_sign_voting")
        rows.append(("**Ours** (max of sign voting, multi-step)",
                     *evaluate_per_frame(base, truths, k, ours(random_state=seed))))
        none, t_none = samples_for("none")
        rows.append(("Ours w/o tracking", *evaluate_per_frame(none, t_none, k, ours(random_state=seed))))
        for method, name in (("mean", "Ours, track feature: mean"), ("max", "Ours, track feature: max"),
                             ("mean_sign_voting", "Ours, track feature: mean of sign voting")):
            ss, tt = samples_for(method)
            rows.append((name, *evaluate_per_frame(ss, tt, k, ours(random_state=seed))))
        rows.append(("Ours, step 1 only (no source constraint)",
                     *evaluate_per_frame(base, truths, k, ours_step1)))
        rows.append(("Ours, step 3 in input order (no SDS)", *evaluate_per_frame(
            base, truths, k, ours(random_state=seed, reassign_order="input"))))
        for name, fn in baselines(seed).items():
            rows.append((name, *evaluate_per_frame(
                base, truths, k, lambda s, kf, lo, hi, fn=fn: fn(s.X, s.groups, kf))))
        cues = "both"
    else:
        cues = "geometry"
    for stage_cues in (["appearance", cues] if cues == "both" else [cues]):
        per_frame, whole, ms, report = stage_scores(scene, gt, {"num_people": k, "cues": stage_cues,
                                                                "random_state": seed})
        label = "+".join(report["cues"])
        rows.append((f"Stage `match` ({label}), per frame", per_frame, ms))
        rows.append((f"Stage `match` ({label}), ids over all frames", whole, ms))
    return rows, k, scene


def table(rows) -> str:
    out = ["| Method | Purity | RI | ARI | F-score | ms/frame |", "|---|---|---|---|---|---|"]
    for name, s, ms in rows:
        out.append(f"| {name} | {s['purity']:.3f} | {s['rand_index']:.3f} | "
                   f"{s['adjusted_rand_index']:.3f} | {s['f_score']:.3f} | {ms:.2f} |")
    return "\n".join(out)


def benchmark_speed(seed, repeats=200):
    """Median ms of one fit on a frame of 5 cameras x 6 people (256-D unit features)."""
    rng = np.random.default_rng(seed)
    proto = rng.normal(size=(6, 256))
    ids = np.tile(np.arange(6), 5)
    groups = np.repeat(np.arange(5), 6)
    times = []
    for r in range(repeats):
        X = proto[ids] + rng.normal(size=(30, 256)) * 0.1
        X /= np.linalg.norm(X, axis=1, keepdims=True)
        t0 = time.perf_counter()
        MultiStepClustering(6, random_state=r).fit(X, groups=groups)
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times)), float(np.percentile(times, 95))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", default="easy,default,shelf_like,crowded",
                        help="comma-separated synthetic presets")
    parser.add_argument("--frames", type=int, default=200, help="frames per synthetic scene")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scenes and clusterings")
    parser.add_argument("--shelf", type=Path, default=None,
                        help="Shelf source folder (../shared/data/shelf) to convert and evaluate")
    parser.add_argument("--shelf-scene", type=Path, default=None, help="an already converted Shelf scene")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname).1s %(name)s: %(message)s")
    warnings.filterwarnings("ignore")  # sklearn convergence chatter on tiny frames

    from pme_sfm.synth.synthesize import main as synthesize

    med, p95 = benchmark_speed(args.seed)
    sys.stdout.write(f"MultiStepClustering on a frame of 5 cameras x 6 people: median {med:.2f} ms, "
                     f"95th percentile {p95:.2f} ms\n\n")
    with tempfile.TemporaryDirectory() as tmp:
        scenes = []
        for preset in [p for p in args.presets.split(",") if p]:
            scenes.append((f"synthetic `{preset}`", synthesize(
                Path(tmp) / preset, preset, {"num_frames": args.frames, "seed": args.seed})))
        if args.shelf_scene is not None:
            scenes.append(("Shelf", args.shelf_scene))
        elif args.shelf is not None:
            from pme_sfm.datasets.convert import main as convert
            scenes.append(("Shelf", convert("shelf", args.shelf, Path(tmp) / "shelf")))
        for name, scene_dir in scenes:
            rows, k, scene = evaluate_scene(scene_dir, args.seed)
            n_det = sum(len(pf) for fr in scene.poses.values() for pf in fr.values())
            sys.stdout.write(f"### {name}: {len(scene.cameras)} cameras, K = {k}, "
                             f"{len(scene.frames)} frames, {n_det} detections\n\n")
            sys.stdout.write(table(rows) + "\n\n")
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
