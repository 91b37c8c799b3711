"""Files users take elsewhere: the reconstruction's outputs (COLMAP model, rig config, calibration TOML, TRC,
PLY, report), point clouds and the preview picture, per-view overlays, and merging a scene model into the
people's model. One palette (``palette``) gives each person the same colour in all of them.
"""
