"""sdlmvs-colmap: SDL-MVS deep multi-view stereo as a drop-in dense step for COLMAP.

Conventions used throughout the package (each module repeats the ones it relies on):

* Cameras are OpenCV/COLMAP axes: x right, y down, z forward; depth means camera z.
* ``cam_from_world`` is a 4x4 matrix mapping world points to camera coordinates.
* Inside the package, intrinsics ``K`` use the **pixel-centre convention** of MVSNet code:
  integer pixel index (col, row) is the centre of that pixel. COLMAP's ``K`` puts (0, 0) at
  the corner of the top-left pixel; :func:`sdlmvs_colmap.geometry.colmap_to_centre_K` converts
  (cx - 0.5, cy - 0.5) at the COLMAP boundary, and nowhere else.
"""
import logging

__version__ = "0.1.0"

logger = logging.getLogger("sdlmvs_colmap")
logger.addHandler(logging.NullHandler())
