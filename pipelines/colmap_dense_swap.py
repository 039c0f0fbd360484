"""Replace COLMAP's PatchMatch with SDL-MVS inside an existing COLMAP project.

    python pipelines/colmap_dense_swap.py --sparse PROJECT/sparse/0 --images PROJECT/images -o PROJECT/dense

COLMAP's documented dense pipeline is image_undistorter -> patch_match_stereo ->
stereo_fusion -> poisson_mesher. Only the second step changes: SDL-MVS writes the same depth
and normal maps into the same workspace, so COLMAP's own fusion and meshing read them as
they are (and so does the `colmap` GUI or CLI, if you prefer it for the last two steps).
"""
import argparse
from pathlib import Path

import open3d as o3d
import pycolmap

from sdlmvs_colmap.cli import setup_logging
from sdlmvs_colmap.densify import DensifyOptions, densify

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--sparse", type=Path, required=True, help="COLMAP sparse model folder (cameras.bin, ...)")
parser.add_argument("--images", type=Path, required=True, help="the project's image folder")
parser.add_argument("-o", "--output", type=Path, required=True, help="dense workspace to create")
parser.add_argument("--max-size", type=int, default=1600)
parser.add_argument("--views", type=int, default=5)
args = parser.parse_args()
setup_logging()
dense = args.output

# 1. COLMAP: undistort into a dense workspace (images/, sparse/, stereo/).
undistort = pycolmap.UndistortCameraOptions()
undistort.max_image_size = args.max_size
pycolmap.undistort_images(dense, args.sparse, args.images, output_type="COLMAP", undistort_options=undistort)

# 2. SDL-MVS instead of patch_match_stereo: stereo/depth_maps, normal_maps, fusion.cfg.
densify(dense, DensifyOptions(views=args.views, max_size=args.max_size))

# 3. COLMAP: fusion of the geometric depth maps, then screened Poisson meshing.
pycolmap.stereo_fusion(dense / "fused.ply", dense, input_type="geometric", output_type="ply")
pycolmap.poisson_meshing(dense / "fused.ply", dense / "meshed-poisson.ply")
n_points = len(o3d.io.read_point_cloud(str(dense / "fused.ply")).points)
print(f"{n_points} fused points -> {dense / 'fused.ply'}, mesh -> {dense / 'meshed-poisson.ply'}")
