"""Cameras and 3D people from matched 2D joints with COLMAP (the `reconstruct` stage).

Modules: ``correspondences`` (joints -> keypoints and matches), ``database`` (COLMAP database,
two-view geometries), ``mapping`` (pycolmap mappers, track clean-up, bundle adjustment,
triangulation of skeletons), ``scale`` (metric scale, world frame), ``export`` (output files),
``reconstruct`` (the stage: ``main``, ``run_reconstruction``, CLI).
"""
