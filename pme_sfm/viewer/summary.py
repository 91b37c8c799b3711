"""The run's summary shown beside the 3D view: cameras, errors, scale and how it was found, frames (markdown)."""
from __future__ import annotations

from pme_sfm.viewer.data import ViewData


def summary_markdown(data: ViewData) -> str:
    """The run's summary as markdown: cameras, errors, scale and how it was found, frames."""
    r = data.report
    registered = r.get("cameras_registered", list(data.cameras))
    failed = r.get("cameras_not_registered", {})
    lines = ["# pme_sfm result", "", f"Output: `{data.out_dir}`", "",
             f"**Cameras registered: {len(registered)}/{len(registered) + len(failed)}** "
             f"({', '.join(registered)})"]
    lines += [f"- not registered: **{cam}**: {why}" for cam, why in failed.items()]
    if "mean_reprojection_error_px" in r:
        lines += ["", f"Mean reprojection error: {r['mean_reprojection_error_px']:.2f} px; "
                      f"3D points: {r.get('num_points3D')}; mapper: {r.get('mapper')}"]
    if "scale_factor" in r:
        lines += _scale_lines(r)
    frame = r.get("frame", {})
    lines += ["", f"World frame: {data.world_frame}" + (f" (origin camera {frame['origin_camera']})"
                                                         if frame.get("origin_camera") else "")]
    if data.matching:
        counts = data.matching.get("counts", {})
        lines.append(f"Matching ({'+'.join(data.matching.get('cues', []))}): {counts.get('identities')} people, "
                     f"{counts.get('matched')} of {counts.get('detections')} detections matched")
    if data.frames:
        lines.append(f"Frames recorded: {data.frames[0]}..{data.frames[-1]} ({len(data.frames)})"
                     + (f" at {data.fps:g} fps" if data.fps else ""))
    if data.scene is None:
        lines += ["", "_No scene given (`--scene SCENE`): no views, detections or reprojections._"]
    return "\n".join(lines) + "\n"


def _scale_lines(report: dict) -> list[str]:
    """The metric scale factor, how it was found, its figures and the statures it gives."""
    scale = report.get("scale", {})
    factor = float(report["scale_factor"])
    lines = ["", f"**Metric scale** x{factor:.4g}, found by: {scale.get('method', '?')}"]
    detail = {k: v for k, v in scale.items()
              if k != "method" and not k.endswith("model_units") and not isinstance(v, dict)}
    if detail:
        lines.append("- " + ", ".join(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}"
                                      for k, v in detail.items()))
    statures = scale.get("person_statures_model_units")
    if isinstance(statures, dict) and statures:
        lines.append("- statures from the legs: " + ", ".join(
            f"person {k} {float(v) * factor:.2f} m" for k, v in statures.items()))
    return lines
