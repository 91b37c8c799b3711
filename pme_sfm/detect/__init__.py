"""The detect stage: people, 2D joints and re-ID features from a scene's videos or images.

``detect_people`` is the stage (``pme-sfm detect``); ``media`` reads the videos and image sequences;
``ray_engine`` runs the same work on a Ray cluster; ``models`` checks the ONNX files. The backends themselves
(detector, pose, re-ID) are the plugins in ``pme_sfm.plugins`` (the repository's ``plugins/`` folder).
"""
