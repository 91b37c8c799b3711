"""Cameras and 3D people from matched 2D joints with COLMAP (the `reconstruct` stage).

Modules, in the order of the stage's steps: ``correspondences`` (joints -> keypoints and matches),
``pairs`` (steps 1-2: correspondences, pairs verified by two-view geometry, per camera diagnostics),
``database`` (step 3: COLMAP database, background SIFT rows), ``restarts`` (step 4: the mapper in a
child process, restarted until two runs agree), ``mapping`` (pycolmap mappers, track clean-up, bundle
adjustment: step 5), ``skeletons`` (step 6: triangulation of people, left/right repair, clean-up over
the sequence), ``scale`` (step 7: metric scale, world frame), ``export`` (step 8: report and output
files), ``reconstruct`` (the stage: options, ``run_reconstruction`` driving the steps, ``main``, CLI).
The geometry they share (similarities, two-view geometry, triangulation) is ``pme_sfm.geometry``.
"""
