"""pme_sfm: cameras and 3D people from several uncalibrated static cameras (PME inside COLMAP)."""

# Python's zlib must be loaded before pycolmap 4.2.1: loaded after it, zlib's compressors bind to
# pycolmap's own deflate symbols and the process aborts in deflateEnd ("free(): invalid pointer")
# on the first compressed write (np.savez_compressed, gzip, zipfile). Every pycolmap import of
# this package comes after this line.
import zlib  # noqa: F401

__version__ = "0.1.0"
