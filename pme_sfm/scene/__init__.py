"""The scene folder: the input contract of every stage (documented in the README).

```
SCENE/
  cameras.json          {"cameras": {"<name>": {"model": "OPENCV", "width": W, "height": H, "params": [...]}}}
  poses/<camera>/*.json OpenPose JSON per frame; frame index = last integer in the file name
  videos/<camera>.<ext> | images/<camera>/<frame>.<ext>   optional media
  gt/                   optional ground truth (see ``read_gt``)
```

Pixel coordinates everywhere in the scene folder are OpenCV's: the centre of the
top-left pixel is (0, 0). The shift to COLMAP's convention (centre at (0.5, 0.5))
happens only in ``Camera.to_pycolmap`` (principal point) and ``opencv_to_colmap_px``
(keypoints), both called when the COLMAP database is written.

Reading validates everything and raises ``InputError`` naming the file and the problem.

One module per file kind: ``cameras`` (cameras.json), ``detections`` (poses/: OpenPose JSON), ``folder`` (the
folder as a whole, media), ``results`` (identities.jsonl, skeletons.jsonl), ``ground_truth`` (gt/),
``json_files`` (reading JSON with one-line errors). Their public names are offered here too.
"""
from pme_sfm.scene.json_files import MAX_FRAME_INDEX, load_json  # noqa: F401
from pme_sfm.scene.cameras import (CAMERA_MODELS, MAX_DISTORTION_COEFF, MAX_FOCAL_PER_SIDE,  # noqa: F401
                                   MAX_IMAGE_SIDE_PX, Camera, check_camera_name, check_intrinsics,
                                   opencv_to_colmap_px, parse_camera, read_cameras, write_cameras)
from pme_sfm.scene.detections import (MAX_PEOPLE_PER_FILE, PoseFrame, frame_index_from_name,  # noqa: F401
                                      openpose_json, read_openpose_json, write_pose_frames)
from pme_sfm.scene.folder import (IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, Scene, check_inside_image,  # noqa: F401
                                  find_media, load_scene, pose_frame_indices, write_scene)
from pme_sfm.scene.results import (MAX_PERSON_ID, check_identities, read_identities, read_skeletons,  # noqa: F401
                                   write_identities, write_skeletons)
from pme_sfm.scene.ground_truth import GroundTruth, read_fixed_cameras, read_gt, write_gt  # noqa: F401
