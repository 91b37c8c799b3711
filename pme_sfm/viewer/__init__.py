"""Look at a result: `pme-sfm view OUT` writes a Rerun recording of cameras, views and people over time.

The recording (``OUT/recording.rrd``) holds, on a ``frame`` timeline (and a ``time`` timeline in
seconds when the frame rate is known, see ``report.json["trc"]``):

```
world                                  view coordinates of the output's world frame (z up for the floor frame)
world/cameras/<camera>                 cam_from_world (Transform3D, metres) and the pinhole (intrinsics, image size)
world/cameras/<camera>/image           the camera's video frame or image (downscaled JPEG; with --scene and media)
world/cameras/<camera>/detections      2D joints and bones of the scene's poses, coloured by identity (grey: unmatched)
world/cameras/<camera>/reprojection    the 3D skeletons projected with the camera's calibration (thin, lighter)
world/people/<id>                      each identity's COCO-17 joints (keypoint_ids = joint index) and bones
world/scene_points                     background SIFT points (when the model has them)
world/floor                            a 1 m grid at z = 0 (floor world frame only)
summary                                the run's report: cameras, errors, scale and how it was found
```

2D positions are in Rerun's pixel convention (the top-left pixel spans [0, 1], as COLMAP's),
multiplied by the camera's ``view scale`` (< 1 when its media are downscaled; the pinhole is
scaled alike, so 3D and 2D stay consistent). The pinhole has no distortion, the 2D overlays do:
they are the pose files' pixels and the full camera model's projections.

``rerun`` (the rerun-sdk package, ``pip install -e ".[viewer]"``) is imported inside functions only;
everything else in pme_sfm works without it.

The package, in the order of the work: conf.py (options, the rerun check), data.py (OUT and the scene read
and checked), record.py (logged to Rerun and written to the .rrd; ``main``), layout.py (the blueprint),
summary.py (the run's summary), serve.py (web or native viewer), command.py (the CLI). Every name is
offered here as it was when the viewer was one module.
"""
from pme_sfm.viewer.command import add_arguments, cli, show, view_config
from pme_sfm.viewer.conf import (FRAME, INSTALL_HINT, RERUN_VERSION, default_conf, merge_conf, option_constraints,
                                 parse_frames, require_rerun)
from pme_sfm.viewer.data import ViewCamera, ViewData, load_view_data
from pme_sfm.viewer.layout import blueprint
from pme_sfm.viewer.record import (UNMATCHED_CLASS_ID, annotation_context, floor_grid, log_recording, main,
                                   write_recording)
from pme_sfm.viewer.serve import has_display, serve, spawn
from pme_sfm.viewer.summary import summary_markdown

__all__ = ["FRAME", "INSTALL_HINT", "RERUN_VERSION", "UNMATCHED_CLASS_ID", "ViewCamera", "ViewData",
           "add_arguments", "annotation_context", "blueprint", "cli", "default_conf", "floor_grid", "has_display",
           "load_view_data", "log_recording", "main", "merge_conf", "option_constraints", "parse_frames",
           "require_rerun", "serve", "show", "spawn", "summary_markdown", "view_config", "write_recording"]
