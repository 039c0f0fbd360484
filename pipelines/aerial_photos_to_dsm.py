"""Drone photos -> georeferenced DSM, mesh and point cloud: the ``sdlmvs reconstruct`` flow, written out.

    python pipelines/aerial_photos_to_dsm.py PHOTOS/ OUT/ [--views 5] [--max-size 1600] [--gcp gcp_list.txt]

Each line is one stage of the library; swap options or stop after any stage.
Rerunning resumes: every stage keeps what is already done.
"""
import argparse
from pathlib import Path

from sdlmvs_colmap.cli import setup_logging
from sdlmvs_colmap.densify import DensifyOptions, densify
from sdlmvs_colmap.dsm import DsmOptions, make_dsm
from sdlmvs_colmap.fusion import fuse
from sdlmvs_colmap.mesh import mesh
from sdlmvs_colmap.sfm import SfmOptions, run_sfm
from sdlmvs_colmap.undistort import UndistortOptions, undistort

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("photos", type=Path)
parser.add_argument("out", type=Path)
parser.add_argument("--views", type=int, default=5)
parser.add_argument("--max-size", type=int, default=1600)
parser.add_argument("--gcp", type=Path, default=None, help="ground control points (ODM gcp_list.txt)")
args = parser.parse_args()
setup_logging()

sfm = run_sfm(args.photos, args.out, SfmOptions(gcp_file=args.gcp))     # SIFT + matching + mapping + georegistration
undistort(args.out, UndistortOptions(max_size=args.max_size))            # COLMAP dense workspace, PINHOLE
densify(args.out, DensifyOptions(views=args.views, max_size=args.max_size))  # SDL-MVS depth maps
cloud = fuse(args.out, args.out / "fused.ply")                           # consistent coloured points (+ LAZ)
surface = mesh(args.out, args.out / "mesh.ply")                          # TSDF mesh (+ GLB)
dsm = make_dsm(args.out, args.out / "dsm.tif", DsmOptions(points=args.out / "fused.ply"))  # COG + uncertainty

print(f"{sfm.n_registered}/{sfm.n_images} images registered, {cloud.n_points} points, "
      f"{surface.n_triangles} triangles, DSM {dsm.shape[1]}x{dsm.shape[0]} cells at {dsm.gsd:.3f} m in {dsm.crs or 'a local levelled frame'}")
