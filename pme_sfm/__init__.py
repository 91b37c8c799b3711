"""pme_sfm: cameras and 3D people from several uncalibrated static cameras (PME inside COLMAP)."""

__version__ = "0.1.0"
