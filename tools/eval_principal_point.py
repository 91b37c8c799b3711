#!/usr/bin/env python
"""What pins the principal point on a pass-1 model of ``--intrinsics unknown`` (issue #12).

    .venv/bin/python tools/eval_principal_point.py OUT SCENE [--no-map]

OUT = a ``pme-sfm run --intrinsics unknown`` output on a synthetic scene (its
OUT/intrinsics/pass1/sparse/0: focal lengths refined, principal points at the image centre);
SCENE = the scene with the true intrinsics and gt/. Prints (each row: pycolmap's BA with what
is named refined, everything else of the model re-adjusted, against the GT cameras):
1. the pass-1 model with true parts of the intrinsics put in, and with the principal point
   refined by pycolmap's BA (staged, robust losses, with distortion);
2. the people's bone rigidity at the centre, the truth and a drifted principal point;
3. how well the reprojection errors pin the principal points: each camera's alone (the others
   at the truth), and all together (the eigenvalues of the profiled information, by finite
   differences of pycolmap-BA-adjusted residuals), and the maximum a posteriori estimate with a
   Gaussian prior at the image centre (``--prior-rel`` of the long side; 1% is what the real
   cameras in ../shared/data show) by three Gauss-Newton steps on those residuals.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def bundle_adjust(rec, focal=False, pp=False, extra=False, loss="TRIVIAL", scale=1.0):
    import pycolmap

    o = pycolmap.BundleAdjustmentOptions()
    o.refine_focal_length, o.refine_principal_point, o.refine_extra_params = focal, pp, extra
    o.ceres.solver_options.max_num_iterations = 200
    o.ceres.solver_options.num_threads = 1
    o.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, loss)
    o.ceres.loss_function_scale = scale
    o.print_summary = False
    cfg = pycolmap.BundleAdjustmentConfig()
    for image_id, image in rec.images.items():
        if image.has_pose:
            cfg.add_image(image_id)
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(o, cfg, rec).solve()


class Study:
    def __init__(self, model_dir: Path, scene: Path):
        from pme_sfm.scene import read_gt

        self.model_dir, self.scene = model_dir, scene
        self.truth = json.loads((scene / "cameras.json").read_text())["cameras"]
        self.gt = read_gt(scene).cam_from_world

    def load(self, pp=False, focal=False, extra=False):
        """The pass-1 model, with the named parts of the true intrinsics put in (COLMAP pixels)."""
        import pycolmap

        rec = pycolmap.Reconstruction(str(self.model_dir))
        for image in rec.images.values():
            cam = rec.cameras[image.camera_id]
            params, true = np.array(cam.params), np.array(self.truth[image.name]["params"], float)
            if pp:
                params[2:4] = true[2:4] + 0.5
            if focal:
                params[0:2] = true[0:2]
            if extra and len(params) > 4:
                params[4:] = true[4:]
            cam.params = params
        return rec

    def row(self, rec, name: str) -> str:
        from pme_sfm.evaluation.camera_metrics import camera_errors
        from pme_sfm.geometry import image_cam_from_world
        from pme_sfm.reconstruction.rigidity import squared_error

        poses = {im.name: image_cam_from_world(im) for im in rec.images.values() if im.has_pose}
        pp_err = max(float(np.hypot(*(np.array(rec.cameras[im.camera_id].params[2:4]) - 0.5
                                      - self.truth[im.name]["params"][2:4]))) for im in rec.images.values())
        rot = camera_errors(poses, self.gt, align="similarity")["rotation_deg_max"]
        return f"| {name} | {squared_error(rec)[0]:.0f} | {pp_err:.1f} | {rot:.3f} |"


def variants(s: Study) -> list[str]:
    runs = [("as estimated (principal point at the centre), BA", {}, {}),
            ("true principal point, focal held", {"pp": True}, {}),
            ("true principal point, focal refined", {"pp": True}, {"focal": True}),
            ("true principal point and distortion, focal refined", {"pp": True, "extra": True}, {"focal": True}),
            ("true focal, principal point at the centre", {"focal": True}, {}),
            ("true distortion, principal point at the centre", {"extra": True}, {}),
            ("principal point refined, focal held", {}, {"pp": True}),
            ("principal point and focal refined", {}, {"focal": True, "pp": True}),
            ("... Huber loss 3 px", {}, {"focal": True, "pp": True, "loss": "HUBER", "scale": 3.0}),
            ("... soft-L1 loss 3 px", {}, {"focal": True, "pp": True, "loss": "SOFT_L1", "scale": 3.0}),
            ("... Cauchy loss 3 px", {}, {"focal": True, "pp": True, "loss": "CAUCHY", "scale": 3.0}),
            ("... from the true principal point", {"pp": True}, {"focal": True, "pp": True}),
            ("... with the true distortion", {"extra": True}, {"focal": True, "pp": True}),
            ("principal point, focal and distortion refined", {}, {"focal": True, "pp": True, "extra": True})]
    lines = ["| pass-1 model, then pycolmap's BA | cost (px^2) | largest principal point error (px) | "
             "rotation_deg_max (GT) |", "|---|---|---|---|"]
    for name, put, refine in runs:
        rec = s.load(**put)
        bundle_adjust(rec, **refine)
        lines.append(s.row(rec, name))
    return lines


def rigidity_rows(s: Study) -> list[str]:
    from pme_sfm.reconstruction.intrinsics import model_keys
    from pme_sfm.reconstruction.rigidity import bone_rigidity

    keys = model_keys(s.model_dir.parents[1])
    lines = ["| pass-1 model, then pycolmap's BA | bone length variation |", "|---|---|"]
    for name, put, refine in [("principal point at the centre, focal refined", {}, {"focal": True}),
                              ("true principal point and distortion, focal refined", {"pp": True, "extra": True},
                               {"focal": True}),
                              ("true distortion, principal point and focal refined (drifts)", {"extra": True},
                               {"focal": True, "pp": True})]:
        rec = s.load(**put)
        bundle_adjust(rec, **refine)
        lines.append(f"| {name} | {bone_rigidity(rec, keys):.5f} |")
    return lines


def residuals(rec, order) -> np.ndarray:
    out = []
    for image_id, (point_ids, xy) in order.items():
        image = rec.images[image_id]
        X = np.array([rec.points3D[p].xyz for p in point_ids])
        T = image.cam_from_world().matrix()
        out.append((rec.cameras[image.camera_id].img_from_cam(X @ T[:, :3].T + T[:, 3]) - xy).ravel())
    return np.concatenate(out)


def profiled_jacobian(rec, params, order, steps):
    """d(residuals after pycolmap's BA with the focal refined) / d(each parameter held)."""
    import pycolmap

    r0 = residuals(rec, order)
    J = np.zeros((r0.size, len(params)))
    for j, (camera_id, index) in enumerate(params):
        trial = pycolmap.Reconstruction(rec)
        cam = trial.cameras[camera_id]
        values = np.array(cam.params)
        values[index] += steps[j]
        cam.params = values
        bundle_adjust(trial, focal=True)
        J[:, j] = (residuals(trial, order) - r0) / steps[j]
    return r0, J


def pinning(s: Study, prior_rel: float, map_steps: int) -> list[str]:
    rec = s.load(pp=True, extra=True)
    bundle_adjust(rec, focal=True)
    order = {}
    for image_id, image in rec.images.items():
        rows = [(k, p.point3D_id) for k, p in enumerate(image.points2D) if p.has_point3D()]
        order[image_id] = (np.array([p for _, p in rows]), np.array([image.points2D[k].xy for k, _ in rows]))
    names = {image.camera_id: image.name for image in rec.images.values()}
    params = [(c, i) for c in names for i in (2, 3)]
    r0, J = profiled_jacobian(rec, params, order, np.full(len(params), 3.0))
    sigma2 = float(r0 @ r0) / r0.size
    H = J.T @ J / sigma2
    alone = np.sqrt(1 / np.diag(H))
    lines = [f"At the true intrinsics (sigma^2 = {sigma2:.2f} px^2 per residual), standard error of each "
             "principal point coordinate with the others at the truth (px): "
             + ", ".join(f"{names[c]} {'xy'[i - 2]} {e:.1f}" for (c, i), e in zip(params, alone)),
             "All together, the weakest combinations (px): "
             + ", ".join(f"{v:.1f}" for v in sorted(1 / np.sqrt(np.maximum(np.linalg.eigvalsh(H), 1e-12)))[::-1][:5])]
    if map_steps:
        lines += maximum_a_posteriori(s, prior_rel, map_steps, order)
    return lines


def maximum_a_posteriori(s: Study, prior_rel: float, steps: int, order) -> list[str]:
    """Principal points (and the first distortion term) with a Gaussian prior at the image centre."""
    rec = s.load()
    bundle_adjust(rec, focal=True)
    rows = []  # (camera id, parameter index, prior mean, prior standard deviation, finite-difference step)
    for image in rec.images.values():
        cam = rec.cameras[image.camera_id]
        for i, centre in zip((2, 3), (cam.width / 2, cam.height / 2)):
            rows.append((cam.camera_id, i, centre, prior_rel * max(cam.width, cam.height), 3.0))
        if len(cam.params) > 4:  # the first distortion term, weakly held at 0
            rows.append((cam.camera_id, 4, 0.0, 0.1, 0.005))
    params = [(c, i) for c, i, *_ in rows]
    mean, std, step = (np.array([r[k] for r in rows]) for k in (2, 3, 4))
    lines = []
    for it in range(steps):
        theta = np.array([rec.cameras[c].params[i] for c, i in params])
        r0, J = profiled_jacobian(rec, params, order, step)
        sigma2 = float(r0 @ r0) / r0.size
        A = J.T @ J / sigma2 + np.diag(1 / std ** 2)
        delta = -np.linalg.solve(A, J.T @ r0 / sigma2 + (theta - mean) / std ** 2)
        for (c, i), v in zip(params, theta + delta):
            values = np.array(rec.cameras[c].params)
            values[i] = v
            rec.cameras[c].params = values
        bundle_adjust(rec, focal=True)
        post = np.sqrt(np.diag(np.linalg.inv(A)))
        lines.append(f"MAP step {it + 1} (prior {100 * prior_rel:.1f}% of the long side): "
                     f"{s.row(rec, 'model')}; posterior standard errors (px) "
                     + ", ".join(f"{e:.1f}" for (c, i), e in zip(params, post) if i in (2, 3)))
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("scene", type=Path)
    p.add_argument("--prior-rel", type=float, default=0.01)
    p.add_argument("--map-steps", type=int, default=3, help="Gauss-Newton steps of the MAP estimate (0 = none)")
    args = p.parse_args(argv)
    import pme_sfm  # noqa: F401  (before pycolmap: see pme_sfm/__init__.py, zlib)
    import pycolmap

    pycolmap.logging.minloglevel = 2
    s = Study(args.out / "intrinsics" / "pass1" / "sparse" / "0", args.scene)
    print("\n".join(variants(s)) + "\n")
    print("\n".join(rigidity_rows(s)) + "\n")
    print("\n\n".join(pinning(s, args.prior_rel, args.map_steps)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
