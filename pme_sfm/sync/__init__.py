"""The sync stage: time offsets between unsynchronised cameras, from the people's own motion.

``synchronize`` is the stage (``pme-sfm sync``, run's ``--sync``); ``timesync`` estimates the offsets (no I/O) from
tracklets as signals (``tracks``), each camera pair's score against offset (``epipolar``), the camera graph
(``graph``) and a sub-frame refinement (``subframe``); ``resample`` puts pose frames on the reference timeline.
"""
